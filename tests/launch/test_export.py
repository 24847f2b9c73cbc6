"""launch.export: a shipped model is the run's weights in a small checkpoint whose card tells the truth."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import pytest
import torch

from launch import eval as evaluate
from launch.export import main as export
from learner.checkpoint import load_checkpoint, policy_from_checkpoint
from tests.helpers import call_module


def test_export_ships_the_runs_weights_with_a_true_card(tmp_path: Path, checkpoint: Path) -> None:
    assert export([str(checkpoint), "--name", "m", "--out", str(tmp_path), "--eval-num", "24", "--threads", "1",
                   "--note", "trained beside a test run"]) == 0
    folder = tmp_path / "m"
    card = json.loads((folder / "card.json").read_text())
    ckpt = folder / card["file"]
    data = ckpt.read_bytes()
    assert len(data) == card["bytes"] <= 5 * 2**20
    digest = (folder / f"{card['file']}.sha256").read_text().split()[0]
    assert hashlib.sha256(data).hexdigest() == card["sha256"] == digest
    run_state, slim = load_checkpoint(checkpoint), load_checkpoint(folder)
    assert set(slim) == {"config", "model", "version", "exported"} and slim["config"] == run_state["config"]
    assert all(torch.equal(slim["model"][k], v) for k, v in run_state["model"].items())
    rows = run_state["metrics"]
    t = card["training"]
    assert t["episodes"] == run_state["version"] * run_state["config"]["train"]["batch_size"]
    assert t["val_cost_last"] == pytest.approx(rows[-1]["val_cost"])
    assert t["training_hours"] == pytest.approx(sum(r["epoch_s"] for r in rows) / 3600)
    assert any("cores" in m for m in t["machines"])  # the trainer recorded its machine
    text = (folder / "README.md").read_text()
    assert card["sha256"] in text and f"{t['episodes']:,} episodes" in text
    assert card["notes"] == ["trained beside a test run"] and "- Note: trained beside a test run" in text
    # the card's greedy figure is launch.eval's mean cost on the instances it names
    out = tmp_path / "ev"
    policy_from_checkpoint(folder)  # loads as any checkpoint
    assert evaluate.main(["--checkpoint", str(folder), "--instances", "kool-cvrp20", "--num", "24", "--out", str(out),
                          "--reference", "none", "--threads", "1"]) == 0
    with (out / "summary.csv").open() as f:
        costs = [float(r["cost"]) for r in csv.DictReader(f)]
    assert card["figures"]["greedy"] == pytest.approx(sum(costs) / len(costs), rel=1e-5)
    assert card["figures"]["greedy_aug8"] <= card["figures"]["greedy"] + 1e-9


def test_export_refuses_bad_input(tmp_path: Path, checkpoint: Path) -> None:
    r = call_module("launch.export", str(checkpoint), "--name", "../x", "--out", str(tmp_path))
    assert r.returncode == 2 and "--name must be a plain folder name" in r.stderr
    not_ckpt = tmp_path / "notes.txt"
    not_ckpt.write_text("hello")
    r = call_module("launch.export", str(not_ckpt), "--name", "x", "--out", str(tmp_path))
    assert r.returncode == 2 and "not a checkpoint" in r.stderr and "weights_only" not in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("preset", ["paper", "paper-classical", "kool-cvrp20", "kool-sdvrp20", "japan-proxy"])
def test_the_cards_example_names_instances_of_the_models_problem(preset: str) -> None:
    from common.config import load_config
    from common.vrp.files import read_instance
    from evaluation.model_card import example_instances

    cfg = load_config(preset)
    example = example_instances(cfg)
    if cfg.problem.source == "japan-proxy":  # km coordinates: the preset's own instances, not a unit-square file
        assert example == f"{preset} --num 100"
        return
    inst = read_instance(Path(example))
    assert inst.split == cfg.problem.split


def test_a_fine_tuned_models_card_counts_the_budget_of_the_model_it_started_from(tmp_path: Path,
                                                                                  checkpoint: Path) -> None:
    """A general-cvrp run started from a shipped model (`train.init`): the card names the start,
    adds its card's episodes to the run's, and says the sizes it was trained on."""
    from learner.trainer import Trainer
    from tests.helpers import small_config

    assert export([str(checkpoint), "--name", "start", "--out", str(tmp_path), "--eval-num", "0"]) == 0
    start = json.loads((tmp_path / "start" / "card.json").read_text())
    cfg = small_config("kool-cvrp20", epochs=1, init=str(tmp_path / "start"))
    cfg.preset, cfg.problem.source, cfg.problem.num_customers_max = "general-cvrp", "uchoa", 24
    cfg.problem.route_size = "uniform"
    Trainer(cfg, tmp_path / "run", progress=False).run()
    assert export([str(tmp_path / "run"), "--name", "tuned", "--out", str(tmp_path), "--eval-num", "8",
                   "--threads", "1"]) == 0
    card = json.loads((tmp_path / "tuned" / "card.json").read_text())
    assert card["init"] == {"from": str(tmp_path / "start"), "name": "start",
                            "episodes": start["training"]["episodes"],
                            "training_hours": pytest.approx(start["training"]["training_hours"]), "chain": ["start"]}
    total = start["training"]["episodes"] + card["training"]["episodes"]
    text = (tmp_path / "tuned" / "README.md").read_text()
    assert f"Started from the weights of `{tmp_path / 'start'}`" in text and f"{total:,} episodes in all" in text
    assert "20..24 customers (one size per batch)" in card["problem"] and "X recipe" in card["problem"]
    assert "route sizes uniform on [3, 25]" in card["problem"]
    assert f"--set train.init={tmp_path / 'start'}" in card["equivalent_command"]
    # its figure instances: launch.eval's draw of the preset, every size of the range alike
    assert card["figures"]["distribution"].endswith("--seed 0), n = 20, 21, 22, 23, 24 alike")

    # a second stage from the tuned model (e.g. a lower learning rate): its start's budget in all
    cfg2 = small_config("kool-cvrp20", epochs=1, init=str(tmp_path / "tuned"), lr=5e-5)
    cfg2.preset, cfg2.problem.source, cfg2.problem.num_customers_max = "general-cvrp", "uchoa", 24
    Trainer(cfg2, tmp_path / "run2", progress=False).run()
    assert export([str(tmp_path / "run2"), "--name", "tuned2", "--out", str(tmp_path), "--eval-num", "0"]) == 0
    card2 = json.loads((tmp_path / "tuned2" / "card.json").read_text())
    assert card2["init"]["episodes"] == total and card2["init"]["chain"] == ["tuned", "start"]
    assert card2["init"]["training_hours"] == pytest.approx(start["training"]["training_hours"]
                                                           + card["training"]["training_hours"])
    text2 = (tmp_path / "tuned2" / "README.md").read_text()
    assert f"{total + card2['training']['episodes']:,} episodes in all" in text2 and "; tuned <- start)" in text2
