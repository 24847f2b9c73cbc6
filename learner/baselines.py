"""REINFORCE baselines behind one small interface (Kool's `reinforce_baselines.py` shape).

`eval(inst, cost)` gives baseline costs for a batch of sampled episodes; `epoch_end(policy, epoch)`
decides baseline updates; `state_dict` / `load_state_dict` make checkpoints complete.
The update rules are plain functions so they can be tested on constructed sequences.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from scipy import stats
from torch import Tensor

from common.model.policy import AttentionModel, greedy_costs
from common.vrp.env import Instances, as_sets
from common.vrp.generate import baseline_uniforms


def paper_rule(win_share: float, consecutive: int, threshold: float = 0.5, streak: int = 10,
               any_epoch: float = 0.7) -> tuple[bool, int]:
    """The paper's rule: update when the share of episodes won exceeds 50 % for 10 consecutive
    epochs, or 70 % in any epoch. Returns (update, new consecutive count); the count restarts
    after an update and after any epoch at or below the threshold."""
    consecutive = consecutive + 1 if win_share > threshold else 0
    if win_share > any_epoch or consecutive >= streak:
        return True, 0
    return False, consecutive


def ttest_rule(candidate: np.ndarray, baseline: np.ndarray, alpha: float = 0.05) -> tuple[bool, float]:
    """Kool's rule: a paired one-sided t-test that the candidate's costs are lower; (update, p)."""
    candidate = np.asarray(candidate, dtype=float)
    baseline = np.asarray(baseline, dtype=float)
    diff = candidate - baseline
    if diff.mean() >= 0:
        return False, 1.0
    sd = diff.std(ddof=1)
    if sd == 0:
        return True, 0.0
    t = diff.mean() / (sd / math.sqrt(len(diff)))
    p = float(stats.t.cdf(t, df=len(diff) - 1))  # one-sided: H1 mean(diff) < 0
    return p < alpha, p


class Baseline:
    def eval(self, inst: Instances, cost: Tensor, data_seed: int = -1) -> Tensor:
        """Baseline costs for sampled episodes of `inst` with costs `cost` (computing any rollout;
        `data_seed`: the batch's, which a sampled baseline draws its episodes from)."""
        return self.from_rollout(inst, cost, None, data_seed)

    def from_rollout(self, inst: Instances, cost: Tensor, rollout_cost: Tensor | None, data_seed: int = -1) -> Tensor:
        """As `eval`, with the rollout costs of the current baseline policy already computed (an
        actor's, verified by the learner's intake), or None to compute them here."""
        raise NotImplementedError

    @property
    def needs_rollout(self) -> bool:
        """Whether the baseline currently uses the greedy rollout of a frozen policy."""
        return False

    def frozen_policy(self) -> AttentionModel | None:
        """The frozen baseline policy whose greedy rollouts actors compute, if any."""
        return None

    def epoch_end(self, policy: AttentionModel, epoch: int) -> bool:
        return False

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass

    @property
    def updates(self) -> int:
        return 0

    def win_share(self) -> float:
        return float("nan")


class ExponentialBaseline(Baseline):
    """Moving average of the batch mean cost: v <- beta v + (1 - beta) mean(cost)."""

    def __init__(self, beta: float) -> None:
        self.beta = beta
        self.value: float | None = None

    def from_rollout(self, inst: Instances, cost: Tensor, rollout_cost: Tensor | None, data_seed: int = -1) -> Tensor:
        m = float(cost.mean())
        self.value = m if self.value is None else self.beta * self.value + (1 - self.beta) * m
        return torch.full_like(cost, self.value)

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = state["value"]


class GroupBaseline(Baseline):
    """Leave-one-out baseline over groups of `k` episodes of one instance (its symmetric copies,
    `training_batch`): episode j of a group is compared with the mean cost of the group's other
    k - 1 episodes (Kool, van Hoof & Welling, "Buy 4 REINFORCE samples, get a baseline for free!",
    2019; POMO's shared baseline, Kwon et al. 2020, is the mean over all k). Unbiased, as no
    episode's baseline depends on its own route. The batch holds its groups in a row."""

    def __init__(self, k: int) -> None:
        if k < 2:
            raise ValueError(f"a group baseline needs groups of at least 2 episodes, got {k}")
        self.k = k
        self.wins = 0
        self.episodes = 0

    def from_rollout(self, inst: Instances, cost: Tensor, rollout_cost: Tensor | None, data_seed: int = -1) -> Tensor:
        if cost.numel() % self.k:
            raise ValueError(f"{cost.numel()} episodes are not groups of {self.k}")
        c = cost.reshape(-1, self.k)
        bl = ((c.sum(1, keepdim=True) - c) / (self.k - 1)).reshape(cost.shape)
        self.wins += int((cost < bl).sum())
        self.episodes += cost.numel()
        return bl

    def win_share(self) -> float:
        return self.wins / self.episodes if self.episodes else float("nan")

    def epoch_end(self, policy: AttentionModel, epoch: int) -> bool:
        self.wins = self.episodes = 0
        return False

    def state_dict(self) -> dict[str, Any]:
        return {"wins": self.wins, "episodes": self.episodes}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.wins, self.episodes = int(state.get("wins", 0)), int(state.get("episodes", 0))


class RolloutBaseline(Baseline):
    """Greedy rollout of a frozen copy of the policy, updated by the `paper` or `ttest` rule.

    held_set(k) returns the k-th held evaluation set (drawn afresh after each update): one batch,
    or one per size (`generate_sets`); its costs are paired instance by instance across them.
    """

    def __init__(self, policy: AttentionModel, rule: str,
                 held_set: Callable[[int], Instances | Sequence[Instances]],
                 alpha: float = 0.05, batch: int = 1024, decode: str = "greedy") -> None:
        if rule not in ("paper", "ttest"):
            raise ValueError(f"unknown baseline rule {rule!r}")
        if decode not in ("greedy", "sample"):
            raise ValueError(f"baseline decode {decode!r}")
        self.rule = rule
        self.decode = decode
        self.alpha = alpha
        self.held_set = held_set
        self.batch = batch
        self.policy = copy.deepcopy(policy).eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.n_updates = 0
        self.consecutive = 0
        self.wins = 0
        self.episodes = 0
        self.last_p = float("nan")
        self._held: list[Instances] | None = None
        self._held_costs: Tensor | None = None

    def greedy_costs(self, policy: AttentionModel, inst: Instances | Sequence[Instances]) -> Tensor:
        """Greedy costs of one batch, or of several in turn (concatenated)."""
        return greedy_costs(policy, inst, self.batch)

    @property
    def needs_rollout(self) -> bool:
        return True

    def frozen_policy(self) -> AttentionModel | None:
        return self.policy

    @torch.no_grad()
    def episode_costs(self, inst: Instances, data_seed: int = -1) -> Tensor:
        """The baseline policy's episodes of the training instances: greedy, or sampled (the paper)
        from the numbers of the batch's data seed (`baseline_uniforms`), as an actor samples them."""
        if self.decode == "greedy":
            return self.greedy_costs(self.policy, inst)
        if data_seed < 0:
            raise ValueError("sampled baseline episodes need the batch's data seed")
        u = baseline_uniforms(data_seed, inst)
        return torch.cat([self.policy.decode(inst.index(slice(i, i + self.batch)), "sample",
                                             uniforms=u[i:i + self.batch]).cost
                          for i in range(0, inst.batch_size, self.batch)])

    def from_rollout(self, inst: Instances, cost: Tensor, rollout_cost: Tensor | None, data_seed: int = -1) -> Tensor:
        bl = self.episode_costs(inst, data_seed) if rollout_cost is None else rollout_cost
        self.wins += int((cost < bl).sum())
        self.episodes += cost.numel()
        return bl

    def win_share(self) -> float:
        return self.wins / self.episodes if self.episodes else float("nan")

    def _held_data(self) -> tuple[list[Instances], Tensor]:
        if self._held is None or self._held_costs is None:
            self._held = as_sets(self.held_set(self.n_updates))
            self._held_costs = self.greedy_costs(self.policy, self._held)
        return self._held, self._held_costs

    def epoch_end(self, policy: AttentionModel, epoch: int) -> bool:
        if self.rule == "paper":
            share = self.win_share()
            if not self.episodes:  # no sampled episodes this epoch (warm-up): greedy vs greedy
                held, bl = self._held_data()
                share = float((self.greedy_costs(policy, held) < bl).float().mean())
            update, self.consecutive = paper_rule(share, self.consecutive)
        else:
            held, bl = self._held_data()
            cand = self.greedy_costs(policy, held)
            update, self.last_p = ttest_rule(cand.cpu().numpy(), bl.cpu().numpy(), self.alpha)
        self.wins = self.episodes = 0
        if update:
            self.policy.load_state_dict(policy.state_dict())
            self.n_updates += 1
            self._held = self._held_costs = None
        return update

    @property
    def updates(self) -> int:
        return self.n_updates

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "n_updates": self.n_updates,
            "consecutive": self.consecutive,
            "wins": self.wins,
            "episodes": self.episodes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.n_updates = int(state["n_updates"])
        self.consecutive = int(state["consecutive"])
        self.wins = int(state["wins"])
        self.episodes = int(state["episodes"])  # a "sampler" of checkpoints before baseline_uniforms is unused
        self._held = self._held_costs = None


class WarmupBaseline(Baseline):
    """Exponential baseline for the first `epochs`, blending into the inner one (Kool's warm-up).

    Blend weight of the inner baseline: alpha = epoch / epochs (0 in the first epoch, 1 after).
    """

    def __init__(self, inner: Baseline, epochs: int, beta: float) -> None:
        self.inner = inner
        self.exp = ExponentialBaseline(beta)
        self.epochs = max(1, epochs)
        self.alpha = 0.0

    def from_rollout(self, inst: Instances, cost: Tensor, rollout_cost: Tensor | None, data_seed: int = -1) -> Tensor:
        if self.alpha >= 1.0:
            return self.inner.from_rollout(inst, cost, rollout_cost, data_seed)
        e = self.exp.eval(inst, cost)
        if self.alpha == 0.0:
            return e
        return self.alpha * self.inner.from_rollout(inst, cost, rollout_cost, data_seed) + (1 - self.alpha) * e

    @property
    def needs_rollout(self) -> bool:
        return self.alpha > 0.0 and self.inner.needs_rollout

    def frozen_policy(self) -> AttentionModel | None:
        return self.inner.frozen_policy()

    def epoch_end(self, policy: AttentionModel, epoch: int) -> bool:
        updated = self.inner.epoch_end(policy, epoch)
        self.alpha = min(1.0, (epoch + 1) / self.epochs)
        return updated

    @property
    def updates(self) -> int:
        return self.inner.updates

    def win_share(self) -> float:
        return self.inner.win_share()

    def state_dict(self) -> dict[str, Any]:
        return {"inner": self.inner.state_dict(), "exp": self.exp.state_dict(), "alpha": self.alpha}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.inner.load_state_dict(state["inner"])
        self.exp.load_state_dict(state["exp"])
        self.alpha = float(state["alpha"])
