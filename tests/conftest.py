"""Shared fixtures (the test data folder) and the threads of the test process; helpers are in tests/helpers.py."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
import torch

import common.device
from common import data_path
from tests.helpers import small_config

DATA = Path(__file__).parent / "data"
# The instances the tests read, from the data the package ships (common/data/instances)
SHIPPED = {"CVRP/A": ["A-n32-k5", "A-n33-k5"], "CVRP/B": ["B-n50-k8"], "CVRP/P": ["P-n16-k8", "P-n19-k2"],
           "SDVRP/SET-1": ["SD1", "SD2"]}

# The test process's threads: 2 (the machine's cores), or QROUTE_TEST_THREADS to run the suite as a
# machine with other thread counts would round (docs/testing.md: the settings the learning tests pass).
torch.set_num_threads(int(os.environ.get("QROUTE_TEST_THREADS", "2")))

# In this process `train.precision = auto` (the default) means fp32 on every CPU, so that the
# in-process tests' tolerances and learning bounds (fp32 figures) hold on AMX machines too; the
# probe's own test sets the gain back, and the tests' subprocesses probe the machine as a user's do.
common.device.PROBE_GAIN = math.inf


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One flat folder: the shipped instances above (with their .sol where one exists) and
    tests/data/bks.csv, two rows of the DIMACS table."""
    out = tmp_path_factory.mktemp("data")
    for folder, names in SHIPPED.items():
        for name in names:
            for ext in (".vrp", ".sol"):
                src = data_path("instances", *folder.split("/"), name + ext)
                if src.exists():
                    (out / src.name).write_bytes(src.read_bytes())
    (out / "bks.csv").write_bytes((DATA / "bks.csv").read_bytes())
    return out


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with the checkpoint of one short epoch of a small kool-cvrp20 model."""
    from learner.trainer import Trainer

    run_dir = tmp_path_factory.mktemp("run") / "r"
    Trainer(small_config("kool-cvrp20", epochs=1), run_dir, progress=False).run()
    return run_dir
