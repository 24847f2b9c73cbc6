"""The Attention Model: sampling and teacher-forced evaluation agree; decode modes behave."""

from __future__ import annotations

import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import generate, replay
from tests.helpers import small_config


@pytest.mark.parametrize("preset", ["kool-cvrp20", "kool-sdvrp20", "paper", "paper-classical"])
@pytest.mark.parametrize("norm", ["batch", "instance", "layer"])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_sampled_log_likelihood_equals_evaluation(preset: str, norm: str, mode: str) -> None:
    """The actor's log p (step by step) equals the learner's (teacher forcing) for the same weights."""
    cfg = small_config(preset)
    cfg.model.normalization = norm
    cfg.model.ff_dropout = 0.0  # dropout draws a new mask per encoder pass (the fused encode shares one)
    torch.manual_seed(0)
    policy = AttentionModel(cfg).double()
    getattr(policy, mode)()
    inst = generate(cfg.problem, 24, 5)
    inst = type(inst)(inst.locs.double(), inst.demand.double(), inst.capacity.double(), inst.split)
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(1))
        ll = policy.evaluate(inst, out.actions)
    assert torch.isfinite(ll).all()
    assert torch.allclose(out.log_likelihood, ll, atol=1e-9)
    traj = replay(inst, out.actions)
    assert traj.valid.all() and torch.allclose(traj.cost, out.cost)


def test_evaluate_gradient_flows_and_invalid_routes_get_minus_inf() -> None:
    cfg = small_config("kool-cvrp20")
    policy = AttentionModel(cfg)
    inst = generate(cfg.problem, 8, 0)
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(0))
    ll = policy.evaluate(inst, out.actions)
    ll.sum().backward()
    assert all(p.grad is not None for p in policy.parameters() if p.requires_grad)
    bad = out.actions.clone()
    bad[:, 0] = 0  # depot first while demand remains
    assert torch.isinf(policy.evaluate(inst, bad)).all()


def test_greedy_is_deterministic_and_best_of_k_is_no_worse_than_its_samples() -> None:
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    policy = AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 10, 3)
    with torch.no_grad():
        a = policy.decode(inst, "greedy")
        b = policy.decode(inst, "greedy")
        assert torch.equal(a.actions, b.actions)
        best = policy.best_of(inst, 16, torch.Generator().manual_seed(2))
        again = policy.decode(inst.repeat(16), "sample", torch.Generator().manual_seed(2))
    assert torch.allclose(best.cost, again.cost.view(10, 16).min(1).values)
    assert torch.allclose(replay(inst, best.actions).cost, best.cost)


def test_compiled_decoder_step_gives_the_eager_routes() -> None:
    """train.compile_decoder: the same routes and log-likelihoods (to float rounding), for each of two
    models with different weights (the compiled step must read the calling model's parameters)."""
    cfg = small_config("kool-sdvrp20")
    torch.manual_seed(0)
    a, b = AttentionModel(cfg).eval(), AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 64, 5)
    with torch.no_grad():
        eager = [(m.decode(inst, "greedy"), m.decode(inst, "sample", torch.Generator().manual_seed(1)))
                 for m in (a, b)]
        for m in (a, b):
            m.compiled_decoder = True
        comp = [(m.decode(inst, "greedy"), m.decode(inst, "sample", torch.Generator().manual_seed(1)))
                for m in (a, b)]
    assert not torch.equal(eager[0][0].actions, eager[1][0].actions)  # the two models do differ
    for (eg, es), (cg, cs) in zip(eager, comp):
        assert torch.equal(eg.actions, cg.actions) and torch.equal(es.actions, cs.actions)
        assert torch.allclose(eg.cost, cg.cost) and torch.allclose(es.log_likelihood, cs.log_likelihood, atol=1e-4)


def test_attention_paths_from_the_config_follow_the_model_heads() -> None:
    """The Rerun blueprint is made from the configuration before the model exists: its paths must
    be the model's own heads, in order (classical then quantum, per encoder layer)."""
    from common.config import load_config
    from learner.trainer import attention_paths

    for preset, over in [("paper", []), ("kool-cvrp20", []),
                         ("paper", ["model.classical_heads=2", "model.quantum_heads=3", "model.encoder_layers=2"])]:
        cfg = load_config(preset, overrides=over)
        model = AttentionModel(cfg)
        from_model = [f"layer{k}/{h:02d}-{kind}" for k, layer in enumerate(model.encoder_layers())
                      for h, kind in enumerate(layer.mha.head_kinds())]
        assert from_model == attention_paths(cfg)
        assert len(from_model) == cfg.model.encoder_layers * (cfg.model.classical_heads + cfg.model.quantum_heads)


def test_ff_dropout_acts_in_train_mode_only_and_keeps_the_weights_names() -> None:
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    plain = AttentionModel(cfg)
    cfg.model.ff_dropout = 0.5
    dropped = AttentionModel(cfg)
    assert plain.state_dict().keys() == dropped.state_dict().keys()
    dropped.load_state_dict(plain.state_dict())
    inst = generate(cfg.problem, 8, 2)
    with torch.no_grad():
        dropped.eval()
        plain.eval()
        assert torch.equal(dropped.encode(inst), plain.encode(inst))  # no dropout in eval mode
        dropped.train()
        a, b = dropped.encode(inst), dropped.encode(inst)
        assert not torch.equal(a, b)  # a fresh mask each pass


def test_fixed_quantum_weights_are_equal_and_not_trained() -> None:
    cfg = small_config("paper")
    cfg.model.quantum_weights = "fixed"
    policy = AttentionModel(cfg)
    heads = [m for m in policy.modules() if type(m).__name__ == "QuantumCompat"]
    assert heads and all(torch.equal(h.obs_weights, torch.full_like(h.obs_weights, 4.5)) for h in heads)
    inst = generate(cfg.problem, 8, 2)
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(0))
    policy.evaluate(inst, out.actions).sum().backward()
    assert all(h.obs_weights.grad is None for h in heads)
    assert any(p.grad is not None for p in policy.parameters())


def test_norms_calibrated_on_several_sizes_are_the_mean_of_each_sizes_batch_statistics() -> None:
    """calibrate_norms on a set across sizes: each norm's running mean and variance are the means
    of the statistics it would hold calibrated on each batch alone (the train-mode batch statistics,
    recomputed here from the normalised layers' inputs)."""
    cfg = small_config("general-cvrp")
    policy = AttentionModel(cfg)
    sets = [generate(cfg.problem, 6, 1, n=8), generate(cfg.problem, 5, 2, n=15), generate(cfg.problem, 7, 3, n=30)]
    norms = [m for m in policy.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert norms

    inputs: dict[int, list[torch.Tensor]] = {i: [] for i in range(len(norms))}
    def keep(i: int):  # type: ignore[no-untyped-def]
        return lambda _m, x, _y: inputs[i].append(x[0].detach().reshape(-1, x[0].shape[-1]))

    hooks = [m.register_forward_hook(keep(i)) for i, m in enumerate(norms)]
    policy.calibrate_norms(sets)
    for h in hooks:
        h.remove()
    for i, m in enumerate(norms):
        assert len(inputs[i]) == len(sets)
        mean = torch.stack([x.mean(0) for x in inputs[i]]).mean(0)
        var = torch.stack([x.var(0, unbiased=True) for x in inputs[i]]).mean(0)
        assert m.running_mean is not None and m.running_var is not None
        torch.testing.assert_close(m.running_mean, mean, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(m.running_var, var, rtol=1e-4, atol=1e-5)
    assert policy.training  # the mode it was in

    one = AttentionModel(cfg)
    one.load_state_dict(policy.state_dict())
    one.calibrate_norms(sets[1])  # one batch: that batch's statistics
    two = AttentionModel(cfg)
    two.load_state_dict(policy.state_dict())
    two.calibrate_norms([sets[1]])
    for a, b in zip(one.state_dict().values(), two.state_dict().values()):
        assert torch.equal(a, b)
    key = next(k for k in one.state_dict() if k.endswith("running_mean"))
    assert not torch.allclose(one.state_dict()[key], policy.state_dict()[key])  # the sizes' statistics differ
