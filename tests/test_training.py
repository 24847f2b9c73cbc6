"""Training measurably learns (short seeded serial runs on 2 cores)."""

from __future__ import annotations

from pathlib import Path

import torch

from common.config import load_config
from learner.trainer import Trainer

SMALL = ["model.embed_dim=64", "model.ff_hidden=128", "model.encoder_layers=2", "train.batches_per_epoch=40",
         "train.batch_size=128", "train.lr=1e-3", "train.val_size=256", "train.ttest_size=512", "train.epochs=3"]


def test_classical_policy_learns_kool_cvrp20(tmp_path: Path) -> None:
    """kool-cvrp20 shrunk (d 64, 2 layers), 3 epochs x 40 batches x 128, t-test baseline, ~20 s here.

    Measured 2026-12-13: greedy validation cost 12.69 untrained -> 7.65 after 15,360 episodes
    (Kool's fully trained model: 6.40).
    """
    torch.set_num_threads(2)
    t = Trainer(load_config("kool-cvrp20", overrides=SMALL), tmp_path / "run", progress=False)
    before = t.validate()
    rows = t.run()
    after = rows[-1]["val_cost"]
    assert after < 0.75 * before, (before, after)
    assert rows[-1]["cost"] < rows[0]["cost"]
    assert rows[-1]["baseline_updates"] >= 1
    assert (tmp_path / "run" / "metrics.csv").read_text().count("\n") == 4
