"""A study's report: final costs and curve means per variant, Welch's interval and tests, the
Mann-Whitney test, the verdict at a margin, the curves' plot and the docs' CSV."""

from __future__ import annotations

import csv
import logging
import statistics
from pathlib import Path
from typing import Any

from experiments.harness import (
    KINDS,
)

log = logging.getLogger(__name__)


def final_costs(rows: list[dict[str, Any]], kind: str) -> list[float]:
    """Each run's validation cost after its last epoch, by seed."""
    last: dict[int, tuple[int, float]] = {}
    for r in rows:
        if r["kind"] == kind and (int(r["seed"]) not in last or int(r["epoch"]) > last[int(r["seed"])][0]):
            last[int(r["seed"])] = (int(r["epoch"]), float(r["val_cost"]))
    return [v for _, (_, v) in sorted(last.items())]


def curve_means(rows: list[dict[str, Any]], kind: str) -> list[float]:
    """Each run's mean validation cost over its trained epochs (the area under its curve divided
    by the epochs, untrained point left out), by seed: lower means it got there faster."""
    by_seed: dict[int, list[float]] = {}
    for r in rows:
        if r["kind"] == kind and int(r["epoch"]) >= 0:
            by_seed.setdefault(int(r["seed"]), []).append(float(r["val_cost"]))
    return [statistics.fmean(v) for _, v in sorted(by_seed.items())]


def two_samples(va: list[float], vb: list[float]) -> dict[str, Any]:
    """mean(va) - mean(vb) with Welch's 95 % interval, Welch's t-test and the two-sided
    Mann-Whitney U test (with 4 values a side the smallest possible p is 0.029)."""
    from scipy import stats as st

    diff = statistics.fmean(va) - statistics.fmean(vb)
    out: dict[str, Any] = {"difference": diff}
    if len(va) > 1 and len(vb) > 1:
        se2a, se2b = statistics.variance(va) / len(va), statistics.variance(vb) / len(vb)
        se = (se2a + se2b) ** 0.5
        dof = (se2a + se2b) ** 2 / ((se2a ** 2 / (len(va) - 1) + se2b ** 2 / (len(vb) - 1)) or float("inf"))
        half = float(st.t.ppf(0.975, dof)) * se if se > 0 else 0.0
        out["difference_ci95"] = [diff - half, diff + half]
        out["welch_p"] = float(st.ttest_ind(va, vb, equal_var=False).pvalue) if se > 0 else 1.0
        out["mann_whitney_p"] = float(st.mannwhitneyu(va, vb, alternative="two-sided").pvalue)
    return out


def verdict(test: dict[str, Any], margin: float) -> str:
    """Non-inferiority of `a` against `b` (lower is better) from the 95 % interval of
    mean(a) - mean(b), read against +margin from both sides: "supported" when the interval lies
    below it (a is at worst `margin` worse, with 95 % confidence), "contradicted" when it lies
    above it (a is worse by more than `margin`, with 95 % confidence), "undecided" when it
    straddles it (too few runs, or too wide). An interval above 0 but reaching below the margin
    is not a contradiction: a may be worse, but not surely by more than the margin allows."""
    if "difference_ci95" not in test:
        return "undecided"
    lo, hi = test["difference_ci95"]
    if hi < margin:
        return "supported"
    return "contradicted" if lo > margin else "undecided"


def report(rows: list[dict[str, Any]], a: str = "quantum", b: str = "classical",
           margin_pct: float = 1.0) -> dict[str, Any]:
    """Kinds `a` and `b` compared: per-run final validation costs, curve means and baseline
    updates, mean and sd; both tested (`two_samples`), and the claim "`a` converges as well as or
    faster than `b`" judged (`verdict`) on the final costs ("as well as", at a margin of
    `margin_pct` % of `b`'s mean final cost) and on the curve means ("as fast as", at `margin_pct`
    % of `b`'s mean curve mean: each measure's margin on its own scale). The claim as a whole is
    supported when both are, contradicted when either is, undecided otherwise."""
    out: dict[str, Any] = {}
    for kind in (a, b):
        v = final_costs(rows, kind)
        updates = {}
        for r in rows:
            if r["kind"] == kind and int(r["epoch"]) >= 0:
                updates[int(r["seed"])] = int(float(r["baseline_updates"]))
        out[kind] = {"final_val_cost": v, "mean": statistics.fmean(v), "sd": statistics.stdev(v) if len(v) > 1 else 0.0,
                     "curve_mean": curve_means(rows, kind),
                     "baseline_updates": [updates.get(s, 0) for s in sorted(updates)]}
    final = two_samples(out[a]["final_val_cost"], out[b]["final_val_cost"])
    out.update(final)
    margin = margin_pct / 100 * out[b]["mean"]
    margin_speed = margin_pct / 100 * statistics.fmean(out[b]["curve_mean"])
    speed = two_samples(out[a]["curve_mean"], out[b]["curve_mean"])
    judged = {"final": verdict(final, margin), "speed": verdict(speed, margin_speed)}
    overall = ("contradicted" if "contradicted" in judged.values()
               else "supported" if set(judged.values()) == {"supported"} else "undecided")
    out["curve_mean_test"] = speed
    out["claim"] = {"statement": f"{a} heads converge as well as or faster than {b} heads",
                    "rule": "supported: the 95 % interval of the difference below +margin; contradicted: above "
                            "+margin; undecided: across it",
                    "margin_pct": margin_pct, "margin": margin, "margin_speed": margin_speed, **judged,
                    "overall": overall}
    return out


def summarize(rows: list[dict[str, Any]]) -> dict[str, dict[int, tuple[float, float]]]:
    """Per kind and epoch: (mean, standard deviation) of the validation cost over seeds."""
    out: dict[str, dict[int, tuple[float, float]]] = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        by_epoch: dict[int, list[float]] = {}
        for r in rows:
            if r["kind"] == kind:
                by_epoch.setdefault(int(r["epoch"]), []).append(float(r["val_cost"]))
        out[kind] = {e: (statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else 0.0)
                     for e, v in sorted(by_epoch.items())}
    return out


def plot(rows: list[dict[str, Any]], path: Path, title: str, ylabel: str = "greedy validation cost (mean route length)",
         labels: dict[str, str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    palette = {"quantum": "tab:red", "classical": "tab:blue"}
    colors = {k: palette.get(k, f"C{i}") for i, k in enumerate(kinds)}
    labels = labels or {k: f"{k} heads" for k in kinds}
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    seeds = sorted({int(r["seed"]) for r in rows})
    for kind in kinds:
        for s in seeds:
            pts = sorted((int(r["epoch"]) + 1, float(r["val_cost"])) for r in rows
                         if r["kind"] == kind and int(r["seed"]) == s)
            ax.plot(*zip(*pts), color=colors[kind], alpha=0.25, linewidth=1)
        mean = summarize(rows)[kind]
        xs = [e + 1 for e in mean]
        ax.plot(xs, [m for m, _ in mean.values()], color=colors[kind], linewidth=2.5,
                label=f"{labels[kind]} (mean ± sd of {len(seeds)})")
        ax.fill_between(xs, [m - s for m, s in mean.values()], [m + s for m, s in mean.values()],
                        color=colors[kind], alpha=0.15, linewidth=0)
    ax.set_xlabel("epochs trained")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


DOC_COLUMNS = ["kind", "seed", "epoch", "val_cost", "baseline_updates"]


def write_docs(rows: list[dict[str, Any]], folder: Path, title: str) -> None:
    """`compare_heads.csv` (one row per kind, seed and epoch, DOC_COLUMNS; the untrained point is
    epoch -1 with 0 updates) and `compare_heads.png` in `folder`, for the docs."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "compare_heads.csv.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(DOC_COLUMNS)
        for r in sorted(rows, key=lambda r: (KINDS.index(r["kind"]), int(r["seed"]), int(r["epoch"]))):
            updates = r.get("baseline_updates")
            w.writerow([r["kind"], int(r["seed"]), int(r["epoch"]), r["val_cost"],
                        int(float(updates)) if updates not in (None, "") else 0])
    tmp.replace(folder / "compare_heads.csv")
    plot(rows, folder / "compare_heads.png", title)
