"""The Attention Model policy (Kool, van Hoof & Welling 2019) with pluggable encoder heads.

The policy only maps instances to actions and log-likelihoods; the algorithm lives in learner/.

Decoding runs the env step by step (greedy or sampling). Evaluating *given* actions (teacher
forcing) needs no loop through the model: the env is replayed first (cheap), which fixes every
step's current node, load, remaining demand and mask, and then the decoder runs on all steps at
once as one batched attention. That is what makes the learner's REINFORCE step fast, and it is
also what the distributed learner does with the actors' routes. Both paths share `_step_logits`.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.config import Config
from common.device import autocast_dtype
from common.model.attention import EncoderLayer, distance_terms
from common.vrp.env import Instances, Trajectory, VRPState, as_sets, max_steps, replay


class DecodeTimeout(Exception):
    """decode() ran past the policy's `deadline` (launch.eval's --time-limit)."""


CHOICE_TOL = 1e-3
"""How far a route's step may be from the policy's own choice and still count as it
(`AttentionModel.own_choices`): float rounding of another process, another batch shape or another
CPU kind is ~1e-6; a route that deviates only within this margin gains nothing measurable."""


@dataclass
class Rollout:
    """actions [B, T] (0-padded after the return), log_likelihood [B] (sum of log p), cost [B];
    beyond_fleet [B] bool: more vehicles than the instance's fleet (None without a fleet bound)."""

    actions: Tensor
    log_likelihood: Tensor
    cost: Tensor
    beyond_fleet: Tensor | None = None

    def rank(self) -> Tensor:
        """[B] the order best-of selections use: cost, with every solution beyond its fleet after
        every one within it."""
        if self.beyond_fleet is None:
            return self.cost
        return torch.where(self.beyond_fleet, self.cost + self.cost.abs().max() + 1.0, self.cost)

    def rows(self, rows: Tensor) -> Rollout:
        return Rollout(self.actions[rows], self.log_likelihood[rows], self.cost[rows],
                       None if self.beyond_fleet is None else self.beyond_fleet[rows])

    def best_in_groups(self, k: int) -> Rollout:
        """The best row (`rank`) of each run of k consecutive rows: [B * k] -> [B]."""
        idx = self.rank().view(-1, k).argmin(1)
        return self.rows(torch.arange(idx.shape[0], device=idx.device) * k + idx)


@dataclass
class DecoderCache:
    """Per-instance decoder inputs computed once from the embeddings h [B, N, d]."""

    fixed: Tensor  # [B, 1, H * dk] projection of the mean embedding
    step_h: Tensor  # [B, N, H * dk] projection of each node as the current node
    glimpse_k: Tensor  # [B, H, N, dk]
    glimpse_v: Tensor  # [B, H, N, dk]
    logit_k: Tensor  # [B, N, d]
    dist: Tensor | None = None  # [B, N, N] the distance terms of the decoder's bias (model.distance_bias)
    pair_d: Tensor | None = None  # [B, N, N] distances, for the local view (model.local_k)
    locs: Tensor | None = None  # [B, N, 2] coordinates, for the local view


LOCAL_FEATURES = 6  # per neighbour: dx, dy and d over the view's radius, remaining demand, is-depot, load left
LOCAL_HIDDEN = 64


class LocalView(nn.Module):
    """ELG's local policy (Gao et al. 2024), in our form: at each step, the current node's k nearest
    feasible nodes, each seen as (dx, dy, d) relative to the current node and divided by the
    distance of the farthest of them (the view's radius: the same features at any instance size
    or scale), its remaining demand and whether it is the depot, with the vehicle's load left; an
    MLP scores each, and the scores are added to the global logits of those nodes (0 elsewhere)."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(nn.Linear(LOCAL_FEATURES, LOCAL_HIDDEN), nn.ReLU(),
                                 nn.Linear(LOCAL_HIDDEN, LOCAL_HIDDEN), nn.ReLU(), nn.Linear(LOCAL_HIDDEN, 1))

    def neighbours(self, pair_d: Tensor, locs: Tensor, current: Tensor, load: Tensor, remaining: Tensor,
                   feasible: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(indices [B, T, k], features [B, T, k, LOCAL_FEATURES], valid [B, T, k]): the k nearest
        feasible nodes of each step's current node (fewer feasible: the rest invalid, zeros)."""
        b, t = current.shape
        n = pair_d.shape[-1]
        k = min(self.k, n)
        row = pair_d.gather(1, current[:, :, None].expand(-1, -1, n)).masked_fill(~feasible, float("inf"))
        dsel, idx = row.topk(k, -1, largest=False)  # [B, T, k], nearest first
        valid = torch.isfinite(dsel)
        d = torch.where(valid, dsel, torch.zeros_like(dsel))
        radius = d.amax(-1, keepdim=True).clamp_min(1e-9)
        here = locs.gather(1, current[:, :, None].expand(-1, -1, 2))  # [B, T, 2]
        there = locs.gather(1, idx.reshape(b, t * k, 1).expand(-1, -1, 2)).view(b, t, k, 2)
        rel = (there - here[:, :, None]) / radius[..., None]
        feats = torch.cat([rel, (d / radius)[..., None], remaining.gather(2, idx)[..., None],
                           (idx == 0).to(d.dtype)[..., None], load[:, :, None, None].expand(-1, -1, k, 1).to(d.dtype)],
                          -1)
        return idx, feats * valid[..., None], valid

    def forward(self, pair_d: Tensor, locs: Tensor, current: Tensor, load: Tensor, remaining: Tensor,
                feasible: Tensor) -> Tensor:
        """The local logits [B, T, N] (0 outside each step's view)."""
        idx, feats, valid = self.neighbours(pair_d, locs, current, load, remaining, feasible)
        s = self.mlp(feats).squeeze(-1)
        s = (s.float() if s.dtype in (torch.bfloat16, torch.float16) else s) * valid
        return torch.zeros(feasible.shape, dtype=s.dtype, device=s.device).scatter_add(2, idx, s)


class AttentionModel(nn.Module):
    def __init__(self, cfg: Config) -> None:
        super().__init__()
        m = cfg.model
        d = m.embed_dim
        self.embed_dim = d
        self.decoder_heads = m.decoder_heads
        self.key_dim = d // m.decoder_heads
        self.tanh_clip = m.tanh_clip
        self.dynamic = cfg.dynamic_demand
        self.embed_depot = nn.Linear(2, d)
        self.embed_node = nn.Linear(3, d)
        self.layers = nn.ModuleList(
            EncoderLayer(m) for _ in range(m.encoder_layers)
        )
        hk = self.decoder_heads * self.key_dim
        # The glimpse query has H * dk dims (= d unless d is not a multiple of H).
        self.project_fixed = nn.Linear(d, hk, bias=False)
        self.project_step = nn.Linear(d + 1, hk, bias=False)  # [current node embedding, load left]
        self.project_nodes = nn.Linear(d, 2 * hk + d, bias=False)  # glimpse keys, values, logit keys
        self.project_dynamic = nn.Linear(1, 2 * hk + d, bias=False) if self.dynamic else None
        self.project_out = nn.Linear(hk, d, bias=False)
        self.distance_bias = m.distance_bias
        if m.distance_bias != "none":  # the decoder's distance bias from the current node: per glimpse head, logits
            self.glimpse_alpha = nn.Parameter(torch.ones(m.decoder_heads))
            self.logit_alpha = nn.Parameter(torch.ones(()))
        self.local = LocalView(m.local_k) if m.local_k > 0 else None
        self.compiled_decoder = cfg.train.compile_decoder  # decode() uses the compiled step (see _decoder_step)
        self.deadline: float | None = None  # time.monotonic() after which decode() raises DecodeTimeout
        self.precision = cfg.train.precision  # fp32, bf16 or auto (resolved for the device the model is on)

    @property
    def amp_dtype(self) -> torch.dtype | None:
        """torch.bfloat16 when the matmuls autocast to bf16 on the parameters' device, else None."""
        return autocast_dtype(self.precision, self.embed_depot.weight.device)

    def _amp(self) -> contextlib.AbstractContextManager[object]:
        """bf16 autocast on the parameters' device when the precision asks for it."""
        dtype = self.amp_dtype
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.embed_depot.weight.device.type, dtype=dtype)

    # ----------------------------------------------------------------------------- encoder
    def encoder_layers(self) -> list[EncoderLayer]:
        return [layer for layer in self.layers if isinstance(layer, EncoderLayer)]

    def encode_start(self, inst: Instances) -> Tensor:
        """The initial embeddings [B, N, d] (before the encoder layers)."""
        depot = self.embed_depot(inst.locs[:, :1])
        nodes = self.embed_node(torch.cat([inst.locs[:, 1:], inst.scaled_demand[:, 1:, None]], -1))
        return torch.cat([depot, nodes], 1)

    def distance_terms(self, inst: Instances) -> Tensor | None:
        """g(d) [B, N, N] of the attention's distance bias (common/model/attention.py), None when off."""
        return distance_terms(self.distance_bias, inst.locs)

    def encode(self, inst: Instances) -> Tensor:
        """h [B, N, d]: embeddings of the depot (node 0) and the customers [x, y, demand/capacity]."""
        g = self.distance_terms(inst)
        with self._amp():
            h = self.encode_start(inst)
            for layer in self.layers:
                h = layer(h, g)
        return h

    @torch.no_grad()
    def calibrate_norms(self, inst: Instances | Sequence[Instances]) -> None:
        """Set batch-norm running statistics to the exact statistics of `inst` (train-mode pass);
        for several batches (a set across sizes), the mean of each batch's statistics, the sizes
        weighted alike: what a training batch of one size sees, averaged over the sizes.

        Eval-mode decoding (greedy baseline, validation, evaluation) uses running statistics; with
        momentum 0.1 they lag the weights early in training. The learner recalibrates them at each
        epoch end on a fixed set, so eval-mode routes reflect the current weights.
        """
        norms = [m for m in self.modules() if isinstance(m, nn.BatchNorm1d)]
        if not norms:
            return
        was = self.training
        saved = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative average: one pass gives the batch's exact statistics
        self.train()
        for batch in as_sets(inst):  # momentum None: the running statistics average the passes
            self.encode(batch)
        for m, mom in zip(norms, saved):
            m.momentum = mom
        self.train(was)

    def precompute(self, h: Tensor, inst: Instances | None = None) -> DecoderCache:
        """The decoder's per-instance inputs; `inst` (the instances of `h`) is needed when the model
        has a distance bias."""
        if (self.distance_bias != "none" or self.local is not None) and inst is None:
            raise ValueError("precompute: a model with a distance bias or a local view needs the instances")
        with self._amp():
            cache = self._precompute(h)
        if inst is not None:
            cache.dist = self.distance_terms(inst)
            if self.local is not None:
                cache.locs = inst.locs
                cache.pair_d = torch.cdist(inst.locs, inst.locs)
        return cache

    def _precompute(self, h: Tensor) -> DecoderCache:
        b, n, d = h.shape
        hk = self.decoder_heads * self.key_dim
        gk, gv, lk = self.project_nodes(h).split([hk, hk, d], -1)
        w_h = self.project_step.weight[:, :d]

        def heads(x: Tensor) -> Tensor:  # contiguous, so that no step copies it again
            return x.reshape(b, n, self.decoder_heads, self.key_dim).transpose(1, 2).contiguous()

        return DecoderCache(
            fixed=self.project_fixed(h.mean(1))[:, None],
            step_h=h @ w_h.t(),
            glimpse_k=heads(gk),
            glimpse_v=heads(gv),
            logit_k=lk.contiguous(),
        )

    # ----------------------------------------------------------------------------- decoder
    def next_logits(self, cache: DecoderCache, state: VRPState, feasible: Tensor,
                    step: Callable[..., Tensor] | None = None) -> Tensor:
        """Masked logits [B, N] of the next node at `state` (`feasible`: its mask), in the model's
        precision; `step`: `_step_logits` or its compiled form (`decode`'s choice)."""
        cap = state.inst.capacity[:, None]
        with self._amp():
            return (step or AttentionModel._step_logits)(
                self, cache, state.current[:, None], state.load_left[:, None] / cap,
                (state.remaining / cap)[:, None], feasible[:, None],
            )[:, 0]

    def _step_logits(self, c: DecoderCache, current: Tensor, load: Tensor, remaining: Tensor,
                     feasible: Tensor) -> Tensor:
        """Masked logits [B, T, N] for T decoder steps at once.

        current [B, T] (long), load [B, T] and remaining [B, T, N] scaled by capacity, feasible [B, T, N].
        """
        b, t = current.shape
        d, nh, dk = self.embed_dim, self.decoder_heads, self.key_dim
        w_load = self.project_step.weight[:, d]
        cur_h = c.step_h.gather(1, current[:, :, None].expand(-1, -1, nh * dk))
        query = c.fixed + cur_h + load[:, :, None] * w_load  # [B, T, H * dk]
        qh = query.view(b, t, nh, dk).transpose(1, 2)  # [B, H, T, dk]
        compat = qh @ c.glimpse_k.transpose(-1, -2)  # [B, H, T, N]
        if self.project_dynamic is not None:
            wk, wv, wl = self.project_dynamic.weight[:, 0].split([nh * dk, nh * dk, d])
            # keys k_j + rem_j * wk: the dynamic part of q . k is (q . wk) * rem_j (linear).
            compat = compat + (qh @ wk.view(nh, dk, 1)) * remaining[:, None]
        compat = compat / math.sqrt(dk)
        near = None
        if c.dist is not None:  # the distance bias from each step's current node
            near = c.dist.gather(1, current[:, :, None].expand(-1, -1, c.dist.shape[-1]))  # [B, T, N]
            compat = compat - self.glimpse_alpha[None, :, None, None] * near[:, None].to(compat.dtype)
        compat = compat.masked_fill(~feasible[:, None], float("-inf"))
        attn = torch.softmax(compat, -1)
        glimpse = attn @ c.glimpse_v  # [B, H, T, dk]
        if self.project_dynamic is not None:
            glimpse = glimpse + (attn * remaining[:, None]).sum(-1, keepdim=True) * wv.view(nh, 1, dk)
        g = self.project_out(glimpse.transpose(1, 2).reshape(b, t, nh * dk))  # [B, T, d]
        logits = g @ c.logit_k.transpose(-1, -2)  # [B, T, N]
        if self.project_dynamic is not None:
            logits = logits + (g @ wl)[:, :, None] * remaining
        logits = logits.float()  # the clip, the mask and the softmax over nodes in fp32 whatever the precision
        logits = self.tanh_clip * torch.tanh(logits / math.sqrt(d))
        if near is not None:
            logits = logits - (self.logit_alpha * near).to(logits.dtype)
        if self.local is not None and c.pair_d is not None and c.locs is not None:
            logits = logits + self.local(c.pair_d, c.locs, current, load, remaining, feasible).to(logits.dtype)
        return logits.masked_fill(~feasible, float("-inf"))

    def decode(self, inst: Instances, mode: str = "greedy", generator: torch.Generator | None = None,
               h: Tensor | None = None, first: Tensor | None = None, uniforms: Tensor | None = None,
               count_first: bool = True) -> Rollout:
        """Construct routes step by step. mode: `greedy` or `sample`. `first` [B]: the first node
        to visit, forced where the mask allows it, else the mode's; its log-probability counted
        unless `count_first` is False (multi-start training: the start is not the policy's choice).
        `uniforms` [B, T >= max_steps] (sample): step t draws by inverse CDF from uniforms[:, t]
        instead of `generator`, so that a route can be checked to be the policy's own draw from
        those numbers (`own_choices`)."""
        if mode not in ("greedy", "sample"):
            raise ValueError(f"decode mode must be greedy or sample, got {mode!r}")
        if h is None:
            h = self.encode(inst)
        cache = self.precompute(h, inst)
        state = VRPState.initialize(inst)
        actions, logps = [], []
        limit = max_steps(inst)
        step = _decoder_step() if self.compiled_decoder else AttentionModel._step_logits
        while not state.all_finished():
            if state.steps >= limit:
                raise RuntimeError("decoder exceeded the episode-length bound (env bug)")
            if self.deadline is not None and time.monotonic() > self.deadline:
                raise DecodeTimeout(f"decoding stopped at step {state.steps} of at most {limit}: past the deadline")
            feas = state.feasible()
            logits = self.next_logits(cache, state, feas, step)
            logp = torch.log_softmax(logits, -1)
            if mode == "greedy":
                a = logp.argmax(-1)
            elif uniforms is not None:
                a = inverse_cdf(logp.exp(), uniforms[:, state.steps])
            else:
                a = torch.multinomial(logp.exp(), 1, generator=generator).squeeze(1)
            if first is not None and state.steps == 0:
                a = torch.where(feas.gather(1, first[:, None]).squeeze(1), first, a)
            actions.append(a)
            chosen = logp.gather(1, a[:, None]).squeeze(1)
            logps.append(torch.zeros_like(chosen) if first is not None and not count_first and state.steps == 0
                         else chosen)
            state = state.update(a)
        if not actions:  # nothing to deliver anywhere (e.g. every customer on a dedicated trip)
            actions.append(state.current.clone())
            logps.append(torch.zeros_like(state.length))
        acts = torch.stack(actions, 1)
        beyond = None if inst.fleet is None else state.trips > inst.fleet
        return Rollout(acts, torch.stack(logps, 1).sum(1), state.cost(), beyond)

    def evaluate(self, inst: Instances, actions: Tensor, h: Tensor | None = None,
                 traj: Trajectory | None = None, skip_first: bool = False) -> Tensor:
        """Log-likelihood [B] of given action sequences [B, T] (teacher forcing, all steps at once).

        Invalid sequences get -inf. `traj`: the routes' replay when the caller has it already (the
        learner's intake), else they are replayed here. `skip_first`: the first step not counted
        (a forced start: `decode(count_first=False)`).
        """
        if traj is None:
            traj = replay(inst, actions)
        logp = self._teacher_logp(inst, traj, h).gather(2, actions[:, :, None]).squeeze(2)
        ll = (logp[:, 1:] if skip_first else logp).sum(1)
        return torch.where(traj.valid, ll, torch.full_like(ll, float("-inf")))

    def _teacher_logp(self, inst: Instances, traj: Trajectory, h: Tensor | None) -> Tensor:
        """Log-probabilities [B, T, N] of every node at every step of replayed routes (one pass)."""
        if h is None:
            h = self.encode(inst)
        cache = self.precompute(h, inst)
        cap = inst.capacity[:, None]
        with self._amp():
            logits = self._step_logits(cache, traj.current, traj.load_left / cap,
                                       traj.remaining / cap[:, :, None], traj.feasible)
        return torch.log_softmax(logits, -1)

    @torch.no_grad()
    def own_choices(self, inst: Instances, actions: Tensor, mode: str, uniforms: Tensor | None = None,
                    traj: Trajectory | None = None, tol: float = CHOICE_TOL) -> Tensor:
        """[B] bool: whether each route is this policy's own decode of its instance, checked in one
        teacher-forced pass (no step loop): for `greedy`, every action a most probable node (within
        `tol` in log-probability: another process's float rounding); for `sample` with `uniforms`
        (`decode`'s), every action the inverse-CDF draw of that step's number (the number within
        `tol` of the action's CDF interval). Routes that break the env's rules are False."""
        if mode not in ("greedy", "sample") or (mode == "sample" and uniforms is None):
            raise ValueError(f"own_choices needs greedy, or sample with uniforms; got {mode!r}")
        was = self.training
        self.eval()
        try:
            if traj is None:
                traj = replay(inst, actions)
            logp = self._teacher_logp(inst, traj, None)
        finally:
            self.train(was)
        t = actions.shape[1]
        mine = logp.gather(2, actions[:, :, None]).squeeze(2)  # [B, T]
        if mode == "greedy":
            ok = mine >= logp.max(-1).values - tol
        else:
            assert uniforms is not None
            p = logp.exp()
            cdf = p.cumsum(-1)
            hi = cdf.gather(2, actions[:, :, None]).squeeze(2)
            lo = hi - mine.exp()
            u = uniforms[:, :t].to(cdf.dtype) * cdf[:, :, -1]
            ok = (u >= lo - tol) & (u <= hi + tol)
        # steps after a route's return are padding: the depot, the only feasible node, passes both
        return traj.valid & ok.all(1)

    @torch.no_grad()
    def best_of(self, inst: Instances, k: int, generator: torch.Generator | None = None,
                chunk: int = 4096) -> Rollout:
        """Best of k sampled routes per instance (lowest cost; within the fleet first, `Rollout.rank`);
        log_likelihood of the chosen one."""
        best: Rollout | None = None
        per = max(1, chunk // max(1, inst.batch_size))
        done = 0
        while done < k:
            r = min(per, k - done)
            rep = inst.repeat(r)
            cand = self.decode(rep, "sample", generator).best_in_groups(r)
            best = cand if best is None else _better(best, cand)
            done += r
        assert best is not None
        return best


def inverse_cdf(p: Tensor, u: Tensor) -> Tensor:
    """[B] the node whose CDF interval holds u [B] in [0, 1) scaled to p's total (p [B, N] >= 0):
    never a node of probability 0."""
    cdf = p.cumsum(-1)
    a = torch.searchsorted(cdf, (u.to(cdf.dtype) * cdf[:, -1])[:, None], right=True).squeeze(1)
    return a.clamp(max=p.shape[-1] - 1)


@torch.no_grad()
def greedy_costs(policy: AttentionModel, inst: Instances | Sequence[Instances], batch: int = 1024) -> Tensor:
    """Greedy costs (eval mode, the policy's mode restored) of one batch, or of several in turn
    (a set across sizes), concatenated; decoded `batch` instances at a time."""
    was = policy.training
    policy.eval()
    out = torch.cat([policy.decode(b.index(slice(i, i + batch)), "greedy").cost
                     for b in as_sets(inst) for i in range(0, b.batch_size, batch)])
    policy.train(was)
    return out


@torch.no_grad()
def best_augmented(policy: AttentionModel, inst: Instances, augment: int, samples: int = 0,
                   generator: torch.Generator | None = None) -> Rollout:
    """The best route per instance over `augment` views of its coordinates (Instances.augment: the
    symmetries, beyond 8 also rotated): greedy on each (samples 0), or the best of `samples`
    sampled routes on each (symmetries only: a rotated copy's scale would rank a fixed cost
    differently). Rotated copies' routes are ranked by their cost replayed on the original
    instance (a symmetry's copy has the original's lengths: its own cost ranks it)."""
    if samples and augment > 8:
        raise ValueError(f"sampling augments with at most the 8 symmetries, got {augment} views")
    aug = inst.augment(augment)
    out = policy.decode(aug, "greedy") if samples == 0 else policy.best_of(aug, samples, generator)
    if augment > 8:
        out.cost = replay(inst.repeat(augment), out.actions).cost
    return out.best_in_groups(augment)


@torch.no_grad()
def best_multistart(policy: AttentionModel, inst: Instances, augment: int, chunk: int = 2048) -> Rollout:
    """POMO's inference (Kwon et al. 2020) for a policy trained without it: on each of `augment`
    symmetries (Instances.augment), one greedy route from every customer as the first stop, and
    the best of the augment x n routes per instance (within the fleet first, `Rollout.rank`). The
    encoder runs once per symmetry; `chunk` bounds the routes decoded at once."""
    aug = inst.augment(augment)
    h = policy.encode(aug)
    n = aug.num_nodes - 1
    best: Rollout | None = None
    per = max(1, chunk // max(1, aug.batch_size))
    for lo in range(0, n, per):
        starts = torch.arange(lo + 1, min(n, lo + per) + 1, device=h.device)
        s = len(starts)
        out = policy.decode(aug.repeat(s), "greedy", h=h.repeat_interleave(s, 0), first=starts.repeat(aug.batch_size))
        cand = out.best_in_groups(s)
        best = cand if best is None else _better(best, cand)
    assert best is not None
    return best.best_in_groups(augment)


@functools.cache
def _decoder_step() -> Callable[..., Tensor]:
    """`AttentionModel._step_logits` compiled for one decoder step (static shapes: one compilation
    per batch shape and model; the limit is raised so a run's few shapes all stay compiled)."""
    import torch._dynamo

    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    return torch.compile(AttentionModel._step_logits, dynamic=False)


def _better(a: Rollout, b: Rollout) -> Rollout:
    t = max(a.actions.shape[1], b.actions.shape[1])
    aa = F.pad(a.actions, (0, t - a.actions.shape[1]))
    ba = F.pad(b.actions, (0, t - b.actions.shape[1]))
    take_b = b.cost < a.cost
    beyond = None
    if a.beyond_fleet is not None and b.beyond_fleet is not None:  # within the fleet first, then cost
        take_b = (a.beyond_fleet & ~b.beyond_fleet) | ((a.beyond_fleet == b.beyond_fleet) & take_b)
        beyond = torch.where(take_b, b.beyond_fleet, a.beyond_fleet)
    return Rollout(
        torch.where(take_b[:, None], ba, aa),
        torch.where(take_b, b.log_likelihood, a.log_likelihood),
        torch.where(take_b, b.cost, a.cost),
        beyond,
    )
