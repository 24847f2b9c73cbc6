"""common/wire/keys.py: one id rule for every id that becomes part of a key or a file name."""

from __future__ import annotations

import pytest

from common.errors import ConfigError
from common.wire.keys import check_chunk, valid_chunk


@pytest.mark.parametrize("bad", ["a0\n", ".hidden", "..", "a/b", "a b", "a*", "x" * 65, "", "a\0"])
def test_ids_are_checked_the_same_way_everywhere(bad: str) -> None:
    assert not valid_chunk(bad)
    with pytest.raises(ConfigError):
        check_chunk(bad, "run id")
    assert valid_chunk("a0") and valid_chunk("kool-cvrp20-20261213-120000") and valid_chunk("r.1")
