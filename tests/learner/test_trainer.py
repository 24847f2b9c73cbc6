"""The trainer: serial training measurably learns; the one loop with any rollout source.

(Short seeded runs on 2 cores.)"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import torch

from common.config import Config
from common.model.policy import AttentionModel
from common.vrp import generate
from common.wire.messages import RolloutBatch
from learner.checkpoint import latest_checkpoint, load_checkpoint
from learner.core import AdmittedBatch, LearnerCore, StepStats
from learner.intake import Admitted, Intake
from learner.sources import InProcessActor
from learner.trainer import Trainer
from tests.helpers import small_config
from tests.learning import CONTROL, check, learn


@pytest.mark.parametrize("update", ["reinforce", CONTROL])
def test_classical_policy_learns_kool_cvrp20(tmp_path: Path, update: str) -> None:
    """kool-cvrp20 shrunk (d 64, 2 layers), 2 epochs x 40 batches x 128, t-test baseline: the greedy
    validation cost ends below the case's bound (Kool's fully trained model: 6.40 on this
    distribution), the sampled cost falls and the t-test replaces the baseline; with the advantages
    negated (tests/learning.py, CONTROL) the cost stays above the bound. The bound lies between the
    spreads over seeds of the trained runs and of runs with the advantages shuffled (docs/testing.md)."""
    run = tmp_path / "run"
    got = learn("classical", run, update)
    assert (run / "metrics.csv").read_text().count("\n") == 3
    check(got, "classical", update)
    if update == "reinforce":
        assert got.rows[-1]["cost"] < got.rows[0]["cost"]
        assert got.rows[-1]["baseline_updates"] >= 1


# --------------------------------------------------------------------------- one loop, two sources
def _weights(t: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in t.core.policy.state_dict().items()}


def test_fused_encode_trains_the_same_weights_as_separate_encodes(tmp_path: Path) -> None:
    """The in-process actor's fused encode (one encoder pass with gradients, sampling from the
    detached embeddings) is an optimisation only: the same seeds give the same weights as sampling
    and the update each encoding the batch."""
    cfg = small_config("kool-cvrp20", epochs=2)
    fused = Trainer(cfg, tmp_path / "fused", progress=False)
    fused.run()
    separate = Trainer(small_config("kool-cvrp20", epochs=2), tmp_path / "separate", progress=False)
    separate.run(source=InProcessActor(separate.cfg, fused=False))
    a, b = _weights(fused), _weights(separate)
    assert fused.core.version == separate.core.version == 4
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6), k


class _Interrupted(InProcessActor):
    """The in-process actor, with Ctrl-C arriving while batch `at` of the run is drawn."""

    def __init__(self, cfg: Config, at: int) -> None:
        super().__init__(cfg)
        self.at, self.calls = at, 0

    def next(self) -> AdmittedBatch | None:
        self.calls += 1
        if self.calls == self.at:
            raise KeyboardInterrupt
        return super().next()


def test_ctrl_c_mid_epoch_checkpoints_and_resume_gives_the_straight_runs_weights(tmp_path: Path) -> None:
    """Serial mode, Ctrl-C in the middle of an epoch: the loop's final checkpoint holds the updates
    so far (and the sampler), and the resumed run ends with the weights of a run never stopped
    (both on this machine: the equality is promised per machine, docs/testing.md)."""
    cfg = small_config("kool-cvrp20", epochs=2, batches_per_epoch=4)
    straight = Trainer(cfg, tmp_path / "straight", progress=False)
    straight.run()
    run = tmp_path / "stopped"
    stopped = Trainer(small_config("kool-cvrp20", epochs=2, batches_per_epoch=4), run, progress=False)
    with pytest.raises(KeyboardInterrupt):
        stopped.run(source=_Interrupted(stopped.cfg, at=7))  # after 4 + 2 updates
    ck = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    assert (ck["version"], ck["epoch"], ck["epoch_steps"]) == (6, 1, 2)
    assert "sampler" in ck["source"]
    resumed = Trainer.resume(run, progress=False)
    rows = resumed.run()
    assert [r["epoch"] for r in rows] == [1] and resumed.core.version == straight.core.version == 8
    a, b = _weights(straight), _weights(resumed)
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6), k


def test_ctrl_c_in_the_epoch_end_resumes_to_the_straight_run_without_an_extra_step(tmp_path: Path) -> None:
    """Ctrl-C while the epoch end runs (its validation here), after the epoch's last step: the
    checkpoint taken before the epoch end stands, and the resumed run does the epoch end and no
    further step of that epoch (a study's run once took 51 steps in a 50-step epoch this way).
    Every resumed row, the interrupted epoch's included, is the straight run's."""
    cfg = small_config("kool-cvrp20", epochs=2, batches_per_epoch=4)
    straight = Trainer(cfg, tmp_path / "straight", progress=False)
    straight_rows = straight.run()
    run = tmp_path / "stopped"
    stopped = Trainer(small_config("kool-cvrp20", epochs=2, batches_per_epoch=4), run, progress=False)
    validate, calls = stopped.core.validate, []

    def interrupted(inst: Any) -> float:
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return validate(inst)

    stopped.core.validate = interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        stopped.run()
    ck = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    assert (ck["version"], ck["epoch"], ck["epoch_steps"]) == (4, 0, 4)
    assert len(ck["epoch_partial"]["steps"]) == 4 and ck["metrics"] == []
    resumed = Trainer.resume(run, progress=False)
    rows = resumed.run()
    assert [r["epoch"] for r in rows] == [0, 1] and resumed.core.version == straight.core.version == 8
    for mine, theirs in zip(rows, straight_rows):
        for key in ("version", "cost", "baseline_cost", "loss", "grad_norm", "val_cost", "baseline_updates",
                    "accepted_batches", "win_rate"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-4, abs=1e-6, nan_ok=True), key
    assert rows[0]["epoch_s"] > 0 and rows[0]["instances_per_s"] > 0
    a, b = _weights(straight), _weights(resumed)
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6), k


def test_a_resumed_epochs_row_covers_the_steps_before_the_checkpoint(tmp_path: Path) -> None:
    """Ctrl-C mid-epoch: the resumed epoch's row averages all its steps (the checkpoint carries
    those taken before it), as the straight run's row does."""
    cfg = small_config("kool-cvrp20", epochs=1, batches_per_epoch=4)
    straight_rows = Trainer(cfg, tmp_path / "straight", progress=False).run()
    run = tmp_path / "stopped"
    stopped = Trainer(small_config("kool-cvrp20", epochs=1, batches_per_epoch=4), run, progress=False)
    with pytest.raises(KeyboardInterrupt):
        stopped.run(source=_Interrupted(stopped.cfg, at=3))  # after 2 of the 4 updates
    rows = Trainer.resume(run, progress=False).run()
    assert rows[0]["accepted_batches"] == straight_rows[0]["accepted_batches"] == 4
    for key in ("cost", "baseline_cost", "loss", "grad_norm", "val_cost"):
        assert rows[0][key] == pytest.approx(straight_rows[0][key], rel=1e-4), key


class _Scripted:
    """A rollout source handing out given admitted batches (as if from an older policy version),
    recording what the loop tells it, and asking the loop to stop after `stop_after` batches."""

    def __init__(self, batches: list[Admitted], stop_after: int) -> None:
        self.batches, self.stop_after = batches, stop_after
        self.handed = 0
        self.steps: list[str] = []
        self.epochs = 0
        self.loaded: dict[str, Any] | None = None
        self.opened = self.closed = False

    def open(self, core: LearnerCore) -> None:
        self.opened = True

    def next(self) -> AdmittedBatch | None:
        if self.handed % 3 == 2:  # nothing ready now and then: the loop asks again
            self.handed += 1
            return None
        a = self.batches[self.handed % len(self.batches)]
        r = AdmittedBatch(a, time.perf_counter(), behaviour_ll=a.batch.log_likelihood)  # claims believed: a test source
        self.handed += 1
        return r

    def stopped(self) -> bool:
        return len(self.steps) >= self.stop_after

    def after_step(self, r: AdmittedBatch, s: StepStats) -> None:
        self.steps.append(s.skipped or "taken")

    def after_epoch(self) -> None:
        self.epochs += 1

    def epoch_extra(self) -> dict[str, Any]:
        return {"dropped_batches": 7 * (self.epochs + 1), "rejected_batches": 1}

    def state_dict(self) -> dict[str, Any]:
        return {"handed": self.handed}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loaded = state

    def close(self) -> None:
        self.closed = True


def test_the_loop_with_any_source_counts_epochs_and_checkpoints_the_sources_state(tmp_path: Path) -> None:
    """The loop both modes share, fed by a scripted source: an epoch is `batches_per_epoch` updates,
    the source's columns reach the metrics rows, a stop request ends the loop mid-epoch with a
    checkpoint holding the source's state, and importance weights apply to off-policy batches."""
    cfg = small_config("kool-cvrp20", epochs=5, batches_per_epoch=2)
    intake = Intake(cfg)
    core0 = LearnerCore(cfg)
    batches = []
    for k in range(2):
        seed = 100 + k
        inst = generate(cfg.problem, cfg.train.batch_size, seed)
        with torch.no_grad():
            roll = core0.policy.decode(inst, "sample", torch.Generator().manual_seed(k))
        batches.append(intake.check(RolloutBatch("a0", 0, k, 0, None, inst, roll.actions, roll.cost,
                                                 roll.log_likelihood + 0.5, None, seed)))
    src = _Scripted(batches, stop_after=5)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    rows = t.run(source=src)
    assert src.opened and src.closed and src.loaded == {}
    assert src.steps == ["taken"] * 5 and src.epochs == 2 and t.core.version == 5
    assert [r["epoch"] for r in rows] == [0, 1] and [r["dropped_batches"] for r in rows] == [7, 14]
    assert all(r["accepted_batches"] == 2 and r["rejected_batches"] == 1 for r in rows)
    # the batches came from version 0 with a higher likelihood than under the learner: weights < 1
    assert all(0.0 < r["importance"] < 1.0 for r in rows) and rows[0]["policy_lag"] == 0.5
    ck = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints"))
    assert (ck["version"], ck["epoch"], ck["epoch_steps"]) == (5, 2, 1)  # stopped one update into epoch 2
    assert ck["source"] == {"handed": src.handed} and len(ck["metrics"]) == 2
    again = Trainer.resume(tmp_path / "run", progress=False)
    src2 = _Scripted(batches, stop_after=1)
    again.run(source=src2)
    assert src2.loaded == {"handed": src.handed}


# --------------------------------------------------------------------------- train.init (fine-tuning)
def _params(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.named_parameters()}


def test_train_init_starts_a_new_run_from_another_runs_weights_and_a_resume_does_not_reread_it(
        tmp_path: Path) -> None:
    """A general-cvrp run (sizes 20..30 here) started from a kool-cvrp20 run's checkpoint: its
    parameters and its baseline's frozen copy are the source's before the first step, it trains,
    and its resume continues from its own checkpoint with the source folder gone."""
    source = Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "source", progress=False)
    source.run()
    want = _params(source.core.policy)
    cfg = small_config("general-cvrp", epochs=2, init=str(tmp_path / "source"))
    cfg.problem.num_customers_max = 30
    tuned = Trainer(cfg, tmp_path / "tuned", progress=False)
    got = _params(tuned.core.policy)
    frozen = tuned.core.baseline.frozen_policy()
    assert frozen is not None and want.keys() == got.keys()
    for k in want:
        assert torch.equal(want[k], got[k]), k
        assert torch.equal(want[k], dict(frozen.named_parameters())[k]), k
    fresh = Trainer(small_config("general-cvrp", epochs=2), tmp_path / "fresh", progress=False)
    assert any(not torch.equal(want[k], v) for k, v in _params(fresh.core.policy).items())
    tuned.run(epochs=1)
    assert tuned.core.version == 2
    assert any(not torch.equal(want[k], v) for k, v in _params(tuned.core.policy).items())
    after = _params(tuned.core.policy)
    (tmp_path / "source").rename(tmp_path / "moved")
    resumed = Trainer.resume(tmp_path / "tuned", progress=False)
    for k, v in _params(resumed.core.policy).items():
        assert torch.equal(after[k], v), k
    resumed.run()
    assert resumed.core.version == 4


def test_train_init_without_warmup_baselines_each_episode_with_the_loaded_policys_greedy_route(
        tmp_path: Path) -> None:
    """No warm-up (a trained start needs none): the first batch's baseline costs are the source
    policy's greedy costs (the same preset and seed: the same norm calibration set)."""
    source = Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "source", progress=False)
    source.run()
    ckpt = latest_checkpoint(tmp_path / "source" / "checkpoints")
    t = Trainer(small_config("kool-cvrp20", epochs=1, init=str(ckpt), warmup_epochs=0), tmp_path / "t",
                progress=False)
    assert t.core.baseline.needs_rollout
    inst = generate(t.cfg.problem, 32, 99)
    source.core.policy.eval()
    with torch.no_grad():
        want = source.core.policy.decode(inst, "greedy").cost
    got = t.core.baseline.from_rollout(inst, torch.zeros(32), None)
    assert torch.allclose(got, want, rtol=1e-5), (got[:4], want[:4])


def test_train_init_refuses_another_model_another_kind_a_missing_file_and_nonfinite_weights(
        tmp_path: Path) -> None:
    from common.errors import ConfigError
    from learner.checkpoint import save_checkpoint

    source = Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "source", progress=False)
    source.run()
    src = str(tmp_path / "source")
    other = small_config("kool-cvrp20", init=src)
    other.model.embed_dim = 48
    with pytest.raises(ConfigError, match=r"train.init: .* holds another model: model.embed_dim 32 \(this run: 48\)"):
        Trainer(other, tmp_path / "a", progress=False)
    sd = Trainer(small_config("kool-sdvrp20", epochs=1), tmp_path / "sd", progress=False)
    sd.run()
    with pytest.raises(ConfigError, match=r"problem.kind 'sdvrp' \(this run: 'cvrp'\)"):
        Trainer(small_config("kool-cvrp20", init=str(tmp_path / "sd")), tmp_path / "b", progress=False)
    wider = small_config("kool-sdvrp20", init=src)
    wider.model.embed_dim = 48  # another model of the other kind: refused as before
    with pytest.raises(ConfigError, match=r"holds another model: problem.kind 'cvrp' \(this run: 'sdvrp'\); "
                                          r"model.embed_dim 32 \(this run: 48\)"):
        Trainer(wider, tmp_path / "b2", progress=False)
    with pytest.raises(ConfigError, match=r"train.init: checkpoint not found"):
        Trainer(small_config("kool-cvrp20", init=str(tmp_path / "nothing.pt")), tmp_path / "c", progress=False)
    state = load_checkpoint(src)
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name] = state["model"][name].clone().fill_(float("nan"))
    bad = save_checkpoint(tmp_path / "bad", 1, state)
    with pytest.raises(ConfigError, match=r"non-finite weights"):
        Trainer(small_config("kool-cvrp20", init=str(bad)), tmp_path / "d", progress=False)


def test_a_cvrp_model_starts_an_sdvrp_run_as_the_same_policy(tmp_path: Path) -> None:
    """CVRP -> SDVRP (train.init): every parameter the CVRP model's, the remaining-demand projection
    zero, so on SDVRP routes (splits included) both give the same log-likelihoods; the run trains
    it away from zero."""
    from learner.trainer import init_weights

    source = Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "source", progress=False)
    source.run()
    cfg = small_config("kool-sdvrp20", epochs=1, init=str(tmp_path / "source"))
    weights = init_weights(cfg)
    assert weights is not None
    state = load_checkpoint(tmp_path / "source")["model"]
    assert set(weights) - set(state) == {"project_dynamic.weight"}
    assert all(torch.equal(weights[k], v) for k, v in state.items())
    assert not bool(weights["project_dynamic.weight"].any())
    cvrp = AttentionModel(source.cfg)
    cvrp.load_state_dict(state)
    sdvrp = AttentionModel(cfg)
    sdvrp.load_state_dict(weights)
    cvrp.eval(), sdvrp.eval()
    inst = generate(cfg.problem, 16, 5)  # demands up to 23 of capacity 10: splits
    with torch.no_grad():
        routes = sdvrp.decode(inst, "sample", torch.Generator().manual_seed(0))
        served = [int((routes.actions[b] == c).sum()) for b in range(16) for c in range(1, inst.num_nodes)]
        assert max(served) > 1  # some customer visited twice: a split delivery
        want = cvrp.evaluate(inst, routes.actions)
        got = sdvrp.evaluate(inst, routes.actions)
    assert bool(torch.isfinite(got).all()) and torch.allclose(got, want, atol=1e-4)
    assert torch.allclose(got, routes.log_likelihood, atol=1e-4)
    tuned = Trainer(cfg, tmp_path / "tuned", progress=False)
    tuned.run()
    assert bool(tuned.core.policy.project_dynamic.weight.detach().abs().sum() > 0)


def test_a_resume_inside_an_epoch_end_makes_the_straight_runs_baseline_decisions(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The paper rule's streak across a stop in the epoch end (after the baseline's epoch end has
    counted the epoch, in the validation that follows): the checkpoint taken before the epoch end
    holds the streak, the win counts and the held set's state once, so the resumed run's
    decisions -- streak, update or not -- equal the straight run's epoch for epoch. (A study run
    resumed this way before that checkpoint existed counted an epoch twice: japan30 quantum seed 3
    updated at epoch 11 with its streak at 10 only at epoch 12.)"""
    from learner.baselines import RolloutBaseline

    decisions: list[tuple[int, int, bool]] = []
    epoch_end = RolloutBaseline.epoch_end

    def spy(self: RolloutBaseline, policy: Any, epoch: int) -> bool:
        update = epoch_end(self, policy, epoch)
        decisions.append((epoch, self.consecutive, update))
        return update

    monkeypatch.setattr(RolloutBaseline, "epoch_end", spy)

    def cfg() -> Any:
        c = small_config("kool-cvrp20", epochs=8, batches_per_epoch=3)
        c.train.baseline, c.train.lr, c.train.warmup_epochs = "paper", 1e-4, 0
        return c

    straight_rows = Trainer(cfg(), tmp_path / "straight", progress=False).run()
    straight = list(decisions)
    mid = next(e for e, streak, _ in straight if streak >= 2)  # a stop in the middle of a streak
    decisions.clear()
    run = tmp_path / "stopped"
    stopped = Trainer(cfg(), run, progress=False)
    validate = stopped.core.validate

    def interrupted(inst: Any) -> float:
        if stopped.core.epoch == mid and stopped.ending:
            raise KeyboardInterrupt
        return validate(inst)

    stopped.core.validate = interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        stopped.run()
    assert decisions[-1][0] == mid  # the baseline had counted epoch `mid` when the stop came
    decisions.clear()
    rows = Trainer.resume(run, progress=False).run()
    assert decisions == [d for d in straight if d[0] >= mid]  # epoch `mid` counted once, then the same
    assert [r["baseline_updates"] for r in rows] == [r["baseline_updates"] for r in straight_rows[mid:]]
