"""experiments.ablation: each variant is the base recipe plus exactly its own change, trains at the
same budget, and its figures are the per-instance results' (recomputed from the costs)."""

from __future__ import annotations

import csv
import dataclasses
import json
import statistics
from pathlib import Path

import pytest

from experiments.ablation import VARIANTS, main, variant_configs

CHANGES = {"base": set(), "icam": {"model.distance_bias"}, "local": {"model.local_k"},
           "multistart": {"train.baseline", "train.group_size"}}
CHANGES["all"] = CHANGES["icam"] | CHANGES["local"] | CHANGES["multistart"]


def _flat(cfg: object) -> dict[str, object]:
    out: dict[str, object] = {}
    for section, fields in dataclasses.asdict(cfg).items():
        out.update({f"{section}.{k}": v for k, v in fields.items()} if isinstance(fields, dict) else {section: fields})
    return out


def test_each_variant_is_the_base_recipe_with_only_its_own_change() -> None:
    cfgs = variant_configs("cvrp", list(VARIANTS), ["train.batch_size=64"], 12, 16)
    base = _flat(cfgs["base"])
    for name, cfg in cfgs.items():
        mine = _flat(cfg)
        assert {k for k in base if mine[k] != base[k]} == CHANGES[name], name
    assert cfgs["all"].model.distance_bias == "icam" and cfgs["all"].model.local_k == 12
    assert cfgs["multistart"].train.baseline == "multistart" and cfgs["multistart"].train.group_size == 16


def test_bad_options_are_refused_in_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["--variants", "base,bogus", "--out", str(tmp_path)]) == 2
    assert main(["--sizes", "100,x", "--out", str(tmp_path)]) == 2
    assert main(["--variants", "base,base", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("ablation.py: ") for line in err)
    assert "bogus" in err[0]
    assert not list(tmp_path.iterdir())  # nothing trained, nothing written


def test_a_tiny_ablation_trains_each_variant_and_reports_its_instances(tmp_path: Path) -> None:
    from learner.checkpoint import latest_checkpoint, load_checkpoint

    out = tmp_path / "abl"
    args = ["--variants", "base,all", "--epochs", "1", "--batches", "2", "--batch-size", "16", "--local-k", "4",
            "--group-size", "4", "--set", "problem.num_customers=8", "--set", "problem.num_customers_max=10",
            "--set", "train.val_size=32", "--set", "train.ttest_size=32", "--set", "model.embed_dim=16",
            "--set", "model.ff_hidden=32", "--suite-sets", "A", "--limit", "2", "--sizes", "12",
            "--count", "2", "--pyvrp", "0.1", "--threads", "1", "--out", str(out)]
    assert main(args) == 0
    report = json.loads((out / "ablation.json").read_text())
    assert list(report["variants"]) == ["base", "all"]
    for name, r in report["variants"].items():
        assert r["episodes"] == 1 * 2 * 16
        saved = load_checkpoint(latest_checkpoint(out / f"{name}-s0" / "checkpoints"))["config"]
        assert (saved["model"]["distance_bias"], saved["model"]["local_k"], saved["train"]["baseline"]) == (
            ("none", 0, "ttest") if name == "base" else ("icam", 4, "multistart"))
        with (out / f"{name}-s0" / "metrics.csv").open() as f:
            assert r["val_cost"] == pytest.approx(float(list(csv.DictReader(f))[-1]["val_cost"]))
        for decode in ("greedy", "greedy-aug:8"):
            with (out / f"{name}-s0" / "eval" / decode.replace(":", "") / "A" / "summary.csv").open() as f:
                rows = list(csv.DictReader(f))
            assert len(rows) == 2
            gaps = [100 * (float(x["cost"]) - float(x["reference"])) / float(x["reference"]) for x in rows]
            assert r["eval"]["sets"]["A"][decode]["gap_pct"] == pytest.approx(statistics.fmean(gaps), abs=1e-3)
            gen = r["eval"]["generated"]["12"][decode]
            assert gen["mean_cost"] > 0 and set(gen) == {"s_per_instance", "mean_cost", "gap_to_pyvrp_pct"}
        # the 8 symmetries' best is never worse than the plain greedy route on the same instance
        gen = r["eval"]["generated"]["12"]
        assert gen["greedy-aug:8"]["mean_cost"] <= gen["greedy"]["mean_cost"] * (1 + 1e-5)
