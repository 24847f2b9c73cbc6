"""Seeded instance generators for the presets' distributions."""

from __future__ import annotations

import hashlib
import zlib
from functools import cache

import torch

from common import data_path
from common.config import Config, ProblemConfig
from common.vrp.env import Instances, max_steps
from common.vrp.haul import take_out_long_hauls
from common.vrp.uchoa import generate_uchoa
from common.wire.protocol import Stream


def stream_seed(base: int, *parts: int) -> int:
    """A 63-bit seed for (base, epoch, batch, ...): the same data stream on every run and resume."""
    # plain ints: an IntEnum tag (common/wire/protocol.Stream) must give the seed its value gives
    h = hashlib.sha256(repr((int(base), *(int(p) for p in parts))).encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


JAPAN_PROXY = data_path("japan-proxy", "japan-proxy.vrp")


@cache
def _japan_proxy() -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """(normalised coords [289, 2], demand [289], capacity, km per model unit) of the proxy file."""
    from common.vrp.files import read_instance

    fi = read_instance(JAPAN_PROXY)
    coords, scale = fi.normalised()
    return (torch.tensor(coords, dtype=torch.float32), torch.tensor(fi.demand, dtype=torch.float32),
            float(fi.capacity), float(scale))


def km_per_unit(problem: ProblemConfig) -> float:
    """Kilometres per model distance unit (japan-proxy), 1.0 for the unit-square sources."""
    return _japan_proxy()[3] if problem.source == "japan-proxy" else 1.0


def batch_size_n(problem: ProblemConfig, seed: int) -> int:
    """The customers of the instances drawn from `seed`: `num_customers`, or with
    `num_customers_max` one size per seed, uniform in [num_customers, num_customers_max]."""
    lo, hi = problem.num_customers, problem.num_customers_max
    if hi <= lo:
        return lo
    return lo + stream_seed(seed, 0x512E) % (hi - lo + 1)


EVAL_SIZES = 9
"""Sizes a fixed set across sizes holds (`generate_sets`): 20, 30, ..., 100 for 20..100."""


def set_sizes(problem: ProblemConfig, total: int) -> list[int]:
    """The customer counts of `generate_sets`' batches: `num_customers`, or up to EVAL_SIZES (and at
    most `total`) evenly spaced over [num_customers, num_customers_max], both ends included."""
    lo, hi = problem.num_customers, problem.num_customers_max
    k = min(EVAL_SIZES, hi - lo + 1, total)
    if hi <= lo or k < 2:
        return [lo]
    return sorted({round(lo + j * (hi - lo) / (k - 1)) for j in range(k)})


def generate_sets(problem: ProblemConfig, total: int, seed: int, device: str | torch.device = "cpu"
                  ) -> list[Instances]:
    """A fixed set of `total` instances to measure on (validation, the baseline's held set, norm
    calibration): one batch, `generate(problem, total, seed)`, for a one-size problem; across sizes
    (`num_customers_max`), one batch per size of `set_sizes`, the counts as equal as they can be.

    Training draws one size per batch, uniform over the range; a set of one drawn size would judge
    the policy at that size only (docs/design.md, Learner)."""
    sizes = set_sizes(problem, total)
    if len(sizes) == 1:
        return [generate(problem, total, seed, device)]
    counts = [total // len(sizes) + (j < total % len(sizes)) for j in range(len(sizes))]
    return [generate(problem, c, stream_seed(seed, 0x5E75, n), device, n=n) for n, c in zip(sizes, counts)]


def generate(problem: ProblemConfig, batch_size: int, seed: int, device: str | torch.device = "cpu",
             n: int | None = None) -> Instances:
    """`batch_size` instances of `problem`'s distribution, reproducibly from `seed`.

    uniform: depot and customers uniform in the unit square; demand integers uniform in
    [demand_low, demand_high]; capacity `capacity` units. uchoa: common/vrp/uchoa.py. With
    `num_customers_max`, the size is drawn from the seed (`batch_size_n`) unless `n` sets it.
    """
    g = torch.Generator().manual_seed(seed)
    n = batch_size_n(problem, seed) if n is None else n
    if problem.source == "uchoa":
        return generate_uchoa(n, batch_size, g, problem.split, route_size=problem.route_size).to(device)
    if problem.source == "japan-proxy":  # n of the 288 suppliers per episode, the factory as depot
        coords, demand_all, cap, km = _japan_proxy()
        pick = torch.rand(batch_size, coords.shape[0] - 1, generator=g).argsort(1)[:, :n] + 1
        idx = torch.cat([torch.zeros(batch_size, 1, dtype=torch.long), pick], 1)
        inst = Instances(coords[idx], demand_all[idx], torch.full((batch_size,), cap), problem.split)
        if problem.max_haul_km > 0:
            inst = take_out_long_hauls(inst, problem.max_haul_km / km)
        return inst.to(device)
    locs = torch.rand(batch_size, n + 1, 2, generator=g)
    demand = torch.randint(problem.demand_low, problem.demand_high + 1, (batch_size, n + 1), generator=g)
    demand[:, 0] = 0
    capacity = torch.full((batch_size,), float(problem.capacity))
    return Instances(locs, demand.float(), capacity, problem.split).to(device)


def actor_data_seed(run_seed: int, actor: str, incarnation: int, seq: int) -> int:
    """The data seed of batch `seq` of an actor incarnation: the actor draws its batch from it and
    the learner's intake requires it (an actor can neither choose nor repeat its data). The actor
    id enters as its CRC-32."""
    return stream_seed(run_seed, Stream.ACTOR_DATA, zlib.crc32(actor.encode()), incarnation, seq)


def baseline_uniforms(data_seed: int, inst: Instances) -> torch.Tensor:
    """[B, max_steps(inst)] the numbers in [0, 1) that the sampled baseline episodes of the batch
    of `data_seed` are drawn from (inverse CDF, `AttentionModel.decode(uniforms=...)`), wherever
    they are decoded: an actor's claim is then checkable by the learner (`own_choices`), and the
    learner's own rollout of a batch gives the same episodes. Drawn on the CPU (the same anywhere),
    returned on the instances' device."""
    g = torch.Generator().manual_seed(stream_seed(data_seed, Stream.BASELINE_SAMPLE))
    return torch.rand(inst.batch_size, max_steps(inst), generator=g).to(inst.locs.device)


def training_batch(cfg: Config, seed: int, device: str | torch.device = "cpu") -> Instances:
    """The training batch of data seed `seed`, as every actor samples it and the intake redraws it:
    `train.batch_size` instances of the run's distribution, or, with the `group` baseline,
    batch_size / group_size instances each under the first group_size symmetries of the unit square
    (`Instances.augment`, a group's copies in a row); with `multistart`, each group_size times
    (`Instances.repeat`), the copies told apart by `training_starts`."""
    k = cfg.group
    inst = generate(cfg.problem, cfg.train.batch_size // k, seed)
    if k == 1:
        return inst.to(device)
    return (inst.repeat(k) if cfg.multistart else inst.augment(k)).to(device)


def training_starts(cfg: Config, seed: int, inst: Instances) -> torch.Tensor | None:
    """[B] the forced first customer of each episode of the `multistart` batch of data seed `seed`
    (`training_batch`'s `inst`): per group, group_size distinct customers of a random permutation
    drawn from the seed (every customer when group_size is the instance's size); None otherwise."""
    if not cfg.multistart:
        return None
    k, n = cfg.group, inst.num_nodes - 1
    groups = inst.batch_size // k
    g = torch.Generator().manual_seed(stream_seed(seed, Stream.STARTS))
    perms = torch.rand(groups, n, generator=g).argsort(1)[:, :k] + 1  # distinct customers 1..n
    return perms.reshape(-1).to(inst.locs.device)
