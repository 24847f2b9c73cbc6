"""supervision/watch.py: the learner's progress file as lines, at phase changes and every few
seconds, a bad file no crash."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from supervision.watch import ProgressPrinter
from tests.helpers import Clock


def test_printer_prints_phase_changes_and_survives_bad_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    clock = Clock()
    monkeypatch.setattr("supervision.watch.time.monotonic", clock)
    path = tmp_path / "progress.json"
    pp = ProgressPrinter(path, every=10.0)
    assert pp.poll() is None  # no file yet
    for text in ("{", "[]", json.dumps({"phase": "training", "epoch": 0})):
        path.write_text(text)
        assert pp.poll() is None
    path.write_text(json.dumps({"phase": "training", "epoch": 0, "batches_done": 5, "batches": 10}))
    assert pp.poll() == "epoch 0: 5/10 batches, about ? left in the epoch"
    path.write_text(json.dumps({"phase": "training", "epoch": 0, "batches_done": 6, "batches": 10}))
    assert pp.poll() is None  # the same phase within 10 s
    clock.t += 11
    assert pp.poll() is not None
    clock.t += 11
    assert pp.poll() is None  # nothing new
    path.write_text(json.dumps({"phase": "epoch end", "epoch": 0}))
    assert pp.poll() is not None  # a phase change prints at once
    assert capsys.readouterr().out.count("\n") == 3
