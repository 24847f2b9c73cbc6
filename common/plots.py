"""Static PNG plots of a run for papers and READMEs: training curves and a few routes (matplotlib)."""

from __future__ import annotations

import csv
from pathlib import Path

import torch

from common.rerun_log import deliveries, route_trips


def _save(fig, path: Path) -> None:  # type: ignore[no-untyped-def]
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def plot_curves(run_dir: str | Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    path = run_dir / "metrics.csv"
    if not path.exists():
        return None
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    ep = [int(r["epoch"]) + 1 for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8), dpi=110)
    ax[0].plot(ep, [float(r["cost"]) for r in rows], label="sampled cost")
    ax[0].plot(ep, [float(r["baseline_cost"]) for r in rows], label="baseline cost")
    ax[0].plot(ep, [float(r["val_cost"]) for r in rows], label="greedy validation cost")
    ax[0].set_ylabel("mean route length")
    ax[1].plot(ep, [float(r["loss"]) for r in rows], label="loss")
    ax[1].plot(ep, [float(r["grad_norm"]) for r in rows], label="grad norm")
    ax[2].plot(ep, [float(r["instances_per_s"]) for r in rows], label="instances/s")
    for a in ax:
        a.set_xlabel("epoch")
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    out = run_dir / "curves.png"
    _save(fig, out)
    return out


def plot_routes(path: Path, locs: torch.Tensor, demand: torch.Tensor, capacity: torch.Tensor, actions: torch.Tensor,
                cost: torch.Tensor, split: bool, title: str = "") -> Path:
    """A row of route plots: depot square, customers sized by demand, one colour per trip, each
    visit's delivery written next to it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = locs.shape[0]
    fig, axes = plt.subplots(1, k, figsize=(4 * k, 4), dpi=110, squeeze=False)
    for i in range(k):
        ax = axes[0, i]
        xy = locs[i].cpu().numpy()
        dem = (demand[i] / capacity[i]).cpu().numpy().astype(float)
        trips = route_trips([int(a) for a in actions[i].tolist()])
        for t, trip in enumerate(trips):
            pts = xy[[0, *trip, 0]]
            ax.plot(pts[:, 0], pts[:, 1], "-", color=f"C{t % 10}", linewidth=1.5)
        ax.scatter(xy[1:, 0], xy[1:, 1], s=20 + 200 * dem[1:], color="0.5", zorder=3)
        ax.scatter(xy[:1, 0], xy[:1, 1], marker="s", s=80, color="k", zorder=4)
        visits, amounts = deliveries(trips, dem, split)
        for (c, t), amount in zip(visits, amounts):
            ax.annotate(f"{amount:.2f}", xy[c], fontsize=6, color=f"C{t % 10}", xytext=(3, 3),
                        textcoords="offset points")
        ax.set_title(f"cost {float(cost[i]):.3f}, {len(trips)} trips", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    return path
