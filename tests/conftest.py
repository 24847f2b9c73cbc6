"""Shared fixtures (the test data folder) and the threads of the test process; helpers are in tests/helpers.py."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"

torch.set_num_threads(2)


@pytest.fixture
def data_dir() -> Path:
    return DATA
