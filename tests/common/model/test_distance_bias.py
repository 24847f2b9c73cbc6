"""Distance-aware attention (model.distance_bias): off, Kool's model to the parameter; on, the
scores a plain reference computes, in the encoder and in the decoder."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from common.config import ConfigError, config_from_dict, load_config
from common.model.attention import LOG_EPS, MultiHeadAttention, QuantumCompat, distance_terms
from common.model.policy import AttentionModel
from common.quantum.analytic import pair_expectations
from common.vrp import generate, replay
from common.vrp.env import Instances, VRPState
from learner.checkpoint import latest_checkpoint, load_checkpoint
from tests.helpers import small_config

ROOT = Path(__file__).resolve().parents[3]


def _double(inst: Instances) -> Instances:
    return type(inst)(inst.locs.double(), inst.demand.double(), inst.capacity.double(), inst.split)


def _model(preset: str, bias: str, seed: int = 0) -> AttentionModel:
    cfg = small_config(preset)
    cfg.model.distance_bias = bias
    torch.manual_seed(seed)
    return AttentionModel(cfg.validate()).double()


@pytest.mark.parametrize("kind", ["icam", "linear", "log"])
def test_distance_terms_equal_a_loop_over_pairs(kind: str) -> None:
    locs = torch.rand(2, 7, 2, dtype=torch.float64)
    g = distance_terms(kind, locs)
    assert g is not None
    for b in range(2):
        for i in range(7):
            for j in range(7):
                d = math.dist(locs[b, i].tolist(), locs[b, j].tolist())
                want = {"icam": math.log(7) * d, "linear": d, "log": math.log(d + LOG_EPS)}[kind]
                assert abs(float(g[b, i, j]) - want) < 1e-12
    assert distance_terms("none", locs) is None


def test_off_adds_no_parameter_and_every_shipped_checkpoint_loads_strictly() -> None:
    """The shipped models know nothing of the bias: their state_dicts are the model's, key for key."""
    shipped = sorted((ROOT / "pretrained").iterdir())
    assert len(shipped) >= 7
    for d in shipped:
        state = load_checkpoint(latest_checkpoint(d))
        cfg = config_from_dict(state["config"])
        assert cfg.model.distance_bias == "none"
        policy = AttentionModel(cfg)
        policy.load_state_dict(state["model"], strict=True)
        assert not [k for k in policy.state_dict() if "alpha" in k]


@pytest.mark.parametrize("preset", ["kool-cvrp20", "paper"])
def test_the_encoders_biased_scores_equal_a_plain_softmax(preset: str) -> None:
    """A layer's output with the bias is out(concat_m softmax(u_m - alpha_m g) v_m), the scores u
    and the values from the layer's own projections (classical and quantum heads)."""
    cfg = small_config(preset)
    m = cfg.model
    torch.manual_seed(1)
    mha = MultiHeadAttention(m.embed_dim, m.classical_heads, m.quantum_heads, m.orientation, "learned",
                             "icam").double()
    with torch.no_grad():
        mha.dist_alpha.copy_(torch.rand(mha.num_heads, dtype=torch.float64) * 3)
    h = torch.randn(3, 9, m.embed_dim, dtype=torch.float64)
    g = distance_terms("icam", torch.rand(3, 9, 2, dtype=torch.float64))
    u = mha.compatibility(h)  # no bias: the heads' own scores
    attn = torch.softmax(u - mha.dist_alpha[None, :, None, None] * g[:, None], -1)
    want = mha.out((attn @ mha._values(h)).transpose(1, 2).reshape(3, 9, -1))
    assert torch.allclose(mha(h, g), want, atol=1e-10)
    assert torch.allclose(mha.compatibility(h, g), u - mha.dist_alpha[None, :, None, None] * g[:, None])


def test_quantum_heads_on_external_expectations_take_the_same_bias() -> None:
    """Hardware-in-the-loop scores (expectation values from outside) get the bias as the analytic ones."""
    cfg = small_config("paper")
    m = cfg.model
    torch.manual_seed(2)
    mha = MultiHeadAttention(m.embed_dim, 0, m.quantum_heads, m.orientation, "learned", "linear").double()
    h = torch.randn(2, 6, m.embed_dim, dtype=torch.float64)
    g = distance_terms("linear", torch.rand(2, 6, 2, dtype=torch.float64))
    analytic = mha(h, g)
    head = mha.head_modules()[0]
    assert isinstance(head, QuantumCompat)
    head.expectations = lambda key, query: pair_expectations(key[:, :, None], query[:, :, :, None], m.orientation)
    assert torch.allclose(mha(h, g), analytic, atol=1e-10)


@pytest.mark.parametrize("preset", ["kool-cvrp20", "kool-sdvrp20", "paper"])
def test_zero_alphas_route_as_the_model_without_the_bias(preset: str) -> None:
    plain, biased = _model(preset, "none"), _model(preset, "icam")
    missing, unexpected = biased.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all("alpha" in k for k in missing)
    with torch.no_grad():
        for name, p in biased.named_parameters():
            if "alpha" in name:
                p.zero_()
    plain.eval()
    biased.eval()
    inst = _double(generate(small_config(preset).problem, 16, 3))
    with torch.no_grad():
        a, b = plain.decode(inst, "greedy"), biased.decode(inst, "greedy")
    assert torch.equal(a.actions, b.actions) and torch.allclose(a.log_likelihood, b.log_likelihood, atol=1e-10)


@pytest.mark.parametrize("preset", ["kool-cvrp20", "kool-sdvrp20"])
def test_teacher_forcing_equals_decoding_with_the_bias_and_every_alpha_gets_a_gradient(preset: str) -> None:
    policy = _model(preset, "icam", seed=4)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "alpha" in name:
                p.copy_(torch.rand_like(p) * 2)
    inst = _double(generate(small_config(preset).problem, 12, 5))
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(1))
    ll = policy.evaluate(inst, out.actions)
    assert torch.allclose(out.log_likelihood, ll.detach(), atol=1e-9)
    assert replay(inst, out.actions).valid.all()
    ll.sum().backward()
    alphas = {n: p.grad for n, p in policy.named_parameters() if "alpha" in n}
    assert len(alphas) == small_config(preset).model.encoder_layers + 2  # each layer's, the glimpse's, the logits'
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in alphas.values())


def test_a_dominant_logit_bias_decodes_the_nearest_feasible_node() -> None:
    """With the logits' alpha far above the clipped logits (|.| <= 10), greedy decoding is the
    nearest-neighbour rule: at every step the feasible node nearest the current one (reference:
    a loop in float64 over the env's mask, the distances recomputed)."""
    policy = _model("kool-cvrp20", "linear", seed=5)
    with torch.no_grad():
        policy.logit_alpha.fill_(1e7)
    policy.eval()
    inst = _double(generate(small_config("kool-cvrp20").problem, 8, 6))
    with torch.no_grad():
        got = policy.decode(inst, "greedy").actions
    state, steps, gaps = VRPState.initialize(inst), [], []
    while not state.all_finished():
        feas = state.feasible()
        here = inst.locs.gather(1, state.current[:, None, None].expand(-1, 1, 2))
        d = (inst.locs - here).norm(dim=-1).masked_fill(~feas, float("inf"))
        two = d.topk(2, largest=False).values
        gaps.append(torch.where(torch.isfinite(two[:, 1]), two[:, 1] - two[:, 0], torch.inf))
        a = d.argmin(-1)
        steps.append(a)
        state = state.update(a)
    assert min(float(g.min()) for g in gaps) > 1e-5  # no near tie in these instances: the rule is well defined
    want = torch.stack(steps, 1)
    assert torch.equal(got[:, :want.shape[1]], want) and not got[:, want.shape[1]:].any()


def test_an_unknown_distance_bias_is_refused_in_one_line() -> None:
    with pytest.raises(ConfigError, match="model.distance_bias: 'cosine'"):
        load_config("kool-cvrp20", overrides=["model.distance_bias=cosine"])
