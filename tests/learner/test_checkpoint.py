"""Checkpoints: resume continues exactly; corrupt files are refused clearly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from common.errors import CheckpointError
from learner.checkpoint import load_checkpoint
from learner.trainer import Trainer
from tests.helpers import small_config


@pytest.mark.parametrize("baseline", ["ttest", "paper"])
def test_resume_equals_straight_run(tmp_path: Path, baseline: str) -> None:
    """4 epochs straight == 2 epochs, a fresh process-like resume, then 2 more (bitwise, on this
    machine: another CPU kind trains other weights, docs/testing.md)."""
    cfg = small_config("kool-cvrp20", baseline=baseline, epochs=4)
    straight = Trainer(cfg, tmp_path / "a", progress=False)
    rows_a = straight.run()
    first = Trainer(small_config("kool-cvrp20", baseline=baseline, epochs=4), tmp_path / "b", progress=False)
    first.run(2)
    resumed = Trainer.resume(tmp_path / "b", progress=False)
    assert resumed.core.epoch == 2 and resumed.core.version == first.core.version
    resumed.run()
    for (k, va), vb in zip(straight.core.policy.state_dict().items(), resumed.core.policy.state_dict().values()):
        assert torch.equal(va, vb), k
    assert straight.core.version == resumed.core.version == 8
    lines_a = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    lines_b = (tmp_path / "b" / "metrics.csv").read_text().splitlines()
    assert len(lines_a) == len(lines_b) == 5
    cols = lines_a[0].split(",")
    keep = [i for i, c in enumerate(cols) if c not in ("instances_per_s", "epoch_s")]
    for la, lb in zip(lines_a[1:], lines_b[1:]):
        assert [la.split(",")[i] for i in keep] == [lb.split(",")[i] for i in keep]
    assert len(rows_a) == 4


def test_checkpoint_loads_weights_only_and_refuses_garbage(tmp_path: Path) -> None:
    t = Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "r", progress=False)
    t.run()
    state = load_checkpoint(tmp_path / "r")
    assert state["version"] == t.core.version
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path)
