"""common/model/decoding.py: one registry of decode strategies, parsed from their option text."""

from __future__ import annotations

import pytest
import torch

from common.errors import ConfigError
from common.model.decoding import STRATEGIES, Decoding, get_decoding
from common.model.policy import AttentionModel
from common.vrp.generate import training_batch
from tests.helpers import small_config


@pytest.mark.parametrize("text", ["greedy", "sample:1", "sample:128", "greedy-aug:1", "greedy-aug:8",
                                  "greedy-aug:64", "sample-aug:16", "multistart-aug:8"])
def test_every_form_parses_and_reads_back(text: str) -> None:
    d = get_decoding(text)
    assert str(d) == text and d.name in STRATEGIES


@pytest.mark.parametrize("text", ["greedy:2", "sample", "sample:0", "sample:x", "greedy-aug:9", "sample-aug:12",
                                  "multistart-aug:9", "beam:4", ""])
def test_a_bad_form_is_one_error_naming_every_form(text: str) -> None:
    with pytest.raises(ConfigError) as exc:
        get_decoding(text)
    assert all(s.form in str(exc.value) for s in STRATEGIES.values())


def test_each_strategy_runs_and_the_searches_are_never_worse_than_greedy() -> None:
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    policy = AttentionModel(cfg).eval()
    inst = training_batch(cfg, 3).index(slice(0, 4))
    greedy = Decoding("greedy").run(policy, inst)
    assert torch.equal(greedy.actions, policy.decode(inst, "greedy").actions)
    assert torch.allclose(Decoding("greedy-aug", 1).run(policy, inst).cost, greedy.cost)  # the identity view
    for text in ("greedy-aug:8", "multistart-aug:2"):
        assert bool((get_decoding(text).run(policy, inst).cost <= greedy.cost + 1e-5).all()), text
    a, b = get_decoding("sample:8").run(policy, inst, seed=5), get_decoding("sample:8").run(policy, inst, seed=5)
    assert torch.equal(a.actions, b.actions)  # seeded
