"""A trained run as a shipped model: the slim checkpoint, its figures and the model card (the
command line is launch/export.py)."""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.config import PRESETS, Config, config_from_dict, load_config
from common.errors import CheckpointError
from common.machine import describe
from common.model.policy import AttentionModel, best_augmented
from common.vrp import stream_seed
from common.vrp.generate import generate_sets, km_per_unit, set_sizes
from common.wire.protocol import Stream

MAX_BYTES = 5 * 2**20  # a shipped model's size limit


def equivalent_command(cfg: Config) -> str:
    """A `launch.local` command that trains this configuration (the preset and every field that differs)."""
    base = load_config(cfg.preset) if cfg.preset in PRESETS else None
    parts = ["python -m launch.local --actors 0", f"--preset {cfg.preset}", f"--epochs {cfg.train.epochs}",
             f"--batches {cfg.train.batches_per_epoch}", f"--batch-size {cfg.train.batch_size}"]
    shown = {"epochs", "batches_per_epoch", "batch_size"}
    mine, theirs = cfg.to_dict(), base.to_dict() if base is not None else {}
    for section, fields in mine.items():
        if not isinstance(fields, dict):
            continue
        for key, value in fields.items():
            if (section == "train" and key in shown) or theirs.get(section, {}).get(key) == value:
                continue
            parts.append(f"--set {section}.{key}={value}")
    return " ".join(parts)


@torch.no_grad()
def figures(policy: AttentionModel, cfg: Config, num: int, batch: int = 500) -> dict[str, Any]:
    """Greedy and greedy-aug:8 mean costs on `num` instances of the preset's evaluation stream."""
    sets = generate_sets(cfg.problem, num, stream_seed(0, Stream.EVAL))  # launch.eval --instances PRESET's
    km = km_per_unit(cfg.problem)
    greedy, aug = [], []
    t0 = time.perf_counter()
    for inst in sets:
        for lo in range(0, inst.batch_size, batch):
            part = inst.index(slice(lo, lo + batch))
            greedy.append(policy.decode(part, "greedy").cost.double())
            aug.append(best_augmented(policy, part, 8).cost.double())
    sizes = set_sizes(cfg.problem, num)
    across = f", n = {', '.join(map(str, sizes))} alike" if len(sizes) > 1 else ""
    return {"instances": num, "distribution": f"preset {cfg.preset} (launch.eval --instances {cfg.preset} "
                                              f"--num {num} --seed 0){across}",
            "units": "km" if km != 1.0 else "unit square",
            "greedy": float(torch.cat(greedy).mean()) * km, "greedy_aug8": float(torch.cat(aug).mean()) * km,
            "seconds": time.perf_counter() - t0}


def training_record(state: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    cfg = state["config"]["train"]
    rows = state.get("metrics") or []
    vals = [float(r["val_cost"]) for r in rows if isinstance(r.get("val_cost"), (int, float))
            and math.isfinite(r["val_cost"])]
    machines_file = run_dir / "machines.json"
    machines = []
    if machines_file.is_file():
        try:
            machines = sorted({m["machine"] for m in json.loads(machines_file.read_text())})
        except (ValueError, KeyError, TypeError):
            machines = []
    return {
        "epochs": int(state.get("epoch", len(rows))),
        "updates": int(state["version"]),
        "episodes": int(state["version"]) * int(cfg["batch_size"]),
        "training_hours": sum(float(r.get("epoch_s", 0.0)) for r in rows) / 3600,
        "baseline_updates": int(rows[-1]["baseline_updates"]) if rows else 0,
        "val_cost_last": vals[-1] if vals else None,
        "val_cost_best": min(vals) if vals else None,
        "val_cost_first": vals[0] if vals else None,
        "machines": machines or [f"{describe()} (the exporting machine; the run recorded none)"],
        "precision": str(cfg.get("precision", "fp32")),  # what it trained in (`auto` is resolved at the start)
    }


def init_record(cfg: Config) -> dict[str, Any] | None:
    """Where a fine-tuned run's initial weights came from (`train.init`), with the budget of the
    model card beside them when there is one (a shipped model's): its episodes and hours in all,
    those of the model it started from in turn included (`chain`: the starts, nearest first)."""
    if not cfg.train.init:
        return None
    where = Path(cfg.train.init)
    rec: dict[str, Any] = {"from": cfg.train.init}
    card = (where if where.is_dir() else where.parent) / "card.json"
    try:
        other = json.loads(card.read_text())
        episodes, hours = int(other["training"]["episodes"]), float(other["training"]["training_hours"])
        before = other.get("init") or {}
        if "episodes" in before:  # the start was itself fine-tuned: count its start's budget too
            episodes += int(before["episodes"])
            hours += float(before["training_hours"])
        chain = [str(other["name"]), *map(str, before.get("chain", [before["name"]] if "name" in before else []))]
        rec.update(name=str(other["name"]), episodes=episodes, training_hours=hours, chain=chain)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return rec


def card_text(name: str, card: dict[str, Any]) -> str:
    t, f, init = card["training"], card["figures"], card.get("init")
    lines = [
        f"# qroute pretrained model `{name}`", "",
        f"- Preset `{card['preset']}`: {card['problem']}; encoder {card['encoder']}.",
        (f"- Trained by: `{card['command']}`" if card["command"] else
         "- Trained by the equivalent of (reconstructed from its configuration):"),
        f"- Equivalent `launch.local` command: `{card['equivalent_command']}`",
        f"- Budget: {t['epochs']} epochs, {t['updates']:,} updates, {t['episodes']:,} episodes; "
        f"{t['baseline_updates']} baseline updates.",
    ]
    if init and "episodes" in init:
        via = f"; {' <- '.join(init['chain'])}" if len(init.get("chain", [])) > 1 else ""
        lines.append(f"- Started from the weights of `{init['from']}` (its card: {init['episodes']:,} episodes, "
                     f"{init['training_hours']:.2f} h of training, its own starts included{via}); with them, "
                     f"{init['episodes'] + t['episodes']:,} episodes in all.")
    elif init:
        lines.append(f"- Started from the weights of `{init['from']}` (no model card beside it: their training "
                     "budget is not counted here).")
    lines += [
        f"- Training time: {t['training_hours']:.2f} h (the sum of the epochs' times) on "
        + "; ".join(t["machines"]) + f", in {t.get('precision', 'fp32')}.",
    ]
    if t["val_cost_last"] is not None:
        lines.append(f"- Validation (greedy, the run's validation set, each epoch): {t['val_cost_first']:.4f} after "
                     f"epoch 0, {t['val_cost_last']:.4f} at the end, best {t['val_cost_best']:.4f}.")
    if f:
        lines.append(f"- On {f['instances']:,} instances of {f['distribution']}, {f['units']} units: greedy "
                     f"{f['greedy']:.4f}, greedy-aug:8 {f['greedy_aug8']:.4f} (mean cost; {f['seconds']:.1f} s).")
    lines += [f"- Note: {n}" for n in card.get("notes", [])]
    lines += [
        f"- File: `{card['file']}`, {card['bytes']:,} bytes, sha256 `{card['sha256']}` (the checkpoint's "
        "configuration and weights; no optimizer or baseline state, so it evaluates but does not resume).",
        "", "Use:", "", "```", f"python -m launch.eval --checkpoint pretrained/{name} --instances {card['example']}",
        "```", "",
    ]
    return "\n".join(lines)


def example_instances(cfg: Config) -> str:
    """The model card's `--instances` example: a shipped file of the model's problem, or (for a model
    trained on the japan-proxy suppliers, whose coordinates are km) 100 instances of its preset."""
    if cfg.problem.source == "japan-proxy":
        return f"{cfg.preset} --num 100"
    return ("common/data/instances/SDVRP/SET-1/SD1.vrp" if cfg.problem.split
            else "common/data/instances/CVRP/A/A-n32-k5.vrp")


# what a card says of `problem.route_size` beyond the X recipe's own (triangular, mode 6)
ROUTE_SIZE_CARD = {"uniform": ", route sizes uniform on [3, 25]",
                   "mixed": ", route sizes by the X recipe's or uniform on [3, 25], half each"}


def export(run: Path, name: str, out: Path, command: str | None, eval_num: int,
           notes: Sequence[str] = ()) -> Path:
    from learner.checkpoint import load_checkpoint_with_path, save_checkpoint

    state, source = load_checkpoint_with_path(run)
    cfg = config_from_dict(state["config"])
    inference = config_from_dict(state["config"])
    inference.train.precision = "fp32"  # the card's figures as launch.eval gives them by default
    policy = AttentionModel(inference)
    policy.load_state_dict(state["model"])
    policy.eval()
    folder = out / name
    training = training_record(state, run if run.is_dir() else source.parent.parent)
    slim = {"config": state["config"], "model": state["model"], "version": state["version"],
            "exported": {"from": str(source), "name": name}}
    path = save_checkpoint(folder, int(state["version"]), slim, keep=1)
    data = path.read_bytes()
    if len(data) > MAX_BYTES:
        raise CheckpointError(f"{path}: {len(data):,} bytes, over the {MAX_BYTES:,} a shipped model may have")
    m, p = cfg.model, cfg.problem
    sizes = (f"{p.num_customers}..{p.num_customers_max} customers (one size per batch)"
             if p.num_customers_max > p.num_customers else f"{p.num_customers} customers")
    shape = ("demand and capacity by Uchoa et al.'s X recipe" + ROUTE_SIZE_CARD.get(p.route_size, "")
             if p.source == "uchoa" else f"demand {p.demand_low}..{p.demand_high}, capacity {p.capacity}")
    card = {
        "name": name, "preset": cfg.preset,
        "problem": f"{p.kind.upper()}, {sizes}, {shape}, {p.source}",
        "encoder": (f"{m.encoder_layers} layers x ({m.quantum_heads} quantum + {m.classical_heads} classical heads), "
                    f"d = {m.embed_dim}" + (f", distance bias {m.distance_bias} (encoder and decoder)"
                                            if m.distance_bias != "none" else "")
                    + (f", a local view of the {m.local_k} nearest feasible nodes" if m.local_k else "")),
        "command": command, "equivalent_command": equivalent_command(cfg),
        "training": training, "init": init_record(cfg), "notes": list(notes),
        "figures": figures(policy, cfg, eval_num) if eval_num > 0 else {},
        "file": path.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
        "example": example_instances(cfg),
        "config": state["config"],
    }
    (folder / "card.json").write_text(json.dumps(card, indent=2) + "\n")
    (folder / "README.md").write_text(card_text(name, card))
    return folder
