"""experiments.compare_heads: a study in parts (--resume), runs in parallel (--jobs), and its report."""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path

import pytest
from scipy import stats

from common.errors import ConfigError
from experiments.compare_heads import main
from experiments.report import report, two_samples, verdict, write_docs

TINY = ["--seeds", "2", "--batches", "2", "--batch-size", "8", "--val-size", "16",
        "--set", "train.ttest_size=16", "--set", "model.embed_dim=16", "--set", "model.ff_hidden=16",
        "--set", "model.decoder_heads=2", "--set", "model.encoder_layers=1"]


def study(tmp: Path, run_id: str, *extra: str) -> list[dict[str, str]]:
    assert main([*TINY, "--runs-dir", str(tmp), "--run-id", run_id, *extra]) == 0
    with (tmp / run_id / "compare.csv").open() as f:
        return list(csv.DictReader(f))


def costs(rows: list[dict[str, str]]) -> list[tuple[str, str, str, float]]:
    return [(r["kind"], r["seed"], r["epoch"], float(r["val_cost"])) for r in rows]


def test_a_study_in_parts_and_in_parallel_gives_the_straight_studys_rows(tmp_path: Path) -> None:
    """In parts and with --jobs, the straight study's rows to the last digit: all runs on this
    machine (the equality is promised per machine, docs/testing.md)."""
    straight = study(tmp_path, "straight", "--epochs", "2", "--threads", "1")
    kinds = [(r["kind"], r["seed"], r["epoch"]) for r in straight]
    assert kinds == [(k, s, e) for s in "01" for k in ("quantum", "classical") for e in ("-1", "0", "1")]
    # the two kinds differ (other heads), the two seeds differ (other data)
    finals = {(k, s): v for k, s, e, v in costs(straight) if e == "1"}
    assert len(set(finals.values())) == 4
    # in two parts: one epoch with two runs at once, one thread each (each run's weights as if trained
    # alone on one thread), then --resume to two in this process (each run continues from its checkpoint)
    study(tmp_path, "parts", "--epochs", "1", "--threads", "2", "--jobs", "2")
    parts = study(tmp_path, "parts", "--epochs", "2", "--threads", "1", "--resume")
    assert costs(parts) == costs(straight)
    summary = json.loads((tmp_path / "parts" / "summary.json").read_text())
    assert summary["quantum"]["final_val_cost"] == [finals["quantum", s] for s in "01"]
    assert len(summary["classical"]["baseline_updates"]) == 2
    # a finished study resumed with the same epochs trains nothing more and reports the same
    machines = (tmp_path / "parts" / "quantum-s0" / "machines.json").read_text()
    again = study(tmp_path, "parts", "--epochs", "2", "--threads", "2", "--jobs", "2", "--resume",
                  "--docs", str(tmp_path / "docs"))
    assert costs(again) == costs(straight)
    assert (tmp_path / "parts" / "quantum-s0" / "machines.json").read_text() == machines  # no machine trained it
    with (tmp_path / "docs" / "compare_heads.csv").open() as f:
        docs = list(csv.DictReader(f))
    assert sorted((r["kind"], r["seed"], r["epoch"], float(r["val_cost"])) for r in docs) == sorted(costs(straight))
    assert summary["claim"]["overall"] in ("supported", "contradicted", "undecided")


def test_finished_runs_carried_as_text_alone_report_the_same(tmp_path: Path) -> None:
    """A study moved without its finished runs' checkpoints (as one committed to git) resumes from
    their config.toml, metrics.csv and untrained.json; it cannot extend them."""
    import shutil

    straight = study(tmp_path, "straight", "--epochs", "2", "--threads", "1", "--seeds", "1")
    carried = tmp_path / "carried"
    shutil.copytree(tmp_path / "straight", carried)
    removed = sorted(carried.glob("*/checkpoints"))
    assert [c.parent.name for c in removed] == ["classical-s0", "quantum-s0"]  # the loop below has work
    for ckpts in removed:
        shutil.rmtree(ckpts)
    (carried / "compare.csv").unlink()
    again = study(tmp_path, "carried", "--epochs", "2", "--threads", "1", "--seeds", "1", "--resume")
    assert again == straight  # every column, to the last digit
    with pytest.raises(ConfigError, match="no checkpoint to continue from"):
        study(tmp_path, "carried", "--epochs", "3", "--threads", "1", "--seeds", "1", "--resume")
    with pytest.raises(ConfigError, match="another configuration"):
        study(tmp_path, "carried", "--epochs", "2", "--seeds", "1", "--resume", "--set", "train.lr=0.01")


def test_study_options_are_checked(tmp_path: Path) -> None:
    study(tmp_path, "s", "--epochs", "1", "--threads", "1", "--seeds", "1")
    with pytest.raises(ConfigError, match="already holds a study"):
        study(tmp_path, "s", "--epochs", "1")
    with pytest.raises(ConfigError, match="another configuration"):
        study(tmp_path, "s", "--epochs", "1", "--seeds", "1", "--resume", "--set", "train.lr=0.01")
    with pytest.raises(ConfigError, match="no study to resume"):
        study(tmp_path, "nothing", "--epochs", "1", "--resume")
    with pytest.raises(ConfigError, match="--run-id"):
        main([*TINY, "--runs-dir", str(tmp_path), "--resume"])
    with pytest.raises(ConfigError, match="--jobs"):
        main([*TINY, "--runs-dir", str(tmp_path), "--jobs", "0"])
    with pytest.raises(ConfigError, match="--margin"):
        main([*TINY, "--runs-dir", str(tmp_path), "--margin", "0"])


def test_report_tests_the_final_costs_against_scipy() -> None:
    rows = []
    finals = {"quantum": [5.0, 5.2, 5.1, 4.9], "classical": [5.3, 5.4, 5.6, 5.25]}
    for kind, vals in finals.items():
        for s, v in enumerate(vals):
            rows.append({"kind": kind, "seed": s, "epoch": -1, "val_cost": 9.0})
            rows.append({"kind": kind, "seed": s, "epoch": 0, "val_cost": v + 1.0, "baseline_updates": 0})
            rows.append({"kind": kind, "seed": s, "epoch": 1, "val_cost": v, "baseline_updates": s})
    rep = report(rows)
    assert rep["quantum"]["final_val_cost"] == finals["quantum"]
    assert rep["classical"]["baseline_updates"] == [0, 1, 2, 3]
    assert math.isclose(rep["difference"], 5.05 - 5.3875)
    assert math.isclose(rep["welch_p"], stats.ttest_ind(finals["quantum"], finals["classical"], equal_var=False).pvalue)
    # every quantum run below every classical run: the exact two-sided U-test's smallest p, 2/70
    assert math.isclose(rep["mann_whitney_p"], 2 / 70)
    lo, hi = rep["difference_ci95"]
    assert lo < rep["difference"] < hi < 0


def rows_of(curves: dict[str, list[list[float]]]) -> list[dict[str, float | int | str]]:
    """Study rows from per-kind, per-seed validation curves (untrained point 9.0)."""
    rows: list[dict[str, float | int | str]] = []
    for kind, runs in curves.items():
        for s, curve in enumerate(runs):
            rows.append({"kind": kind, "seed": s, "epoch": -1, "val_cost": 9.0, "baseline_updates": ""})
            rows += [{"kind": kind, "seed": s, "epoch": e, "val_cost": v, "baseline_updates": e}
                     for e, v in enumerate(curve)]
    return rows


def test_two_samples_interval_is_welchs_by_hand() -> None:
    va, vb = [5.0, 5.2, 5.1, 4.9], [5.3, 5.4, 5.6, 5.25]
    t = two_samples(va, vb)
    # by hand: variances 0.016667 and 0.025625, Welch-Satterthwaite degrees of freedom
    sa, sb = 0.05 / 3 / 4, (0.0875 ** 2 + 0.0125 ** 2 + 0.2125 ** 2 + 0.1375 ** 2) / 3 / 4
    dof = (sa + sb) ** 2 / (sa ** 2 / 3 + sb ** 2 / 3)
    half = stats.t.ppf(0.975, dof) * math.sqrt(sa + sb)
    assert t["difference_ci95"] == pytest.approx([-0.3375 - half, -0.3375 + half])
    # the interval excludes 0 exactly when Welch's two-sided p is below 0.05
    assert (t["difference_ci95"][1] < 0) == (t["welch_p"] < 0.05)
    assert "difference_ci95" not in two_samples([5.0], [5.1, 5.2])


@pytest.mark.parametrize(("lo", "hi", "expected"), [
    (-0.3, -0.1, "supported"),     # better, surely
    (-0.1, 0.15, "supported"),     # at worst 0.15 worse, inside the margin of 0.2
    (0.05, 0.15, "supported"),     # worse, but surely within the margin
    (0.05, 0.4, "undecided"),      # surely worse, but not surely by more than the margin
    (0.25, 0.4, "contradicted"),   # surely worse by more than the margin
    (-0.1, 0.4, "undecided"),      # too wide to say
    (0.2, 0.3, "undecided"),       # the lower end at the margin: not past it
])
def test_verdict_reads_the_interval_against_the_margin(lo: float, hi: float, expected: str) -> None:
    assert verdict({"difference_ci95": [lo, hi]}, margin=0.2) == expected
    assert verdict({"difference": lo}, margin=0.2) == "undecided"


def test_the_claim_is_judged_on_final_costs_and_on_curve_means() -> None:
    # quantum ends level with classical but gets there later: "as well as" holds, "as fast" fails
    classical = [[7.0 + d, 6.0 + d, 5.0 + d] for d in (0.0, 0.02, -0.02, 0.01)]
    slow = [[8.0 + d, 7.0 + d, 5.0 + d] for d in (0.01, -0.01, 0.02, 0.0)]
    rep = report(rows_of({"quantum": slow, "classical": classical}), margin_pct=1.0)
    assert rep["quantum"]["curve_mean"] == pytest.approx([sum(c) / 3 for c in slow])
    assert rep["claim"]["margin"] == pytest.approx(0.01 * statistics.fmean(c[-1] for c in classical))
    curve_mean = statistics.fmean(statistics.fmean(c) for c in classical)
    assert rep["claim"]["margin_speed"] == pytest.approx(0.01 * curve_mean)
    assert (rep["claim"]["final"], rep["claim"]["speed"], rep["claim"]["overall"]) == \
        ("supported", "contradicted", "contradicted")
    # the same curves a side: supported; one noisy run a side: undecided
    rep = report(rows_of({"quantum": classical, "classical": classical}))
    assert rep["claim"]["overall"] == "supported"
    noisy = [[7.0, 6.0, 5.0], [7.5, 6.5, 6.0], [7.0, 6.0, 4.6], [7.2, 5.5, 5.4]]
    rep = report(rows_of({"quantum": noisy, "classical": classical}))
    assert rep["claim"]["final"] == "undecided"
    assert rep["claim"]["overall"] == "undecided"


def test_docs_rows_have_the_issues_columns(tmp_path: Path) -> None:
    rows = rows_of({"quantum": [[6.0, 5.0]], "classical": [[6.5, 5.5]]})
    write_docs(list(reversed(rows)), tmp_path, "t")
    with (tmp_path / "compare_heads.csv").open() as f:
        got = list(csv.reader(f))
    assert got[0] == ["kind", "seed", "epoch", "val_cost", "baseline_updates"]
    assert got[1:] == [["quantum", "0", "-1", "9.0", "0"], ["quantum", "0", "0", "6.0", "0"],
                       ["quantum", "0", "1", "5.0", "1"], ["classical", "0", "-1", "9.0", "0"],
                       ["classical", "0", "0", "6.5", "0"], ["classical", "0", "1", "5.5", "1"]]
    assert (tmp_path / "compare_heads.png").stat().st_size > 0


def test_sigterm_checkpoints_every_run_in_progress_and_leaves_no_worker(tmp_path: Path) -> None:
    """SIGTERM to a parallel study: each worker checkpoints its run mid-epoch, queued runs never
    start, the study says how to continue and exits 0; --resume continues from those checkpoints."""
    import signal
    import subprocess
    import sys
    import time

    from learner.checkpoint import checkpoint_files, version_of
    from tests.helpers import ENV, pids

    args = [*TINY, "--batches", "400", "--epochs", "3", "--runs-dir", str(tmp_path), "--run-id", "term",
            "--jobs", "2", "--threads", "2"]
    p = subprocess.Popen([sys.executable, "-m", "experiments.compare_heads", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, env=ENV)
    runs = [tmp_path / "term" / f"{kind}-s0" for kind in ("quantum", "classical")]
    deadline = time.monotonic() + 300  # a bound against hangs, not a timing assertion
    while not all((r / "progress.json").exists() for r in runs) and time.monotonic() < deadline:
        time.sleep(0.5)  # each run has taken a step (the trainer's heartbeat): there is something to save
    workers = children(p.pid)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0 and "stopped; every run checkpointed" in out, out
    for r in runs:
        versions = [version_of(f) for f in checkpoint_files(r / "checkpoints")]
        assert versions and 0 < versions[-1] < 400, (r, versions)  # mid-epoch 0
    assert not (tmp_path / "term" / "quantum-s1").exists()  # queued runs never started
    assert not pids("--run-id term") and len(workers) >= 2
    gone(workers)


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(x) for x in (task / "children").read_text().split()]
    return out


def gone(pids: list[int]) -> None:
    import time

    def running(q: int) -> bool:  # a zombie (exited, not yet reaped by whoever adopted it) has stopped
        try:
            return "zombie" not in Path(f"/proc/{q}/status").read_text()
        except OSError:
            return False

    deadline = time.monotonic() + 120  # a bound against hangs, not a timing assertion
    while any(running(q) for q in pids) and time.monotonic() < deadline:
        time.sleep(0.5)
    alive = [q for q in pids if running(q)]
    assert not alive, f"workers left running: {alive}"


def test_a_killed_study_leaves_no_worker_training(tmp_path: Path) -> None:
    """SIGKILL to the study (no handler runs): its workers get SIGTERM from the kernel (the parent's
    death signal) and stop instead of training on as orphans; what they save is intact."""
    import signal
    import subprocess
    import sys
    import time

    from learner.checkpoint import checkpoint_files, load_checkpoint
    from tests.helpers import ENV

    args = [*TINY, "--batches", "400", "--epochs", "3", "--runs-dir", str(tmp_path), "--run-id", "kill",
            "--jobs", "2", "--threads", "2"]
    err = tmp_path / "study.err"
    with err.open("w") as f:
        p = subprocess.Popen([sys.executable, "-m", "experiments.compare_heads", *args], stdout=subprocess.DEVNULL,
                             stderr=f, env=ENV)
    runs = [tmp_path / "kill" / f"{kind}-s0" for kind in ("quantum", "classical")]
    deadline = time.monotonic() + 300  # a bound against hangs, not a timing assertion
    while not all((r / "progress.json").exists() for r in runs) and time.monotonic() < deadline:
        time.sleep(0.5)  # each run has taken a step: there is something to save
    workers = children(p.pid)
    p.send_signal(signal.SIGKILL)
    p.wait(60)
    gone(workers)
    # what a worker saved on the way out is intact (under load a save can be cut short: seen once,
    # an empty checkpoints folder; never a damaged file, the writes are atomic)
    saved = [f for r in runs for f in checkpoint_files(r / "checkpoints")]
    if not saved:  # both saves cut short (seen on a loaded machine): the workers are gone, asserted above
        pytest.skip("neither worker's save finished before it stopped: no file to check for integrity; the "
                    f"study's last words: {err.read_text()[-1500:]}")
    for f in saved:
        assert load_checkpoint(f)["version"] > 0


def test_the_power_monte_carlo_judges_drawn_studies_by_the_verdict_rule() -> None:
    import numpy as np

    from experiments.power import shares

    rng = np.random.default_rng(0)
    assert shares(0.0, 0.01, 0.0, 0.01, 5, 1.0, 50, rng)["supported"] == 1.0  # equal, tight: within the margin
    assert shares(10.0, 0.01, 0.0, 0.01, 5, 1.0, 50, rng)["contradicted"] == 1.0  # far worse than the margin
    s = shares(1.0, 0.5, 0.0, 0.5, 4, 1.0, 400, rng)  # the truth on the margin: mostly undecided
    assert s["undecided"] > 0.8 and abs(sum(s.values()) - 1.0) < 1e-12
