"""common/config.py: presets, the order file < overrides, value coercion, one-line refusals, the
TOML writer against Python's own TOML reader, the command-line shortcuts and the model hash."""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from pathlib import Path

import pytest

from common.config import (
    PRESETS,
    Config,
    add_config_args,
    config_from_dict,
    dump_toml,
    load_config,
    overrides_from_args,
    parse_override,
)
from common.errors import ConfigError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_survives_a_round_trip_through_its_toml(name: str) -> None:
    """The run folder's config.toml, read back by tomllib, gives the same configuration."""
    cfg = load_config(name)
    assert cfg.preset == name
    again = config_from_dict(tomllib.loads(cfg.to_toml()))
    assert again == cfg


def test_a_file_overrides_the_preset_and_set_overrides_the_file(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('preset = "kool-cvrp20"\n[train]\nlr = 0.5\nbatch_size = 64\n[model]\nembed_dim = 64\n')
    base = load_config("kool-cvrp20")
    cfg = load_config(None, f, ["train.lr=0.25"])
    assert (cfg.train.lr, cfg.train.batch_size, cfg.model.embed_dim) == (0.25, 64, 64)
    assert cfg.problem == base.problem and cfg.train.epochs == base.train.epochs  # the rest is the preset's
    assert load_config("paper", f).preset == "paper"  # --preset beats the file's preset


@pytest.mark.parametrize("text, field, want", [
    ("train.batch_size=16", ("train", "batch_size"), 16),
    ("train.lr=1e-3", ("train", "lr"), 1e-3),
    ("train.lr=2", ("train", "lr"), 2.0),
    ("model.dynamic_demand=true", ("model", "dynamic_demand"), True),
    ("model.dynamic_demand=0", ("model", "dynamic_demand"), False),
    ("model.dynamic_demand=auto", ("model", "dynamic_demand"), None),
    ("train.init= runs/x ", ("train", "init"), "runs/x"),
])
def test_overrides_are_coerced_to_the_fields_type(text: str, field: tuple[str, str], want: object) -> None:
    cfg = load_config("kool-cvrp20", overrides=[text])
    got = getattr(getattr(cfg, field[0]), field[1])
    assert got == want and type(got) is type(want)


@pytest.mark.parametrize("text, says", [
    ("train.batch_size=3.5", "bad value for train.batch_size"),
    ("train.batch_size=many", "bad value for train.batch_size"),
    ("train.lr=nan", "bad value for train.lr"),
    ("train.lr=inf", "bad value for train.lr"),
    ("model.dynamic_demand=yes", "bad value for model.dynamic_demand"),
    ("train.lr", "override must look like section.field=value"),
    ("train.speed=2", "unknown config field train.speed"),
    ("trian.lr=2", "unknown config field trian"),
    ("train=2", "config field train is a section"),
    ("train.lr=-1", "train.lr must be positive"),
    ("train.batch_size=1", "train.batch_size must be >= 2"),
    ("problem.kind=tsp", "problem.kind must be sdvrp or cvrp"),
    ("problem.demand_high=40", "cvrp: problem.demand_high must not exceed capacity"),
    ("model.quantum_heads=0", "model needs at least one encoder head"),
    ("train.device=gpu", "train.device must be"),
])
def test_bad_values_are_refused_in_one_line_naming_the_field(text: str, says: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config("kool-cvrp20", overrides=["model.classical_heads=0", text] if "quantum" in text else [text])
    assert says in str(exc.value) and "\n" not in str(exc.value)


def test_an_unknown_field_lists_the_sections_fields() -> None:
    with pytest.raises(ConfigError) as exc:
        load_config("kool-cvrp20", overrides=["train.speed=2"])
    names = {f.name for f in dataclasses.fields(Config().train)}
    assert all(n in str(exc.value) for n in names)


def test_bad_files_and_presets_are_refused_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nlr = ")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[train]\nbatch_size = \"many\"\n")
    for call, says in ((lambda: load_config(None, tmp_path / "none.toml"), "config file not found"),
                       (lambda: load_config(None, bad), "is not valid TOML"),
                       (lambda: load_config(None, wrong), f"{wrong}: bad value for train.batch_size"),
                       (lambda: load_config("kool-cvrp21"), "unknown preset 'kool-cvrp21' (known: ")):
        with pytest.raises(ConfigError) as exc:
            call()
        assert says in str(exc.value) and "\n" not in str(exc.value)


def test_parse_override_nests_the_dotted_name() -> None:
    assert parse_override(" train.lr = 1e-3 ") == {"train": {"lr": "1e-3"}}
    assert parse_override("a.b.c=x=y") == {"a": {"b": {"c": "x=y"}}}  # the value keeps its own '='


@pytest.mark.parametrize("value", ['quote " inside', "back\\slash", "tab\tand newline\nand\x01control", "é ü 東京"])
def test_the_toml_writer_keeps_any_string_as_tomllib_reads_it(value: str) -> None:
    """A string field (a path to start from, say) is written so that TOML reads the same string."""
    data = {"preset": "kool-cvrp20", "train": {"init": value, "lr": 0.1, "epochs": 3, "fast": True}}
    assert tomllib.loads(dump_toml(data)) == data


def test_the_command_line_shortcuts_follow_the_set_values() -> None:
    ap = argparse.ArgumentParser()
    add_config_args(ap)
    args = ap.parse_args(["--set", "train.lr=0.1", "--set", "train.epochs=9", "--epochs", "3", "--batch-size", "8",
                          "--seed", "0"])
    over = overrides_from_args(args)
    assert over == ["train.lr=0.1", "train.epochs=9", "train.epochs=3", "train.batch_size=8", "train.seed=0"]
    assert load_config("kool-cvrp20", overrides=over).train.epochs == 3  # the shortcut wins: it comes last
    for flag in ("--epochs", "--batches", "--batch-size"):
        with pytest.raises(ConfigError, match=f"{flag} must be >= 1"):
            overrides_from_args(ap.parse_args([flag, "0"]))


def test_the_model_hash_follows_the_parameter_shapes_only() -> None:
    """What fixes the weights' shapes (problem kind, model) changes the hash; training choices do not."""
    base = load_config("kool-cvrp20")
    assert load_config("kool-cvrp20", overrides=["train.lr=0.5", "train.epochs=1"]).model_hash() == base.model_hash()
    assert load_config("kool-cvrp20", overrides=["model.embed_dim=64"]).model_hash() != base.model_hash()
    assert load_config("kool-sdvrp20").model_hash() != base.model_hash()


def test_a_model_without_the_later_fields_keeps_the_hash_it_had_before_them() -> None:
    """The hashes of 2026-12-23 before distance_bias and local_k existed (b3d6b59): a learner and
    actors of two releases agree on a model that uses neither; one that uses them hashes apart."""
    from common.config import load_config

    before = {"paper": "47922b8ddd883fcc", "kool-cvrp20": "db62b652a29fd994", "general-sdvrp": "9f1c02298756b524"}
    assert {p: load_config(p).model_hash() for p in before} == before
    assert load_config("general-cvrp-icam").model_hash() != load_config("general-cvrp").model_hash()
    assert load_config("paper", overrides=["model.local_k=4"]).model_hash() != before["paper"]
