"""Storage faults: nothing saved before is lost, and resume works.

A full disk is simulated with RLIMIT_FSIZE in a child process (writes past the limit fail with
EFBIG; the roles ignore SIGXFSZ so that the writers' own handling runs); a kill -9 lands in the
middle of checkpoint saves; the newest checkpoint is corrupted or truncated by hand."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from common.errors import CheckpointError, ConfigError
from learner.checkpoint import checkpoint_files, load_checkpoint_with_path, save_checkpoint, verify
from learner.runfiles import RunLock, read_metrics
from learner.trainer import Trainer
from tests.helpers import ROOT, small_config

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _train(run: Path, epochs: int) -> Trainer:
    t = Trainer(small_config("kool-cvrp20", epochs=epochs), run, progress=False)
    t.run()
    return t


def _child(code: str, limit: int | None = None) -> subprocess.CompletedProcess[str]:
    """Run `code` in a fresh interpreter, with writes limited to `limit` bytes per file."""
    pre = "import resource\n"
    if limit is not None:
        pre += f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
    pre += "from common.process import survive_full_disk\nsurvive_full_disk()\n"
    return subprocess.run([sys.executable, "-c", pre + textwrap.dedent(code)], capture_output=True, text=True,
                          env=ENV, timeout=600, cwd=ROOT)


def test_a_full_disk_during_checkpoint_and_metrics_writes_loses_nothing(tmp_path: Path) -> None:
    run = tmp_path / "full"
    _train(run, 1)
    before_ckpt = {p.name: p.read_bytes() for p in checkpoint_files(run / "checkpoints")}
    before_metrics = (run / "metrics.csv").read_text()
    assert len(read_metrics(run / "metrics.csv")) == 1
    # Resume to 3 epochs with every file limited to 200 bytes: no checkpoint and no metrics.csv
    # can be written, the run goes on to its end, tries once more there, and fails saying so.
    out = _child(f"""
        import logging, sys
        logging.basicConfig(level=logging.INFO)
        from common.errors import CheckpointError
        from learner.trainer import Trainer
        t = Trainer.resume({str(run)!r}, False, {{"epochs": 3}})
        try:
            t.run()
        except CheckpointError as exc:
            print("refused:", exc)
        print("rows", len(t.log.rows), "write_failures", t.log.write_failures)
    """, limit=200)
    assert out.returncode == 0, out.stderr
    # config.toml (its epochs extended) + metrics at resume + 2 epochs x (the checkpoint before the
    # epoch end + metrics + the checkpoint after it) + the end's retry of the checkpoint and metrics
    assert "rows 3 write_failures 10" in out.stdout, out.stdout
    assert "refused: the checkpoint of version 6 and metrics.csv could not be written at the run's end" in out.stdout
    assert "not written" in out.stderr and "intact" in out.stderr
    after = {p.name: p.read_bytes() for p in checkpoint_files(run / "checkpoints")}
    assert after == before_ckpt  # every earlier checkpoint byte for byte
    assert (run / "metrics.csv").read_text() == before_metrics
    assert not list((run / "checkpoints").glob(".ckpt.*.tmp")) and not list(run.glob(".*.tmp"))
    # with room again, the run resumes from the intact checkpoint and the metrics catch up
    t = Trainer.resume(run, False, {"epochs": 2})
    assert t.core.epoch == 1
    t.run()
    assert [int(r["epoch"]) for r in read_metrics(run / "metrics.csv")] == [0, 1]


def test_a_corrupt_or_truncated_newest_checkpoint_falls_back_to_the_previous(tmp_path: Path,
                                                                             caplog: pytest.LogCaptureFixture) -> None:
    run = tmp_path / "corrupt"
    _train(run, 3)
    files = checkpoint_files(run / "checkpoints")
    assert [int(p.stem.split("_")[1]) for p in files] == [2, 4, 6]
    newest, middle = files[-1], files[-2]
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: torch might still load it; the digest does not match
    newest.write_bytes(bytes(data))
    assert verify(newest) is not None and verify(middle) is None
    t = Trainer.resume(run, False)
    assert t.resumed_from == middle and t.core.epoch == 2 and t.core.version == 4
    assert "skipping a damaged checkpoint" in caplog.text and newest.name in caplog.text
    middle.write_bytes(middle.read_bytes()[:1000])  # truncated
    _, path = load_checkpoint_with_path(run)
    assert path == files[0]
    files[0].write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="no intact checkpoint"):
        load_checkpoint_with_path(run)


def test_a_checkpoint_from_before_digests_still_loads(tmp_path: Path) -> None:
    run = tmp_path / "legacy"
    _train(run, 1)
    ck = checkpoint_files(run / "checkpoints")[-1]
    Path(str(ck) + ".sha256").unlink()
    assert Trainer.resume(run, False).resumed_from == ck


def test_kill_9_during_saves_leaves_every_finished_checkpoint_intact(tmp_path: Path) -> None:
    d = tmp_path / "ck"
    code = f"""
        import torch, sys
        from learner.checkpoint import save_checkpoint
        big = {{"model": {{"w": torch.randn(4_000_000)}}, "config": {{}}}}
        v = 0
        while True:
            save_checkpoint({str(d)!r}, v, big, keep=2)
            print(v, flush=True)
            v += 1
    """
    survivors = 0
    for delay in (0.9, 1.3, 1.7):
        p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE, text=True, env=ENV,
                             cwd=ROOT)
        assert p.stdout is not None
        p.stdout.readline()  # one save finished
        time.sleep(delay)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        files = checkpoint_files(d)
        assert files, "a finished checkpoint was lost"
        for f in files:  # whatever the kill interrupted, every checkpoint on disk is whole
            assert verify(f) is None
            assert torch.load(f, weights_only=True)["model"]["w"].shape == (4_000_000,)
        survivors += len(files)
    assert survivors >= 3
    t = RunLock(d).acquire()  # a lock held by a killed process died with it
    t.release()


def test_retention_keeps_the_newest_the_best_and_the_newest_intact(tmp_path: Path) -> None:
    d = tmp_path / "keep"
    state = {"model": {"w": torch.zeros(3)}, "config": {}}
    for v in range(1, 9):
        save_checkpoint(d, v, state, keep=3, protect=[2])
    assert [int(p.stem.split("_")[1]) for p in checkpoint_files(d)] == [2, 6, 7, 8]
    for p in checkpoint_files(d)[2:]:  # the two newest get damaged ...
        p.write_bytes(b"x")
    save_checkpoint(d, 9, state, keep=3, protect=[2])
    kept = [int(p.stem.split("_")[1]) for p in checkpoint_files(d)]
    assert kept == [2, 6, 9]  # ... they do not count: the intact 6 stays, beside the protected 2 and the new 9
    assert sorted(p.name for p in d.glob("*.damaged")) == ["ckpt_000000007.pt.damaged", "ckpt_000000008.pt.damaged"]
    assert all(verify(p) is None for p in checkpoint_files(d))
    assert len(list(d.glob("*.sha256"))) == 3  # no digest outlives its checkpoint


class _Fault(Exception):
    pass


@pytest.mark.parametrize("at", [0, 1, 2])
def test_a_fault_at_any_write_of_a_second_save_of_a_version_keeps_that_version(tmp_path: Path, at: int,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """The epoch end saves its version twice under one name. A full disk or a kill at any of the
    second save's writes (the digest with both saves' digests, the data, the digest alone) leaves
    that version on disk intact, the first save's content or the second's, never a mismatch."""
    import learner.checkpoint as ck

    d = tmp_path / "twice"
    first = {"model": {"w": torch.zeros(3)}, "config": {}}
    second = {"model": {"w": torch.ones(3)}, "config": {}}
    save_checkpoint(d, 4, first)
    save_checkpoint(d, 7, first)
    real, calls = ck.write_atomic, []

    def faulty(path: Path, data: bytes) -> None:
        calls.append(path.name)
        if len(calls) - 1 == at:
            raise _Fault(f"write {at} of the save fails")
        real(path, data)

    monkeypatch.setattr(ck, "write_atomic", faulty)
    with pytest.raises(_Fault):
        save_checkpoint(d, 7, second)
    monkeypatch.setattr(ck, "write_atomic", real)
    state, path = load_checkpoint_with_path(d)
    assert path.name == "ckpt_000000007.pt" and verify(path) is None
    assert torch.equal(state["model"]["w"], (first if at < 2 else second)["model"]["w"])
    save_checkpoint(d, 7, second)  # and the next save over it lands whole
    assert torch.equal(load_checkpoint_with_path(d)[0]["model"]["w"], second["model"]["w"])
    assert (d / "ckpt_000000007.pt.sha256").read_text().count("\n") == 1


def test_a_second_learner_on_the_same_run_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "locked"
    a = Trainer(small_config("kool-cvrp20", epochs=1), run, progress=False)
    a.open_run()
    b = Trainer(small_config("kool-cvrp20", epochs=1), run, progress=False)
    with pytest.raises(ConfigError, match=f"in use by another learner \\(pid {os.getpid()}\\)"):
        b.run()
    a.close_run()
    b.run()
    assert len(read_metrics(run / "metrics.csv")) == 1


def test_stale_temp_files_are_removed_and_an_empty_metrics_file_gets_its_header(tmp_path: Path) -> None:
    run = tmp_path / "tmpfiles"
    _train(run, 1)
    (run / "checkpoints" / ".ckpt.abc.tmp").write_bytes(b"half")
    (run / ".metrics.csv.x.tmp").write_text("half")
    (run / "metrics.csv").write_text("")  # a crash left it empty
    t = Trainer.resume(run, False, {"epochs": 2})
    t.run()
    assert not list(run.rglob("*.tmp"))
    rows = read_metrics(run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1]  # epoch 0's row came back from the checkpoint
