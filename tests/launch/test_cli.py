"""Bad input to every entry point: one line on stderr starting `error:`, exit 2, no traceback.

Each entry point is run once as a process (`python -m ...`: its `__main__` wiring and the exit code
the shell sees); the other cases call the same `run_main(main, argv)` in this process (`call_module`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import BAD_INSTANCES, call_module
from tests.helpers import run_module as run

# the cases run as processes: one per entry point
AS_PROCESS = {"unknown preset", "checkpoint not found", "--max-inflight must be > 0", "--publish-every must be > 0",
              "--rounds must be > 0"}


@pytest.mark.parametrize(
    "args, needle",
    [
        (["-m", "launch.local", "--preset", "nope"], "unknown preset"),
        (["-m", "launch.local", "--set", "train.lr=-1"], "train.lr must be positive"),
        (["-m", "launch.local", "--set", "train.batch_size=abc"], "bad value for train.batch_size"),
        (["-m", "launch.local", "--set", "model.nonsense=1"], "unknown config field model.nonsense"),
        (["-m", "launch.local", "--actors", "0", "--epochs", "0"], "--epochs must be >= 1"),
        (["-m", "launch.local", "--actors", "0", "--threads", "-1"], "--threads must be >= 0"),
        (["-m", "launch.eval", "--checkpoint", "/nonexistent.pt", "--instances", "kool-cvrp20", "--out", "x"],
         "checkpoint not found"),
        (["-m", "launch.eval", "--checkpoint", "CKPT", "--instances", "kool-cvrp20", "--decode", "beam",
          "--out", "x"], "--decode must be"),
        (["-m", "launch.eval", "--checkpoint", "CKPT", "--instances", "BAD", "--out", "x"], "negative demand"),
        (["-m", "launch.local", "--actors", "2", "--set", "train.batch_size=-4"], "train.batch_size"),
        (["-m", "launch.local", "--actors", "2", "--run-id", "a/b"], "run id 'a/b' must be 1-64"),
        (["-m", "actors", "--run-id", "r", "--max-inflight", "0"], "--max-inflight must be > 0"),
        (["-m", "learner", "--run-id", "r", "--publish-every", "0"], "--publish-every must be > 0"),
        (["-m", "qpu_gateway", "--run-id", "r", "--rounds", "0"], "--rounds must be > 0"),
        (["-m", "qpu_gateway", "--run-id", "r", "--chip", "square:0x3"], "a lattice needs rows, cols >= 1"),
        (["-m", "qpu_gateway", "--run-id", "r", "--readout-p01", "0.7"], "noise p01 = 0.7 must be in [0, 0.5)"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path: Path, checkpoint: Path, args: list[str], needle: str) -> None:
    bad = tmp_path / "bad.vrp"
    bad.write_text(BAD_INSTANCES["negative"][0])
    args = [str(checkpoint) if a == "CKPT" else str(bad) if a == "BAD" else a for a in args]
    if "launch.local" in args:
        args += ["--runs-dir", str(tmp_path)]
    r = run(*args) if needle in AS_PROCESS else call_module(*args[1:])
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_local_states_the_gateway_cost_per_batch() -> None:
    import re

    from common.config import load_config
    from launch.local import gateway_cost
    from qpu_gateway.jobs import settings_per_circuit

    cfg = load_config("paper", overrides=["train.batch_size=16"])
    text = gateway_cost(cfg, "factorized", 500)
    n, heads, layers = cfg.problem.num_customers + 1, cfg.model.quantum_heads, cfg.model.encoder_layers
    per_state = settings_per_circuit("factorized", "QK")
    per_job = heads * n * (per_state["key"] + per_state["query"])  # one circuit per node, role and setting
    pairs = heads * n * n * settings_per_circuit("line6", "QK")["pair"]
    nums = [int(x.replace(",", "")) for x in re.findall(r"([\d,]+) circuits", text)]
    assert nums[0] == 2 * 16 * layers * per_job and nums[-1] == 2 * 16 * layers * pairs
    assert "s per batch" in text and "probe failed" not in text
    assert "no quantum" in gateway_cost(load_config("kool-cvrp20"), "factorized", 500)


def test_resume_takes_only_epochs_and_says_when_there_is_nothing_to_do(tmp_path, capsys) -> None:
    import tomllib

    import pytest

    from common.errors import ConfigError
    from launch.local import main

    tiny = ["--set", "train.val_size=8", "--set", "train.ttest_size=8", "--set", "model.embed_dim=16",
            "--set", "model.ff_hidden=16", "--no-rerun", "--no-progress", "--runs-dir", str(tmp_path)]
    assert main(["--preset", "kool-cvrp20", "--epochs", "1", "--batches", "1", "--batch-size", "8", *tiny,
                 "--run-id", "r"]) == 0
    with pytest.raises(ConfigError, match=r"only --epochs may change \(got --preset, --set, --batch-size\)"):
        main(["--resume", "r", "--runs-dir", str(tmp_path), "--preset", "kool-cvrp20", "--batch-size", "32",
              "--set", "model.embed_dim=64"])
    capsys.readouterr()
    assert main(["--resume", "r", "--runs-dir", str(tmp_path), "--no-rerun"]) == 0
    assert "is complete: 1 of 1 epochs done" in capsys.readouterr().out
    assert main(["--resume", "r", "--runs-dir", str(tmp_path), "--no-rerun", "--no-progress", "--epochs", "2"]) == 0
    saved = tomllib.loads((tmp_path / "r" / "config.toml").read_text())
    assert saved["train"]["epochs"] == 2 and saved["model"]["embed_dim"] == 16  # extended, nothing else changed
    listed = r"unknown config field train\.nosuch \(the fields of \[train\]: .*batch_size"
    with pytest.raises(ConfigError, match=listed):
        main(["--set", "train.nosuch=1", "--runs-dir", str(tmp_path)])
