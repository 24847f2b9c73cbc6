"""VRPLIB instance and solution files: reading, re-costing, writing, and malformed files refused clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import vrplib

from common.errors import InstanceError
from common.vrp.files import read_instance, read_solution, write_solution
from common.vrp.solution import routes_to_actions
from tests.helpers import BAD_INSTANCES, small_config


def test_reference_solution_recosts_to_stated_value(data_dir: Path) -> None:
    fi = read_instance(data_dir / "A-n32-k5.vrp")
    assert fi.num_customers == 31 and fi.capacity == 100 and not fi.split and fi.round_distances
    routes, stated = read_solution(data_dir / "A-n32-k5.sol")
    assert fi.cost(routes_to_actions(routes)) == stated == 784
    sd = read_instance(data_dir / "SD1.vrp")
    assert sd.split and sd.demand.sum() == 600
    inst = sd.to_instances()
    assert float(inst.locs.min()) == 0.0 and float(inst.locs.max()) == 1.0


def test_sol_round_trip(tmp_path: Path, data_dir: Path) -> None:
    fi = read_instance(data_dir / "P-n16-k8.vrp")
    routes, stated = read_solution(data_dir / "P-n16-k8.sol")
    actions = routes_to_actions(routes)
    path = write_solution(tmp_path / "x.sol", actions, fi.cost(actions))
    again = vrplib.read_solution(path)
    assert again["routes"] == routes and again["cost"] == fi.cost(actions)


@pytest.mark.parametrize("name", sorted(BAD_INSTANCES))
def test_malformed_instances_raise_clear_errors(tmp_path: Path, name: str) -> None:
    text, needle = BAD_INSTANCES[name]
    path = tmp_path / f"{name}.vrp"
    path.write_text(text)
    with pytest.raises(InstanceError, match=needle):
        read_instance(path)


def test_generated_instances_are_seeded() -> None:
    from common.vrp import generate

    cfg = small_config("paper")
    a, b = generate(cfg.problem, 4, 7), generate(cfg.problem, 4, 7)
    assert np.array_equal(a.locs.numpy(), b.locs.numpy())
    d = a.demand[:, 1:]
    assert a.split and d.min() >= 1 and d.max() <= 23 and float(a.capacity[0]) == 10


def test_written_files_are_readable_as_the_umask_allows(tmp_path: Path) -> None:
    """.sol files, checkpoints and metrics go through a temporary file (mkstemp: 0o600); they end
    up with the mode any new file of the user gets."""
    import os

    from learner.checkpoint import save_checkpoint
    from learner.runfiles import write_metrics

    old = os.umask(0o027)
    try:
        sol = write_solution(tmp_path / "x.sol", routes_to_actions([[1, 2]]), 3.0)
        ck = save_checkpoint(tmp_path / "checkpoints", 1, {"version": 1})
        write_metrics(tmp_path / "metrics.csv", [{"epoch": 0}], ["epoch"])
    finally:
        os.umask(old)
    for path in (sol, ck, tmp_path / "metrics.csv"):
        assert path.stat().st_mode & 0o777 == 0o640, path
