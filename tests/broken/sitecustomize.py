"""A deliberately broken update for every Python process that starts with this folder on its path:

    PYTHONPATH=tests/broken:. python -m pytest tests/system/test_distributed.py -k two_actor

runs the learner (in the test process and in the processes it launches) with the advantages
shuffled within each batch, or broken as QROUTE_BROKEN_UPDATE says (tests/learning.py,
`broken_update`). Every learning test must then fail; docs/testing.md records that each does.
Nothing but that demonstration puts this folder on a path.
"""

import os

from tests.learning import broken_update

# held for the life of the process: a context manager left to the garbage collector would restore the update
_BROKEN = broken_update(os.environ.get("QROUTE_BROKEN_UPDATE", "shuffled"))
_BROKEN.__enter__()
