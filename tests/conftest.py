"""Shared fixtures: small configurations and the test data folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from common.config import Config, load_config

DATA = Path(__file__).parent / "data"

torch.set_num_threads(2)


@pytest.fixture
def data_dir() -> Path:
    return DATA


def small_config(preset: str = "kool-cvrp20", **train: object) -> Config:
    """A preset shrunk for tests: tiny model, few small batches."""
    over = [
        "model.embed_dim=32", "model.ff_hidden=64", "model.encoder_layers=2",
        "train.batches_per_epoch=2", "train.batch_size=16", "train.val_size=32", "train.ttest_size=64",
    ]
    cfg = load_config(preset, overrides=over)
    if cfg.model.classical_heads:
        cfg.model.classical_heads = 4
    if cfg.model.quantum_heads:
        cfg.model.quantum_heads = 2
    cfg.model.decoder_heads = 4
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return cfg.validate()
