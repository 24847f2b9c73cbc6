"""Decode strategies by name, in one registry (name -> strategy, as rl4co's `get_decoding_strategy`):
`launch.eval --decode`, the suites (experiments/suite.py, through launch.eval) and the studies take
their decodes from here.

    greedy            the greedy route
    sample:K          the best of K sampled routes
    greedy-aug:A      the best greedy route over A views: A of the 8 symmetries of the unit square
                      (A <= 8), or the 8 under A / 8 rotations (A = 16, 24, ..., 8 x MAX_ROTATIONS)
    sample-aug:K      the best of K samples, K / 8 on each of the 8 symmetries
    multistart-aug:A  POMO's inference: on each of A symmetries a greedy route from every customer
                      as the first stop, the best of A x n
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from common.errors import ConfigError
from common.model.policy import AttentionModel, Rollout, best_augmented, best_multistart
from common.vrp import Instances
from common.vrp.env import MAX_ROTATIONS, augment_views_ok


@dataclass(frozen=True)
class Strategy:
    """How one named decode runs (`run(policy, inst, k, seed)`) and which counts it takes."""

    run: Callable[[AttentionModel, Instances, int, int], Rollout]
    takes: Callable[[int], bool]
    form: str  # how the option is written, for the error message


def _generator(inst: Instances, seed: int) -> torch.Generator:
    return torch.Generator(inst.locs.device).manual_seed(seed)


STRATEGIES: dict[str, Strategy] = {
    "greedy": Strategy(lambda p, inst, k, seed: p.decode(inst, "greedy"), lambda k: k == 1, "greedy"),
    # ranked by the normalised (unrounded) length, proportional to a file's unrounded length
    "sample": Strategy(lambda p, inst, k, seed: p.best_of(inst, k, _generator(inst, seed)), lambda k: k >= 1,
                       "sample:K (K >= 1)"),
    "greedy-aug": Strategy(lambda p, inst, k, seed: best_augmented(p, inst, k), augment_views_ok,
                           f"greedy-aug:A (A in 1..8, or a multiple of 8 up to {8 * MAX_ROTATIONS}: rotations)"),
    "sample-aug": Strategy(lambda p, inst, k, seed: best_augmented(p, inst, 8, k // 8, _generator(inst, seed)),
                           lambda k: k >= 8 and k % 8 == 0, "sample-aug:K (K a multiple of 8)"),
    "multistart-aug": Strategy(lambda p, inst, k, seed: best_multistart(p, inst, k), lambda k: 1 <= k <= 8,
                               "multistart-aug:A (A in 1..8)"),
}


@dataclass(frozen=True)
class Decoding:
    """A named strategy with its count: `str()` gives the option back (`greedy`, `sample:128`)."""

    name: str
    k: int = 1

    def __str__(self) -> str:
        return self.name if self.name == "greedy" else f"{self.name}:{self.k}"

    def run(self, policy: AttentionModel, inst: Instances, seed: int = 0) -> Rollout:
        return STRATEGIES[self.name].run(policy, inst, self.k, seed)


def get_decoding(text: str) -> Decoding:
    """The decode `text` names (`greedy`, `sample:K`, ...); a ConfigError listing the forms otherwise."""
    name, _, num = text.partition(":")
    try:
        k = int(num) if num else 1
    except ValueError:
        k = 0
    if name in STRATEGIES and (name == "greedy") == (not num) and STRATEGIES[name].takes(k):
        return Decoding(name, k)
    forms = ", ".join(s.form for s in STRATEGIES.values())
    raise ConfigError(f"--decode must be one of {forms}; got {text!r}")
