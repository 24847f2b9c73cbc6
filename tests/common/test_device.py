"""train.device and train.precision: devices resolved or refused in one line; bf16 autocast keeps
costs, logits, log-likelihoods, the quantum heads and every stored tensor in fp32."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from common import device as dev
from common.config import load_config
from common.errors import ConfigError
from common.model.attention import QuantumCompat, _quantum_attention
from common.model.policy import AttentionModel
from common.vrp import generate, replay
from learner.checkpoint import latest_checkpoint, load_checkpoint, policy_from_checkpoint
from learner.trainer import Trainer
from tests.helpers import call_module, small_config

HAS_CUDA = torch.cuda.is_available()


def test_devices_resolve_or_are_refused_clearly() -> None:
    assert dev.resolve_device("cpu") == torch.device("cpu")
    assert dev.resolve_device("auto").type == ("cuda" if HAS_CUDA else "mps" if torch.backends.mps.is_available()
                                               else "cpu")
    for bad in ("gpu", "cuda:x", "", "tpu:0"):
        with pytest.raises(ConfigError, match="train.device must be cpu, cuda, cuda:N, mps or auto"):
            dev.resolve_device(bad)
    with pytest.raises(ConfigError, match="train.device must be"):
        load_config("kool-cvrp20", overrides=["train.device=gpu"])
    with pytest.raises(ConfigError, match="train.precision must be fp32, bf16 or auto"):
        load_config("kool-cvrp20", overrides=["train.precision=fp16"])
    if not HAS_CUDA:
        with pytest.raises(ConfigError, match="no CUDA device here"):
            dev.resolve_device("cuda:0")
    elif torch.cuda.device_count() < 8:
        with pytest.raises(ConfigError, match="CUDA device"):
            dev.resolve_device("cuda:7")


@pytest.mark.skipif(HAS_CUDA, reason="this machine has CUDA")
def test_an_absent_device_is_one_line_and_exit_2(tmp_path: Path) -> None:
    r = call_module("launch.local", "--runs-dir", str(tmp_path), "--set", "train.device=cuda")
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert r.returncode == 2 and len(lines) == 1 and "no CUDA device here" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not any(tmp_path.iterdir())  # nothing written


def test_auto_precision_follows_the_probe(monkeypatch: pytest.MonkeyPatch) -> None:
    cpu = torch.device("cpu")
    assert dev.autocast_dtype("fp32", cpu) is None and dev.autocast_dtype("bf16", cpu) is torch.bfloat16
    monkeypatch.setattr(dev, "PROBE_GAIN", 2.0)  # the suite's in-process runs stay fp32 (tests/conftest.py)
    for gain, want in ((3.0, torch.bfloat16), (1.2, None)):
        dev.bf16_pays.cache_clear()
        monkeypatch.setattr(dev, "bf16_gemm_gain", lambda g=gain: g)
        assert dev.autocast_dtype("auto", cpu) is want
    dev.bf16_pays.cache_clear()
    monkeypatch.undo()
    gain = dev.bf16_gemm_gain(rows=256, reps=2)
    assert gain > 0 and gain == gain


def _bf16(preset: str) -> AttentionModel:
    cfg = small_config(preset)
    cfg.train.precision = "bf16"
    cfg.model.ff_dropout = 0.0  # one dropout mask per encoder pass would separate sampling and evaluation
    torch.manual_seed(0)
    return AttentionModel(cfg)


@pytest.mark.parametrize("preset", ["kool-cvrp20", "paper"])
def test_bf16_keeps_costs_logits_and_likelihoods_in_fp32(preset: str) -> None:
    """Under bf16 the embeddings are bf16, but routes are feasible, their costs are the env's
    fp32 replay, log-likelihoods are fp32, and sampling and teacher forcing agree closely."""
    policy = _bf16(preset)
    inst = generate(small_config(preset).problem, 64, 3)
    with torch.no_grad():
        assert policy.encode(inst).dtype == torch.bfloat16
        roll = policy.decode(inst, "sample", torch.Generator().manual_seed(1))
    assert roll.log_likelihood.dtype == torch.float32 and roll.cost.dtype == torch.float32
    traj = replay(inst, roll.actions)
    assert bool(traj.valid.all()) and torch.equal(traj.cost, roll.cost)
    ll = policy.evaluate(inst, roll.actions)
    assert ll.dtype == torch.float32 and bool(torch.isfinite(ll).all())
    # the same bf16 matmuls in another grouping (one step vs all steps at once): close, not equal
    gap = (ll.detach() - roll.log_likelihood).abs()
    assert bool((gap <= 0.05 + 0.01 * roll.log_likelihood.abs()).all()), float(gap.max())
    ll.sum().backward()
    assert all(p.grad is None or (p.grad.dtype == torch.float32 and bool(torch.isfinite(p.grad).all()))
               for p in policy.parameters())


def test_quantum_heads_compute_in_fp32_under_bf16() -> None:
    head = QuantumCompat(32, 2)
    h = torch.randn(4, 6, 32)
    vm = torch.randn(4, 2, 6, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _quantum_attention(head, h.bfloat16(), vm.bfloat16())
    ref = _quantum_attention(head, h.bfloat16().float(), vm.bfloat16().float())
    assert out.dtype == torch.float32 and torch.equal(out, ref)


def test_a_bf16_run_stores_fp32_weights_that_load_anywhere(tmp_path: Path) -> None:
    cfg = small_config("kool-cvrp20", epochs=1)
    cfg.train.precision = "bf16"
    Trainer(cfg, tmp_path / "run", progress=False).run()
    state = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    floats = [t for t in state["model"].values() if t.is_floating_point()]
    assert floats and all(t.dtype == torch.float32 and t.device.type == "cpu" for t in floats)
    policy, _, _ = policy_from_checkpoint(tmp_path / "run", precision="fp32")
    assert policy.amp_dtype is None
    inst = generate(cfg.problem, 16, 9)
    with torch.no_grad():
        out = policy.decode(inst, "greedy")
    assert bool(replay(inst, out.actions).valid.all())


@pytest.mark.parametrize(("gain", "want"), [(3.0, "bf16"), (1.2, "fp32")])
def test_auto_is_resolved_once_and_recorded_where_a_run_says_what_it_used(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, gain: float, want: str) -> None:
    """The default `auto` becomes fp32 or bf16 at the learner's start: config.toml, the checkpoint,
    machines.json and the policy say the same; an actor takes the learner's choice from its weights."""
    import json
    import types

    from actors.core import ActorCore
    from learner.checkpoint import load_checkpoint_with_path
    from learner.trainer import Trainer

    monkeypatch.setattr(dev, "PROBE_GAIN", 2.0)
    monkeypatch.setattr(dev, "bf16_gemm_gain", lambda: gain)
    dev.bf16_pays.cache_clear()
    try:
        cfg = small_config("kool-cvrp20", epochs=1, batches_per_epoch=1)
        assert cfg.train.precision == "auto"
        trainer = Trainer(cfg, tmp_path / "r", progress=False)
        assert trainer.core.policy.precision == want
        trainer.run()
    finally:
        dev.bf16_pays.cache_clear()
    assert f'precision = "{want}"' in (tmp_path / "r" / "config.toml").read_text()
    state, _ = load_checkpoint_with_path(tmp_path / "r")
    assert state["config"]["train"]["precision"] == want
    assert json.loads((tmp_path / "r" / "machines.json").read_text())[-1]["precision"] == want
    # an actor started with its own preset (precision auto) samples in the learner's precision
    own = small_config("kool-cvrp20")
    msg = types.SimpleNamespace(config=state["config"], config_hash=own.model_hash())
    assert ActorCore("a0", 0, own)._model(msg).precision == want  # type: ignore[arg-type]
