"""Which checkpoint to export: kept checkpoints judged, greedy, on one validation set (the command
line is launch/validate.py)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.config import Config
from common.errors import ConfigError
from common.model.policy import greedy_costs
from common.vrp import Instances
from learner.checkpoint import checkpoint_files, policy_from_checkpoint


def checkpoint_paths(specs: Sequence[Path]) -> list[Path]:
    """The files of `specs`: a checkpoint file itself, a folder's (or its checkpoints/') kept checkpoints."""
    out: list[Path] = []
    for p in specs:
        if p.is_dir():
            files = checkpoint_files(p / "checkpoints") or checkpoint_files(p)
            if not files:
                raise ConfigError(f"{p}: no checkpoint files")
            out += files
        elif p.is_file():
            out.append(p)
        else:
            raise ConfigError(f"{p}: no such checkpoint or run")
    return out


def judge_checkpoints(paths: Sequence[Path], source: Path, first: Config, sets: list[Instances],
                      calib: list[Instances] | None, across_problems: bool) -> list[list[Any]]:
    """A row per checkpoint: path, version, mean greedy cost on `sets` and the mean per set (one
    set per size), printed as it comes; with `calib`, the batch-norm statistics recalibrated on it
    first. Every checkpoint must be of `first`'s problem (`across_problems`: of its kind only)."""
    rows: list[list[Any]] = []
    sizes = [b.num_nodes - 1 for b in sets]
    for p in paths:
        policy, cfg, state = policy_from_checkpoint(p)
        if not across_problems and cfg.problem != first.problem:
            raise ConfigError(f"{p}: another problem than {source}'s ({cfg.problem} != {first.problem}; "
                              "--set-of compares across sizes and shapes)")
        if cfg.problem.kind != first.problem.kind:
            raise ConfigError(f"{p}: a {cfg.problem.kind} model, {source}'s set is {first.problem.kind}")
        if calib is not None:
            policy.calibrate_norms(calib)
        costs = [greedy_costs(policy, b, 512).double() for b in sets]
        mean = float(torch.cat(costs).mean())
        per_size = [float(c.mean()) for c in costs]
        rows.append([str(p), int(state.get("version", -1)), mean, *per_size])
        print(f"{p}  version {rows[-1][1]:>6}  mean {mean:.4f}  "
              + " ".join(f"{n}:{m:.3f}" for n, m in zip(sizes, per_size)), flush=True)
    return rows
