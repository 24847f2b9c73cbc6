"""The japan-proxy data set: invariants of the builder, byte-identical regeneration, the preset's sampler."""

from __future__ import annotations

import csv

import numpy as np
import torch

from common.config import load_config
from common.vrp import generate
from common.vrp.files import read_instance
from common.vrp.generate import JAPAN_PROXY, km_per_unit
from common.vrp.japan import ANJO, NON_HONSHU, PREFECTURES, build, great_circle_km, on_an_island, project_km

DATA = JAPAN_PROXY.parent


def _rows() -> list[dict[str, str]]:
    with (DATA / "japan-proxy.csv").open() as f:
        return list(csv.DictReader(f))


def test_regenerates_byte_identically() -> None:
    vrp, table = build()
    assert vrp == (DATA / "japan-proxy.vrp").read_text()
    assert table == (DATA / "japan-proxy.csv").read_text()


def test_proxy_invariants() -> None:
    rows = _rows()
    assert len(rows) == 289 and rows[0]["name"] == ANJO[0] and rows[0]["prefecture"] == "Aichi"
    assert float(rows[0]["x_km"]) == 0.0 and float(rows[0]["y_km"]) == 0.0 and rows[0]["demand"] == "0"
    honshu = set(PREFECTURES.values())
    assert {r["prefecture"] for r in rows} <= honshu and not NON_HONSHU & set(PREFECTURES)
    assert len({r["geonameid"] for r in rows}) == 289  # distinct places
    lat, lon = np.array([float(r["lat"]) for r in rows]), np.array([float(r["lon"]) for r in rows])
    assert all(on_an_island(a, b) is None for a, b in zip(lat, lon))
    assert lat.min() > 33.4 and lat.max() < 41.6 and lon.min() > 130.8 and lon.max() < 142.2  # Honshu's extent
    # demand rule: 1..23, increasing with population rank
    dem = np.array([int(r["demand"]) for r in rows[1:]])
    pop = np.array([int(r["population"]) for r in rows[1:]])
    assert dem.min() == 1 and dem.max() == 23
    ranks = pop.argsort().argsort() / 287
    assert np.array_equal(dem, 1 + np.round(22 * ranks).astype(int))
    # distances: the projection against the great circle, and a dense core with a long tail
    gc = np.array([float(r["great_circle_km_to_factory"]) for r in rows[1:]])
    proj = np.array([np.hypot(float(r["x_km"]), float(r["y_km"])) for r in rows[1:]])
    assert np.all(np.abs(proj - gc) < 0.03 * gc + 1.0)
    assert np.median(gc) < 200 and gc.max() > 400
    assert abs(great_circle_km(34.4, 132.45, ANJO[1], ANJO[2]) - 415) < 15  # Hiroshima-Anjo
    x, y = project_km(ANJO[1] + 1.0, ANJO[2])
    assert x == 0.0 and abs(y - 111.19) < 0.01


def test_preset_samples_twelve_suppliers_of_the_file() -> None:
    cfg = load_config("japan-proxy")
    assert cfg.problem.num_customers == 12 and cfg.problem.split
    inst = generate(cfg.problem, 64, 3)
    fi = read_instance(DATA / "japan-proxy.vrp")
    coords, scale = fi.normalised()
    assert km_per_unit(cfg.problem) == scale
    assert inst.locs.shape == (64, 13, 2)
    assert torch.allclose(inst.locs[:, 0], torch.tensor(coords[0], dtype=torch.float32).expand(64, 2))
    for b in range(64):
        idx = [int(np.flatnonzero(np.abs(coords - p.numpy()).max(1) < 1e-6)[0]) for p in inst.locs[b]]
        assert idx[0] == 0 and len(set(idx[1:])) == 12 and 0 not in idx[1:]
        assert torch.equal(inst.demand[b], torch.tensor(fi.demand[idx], dtype=torch.float32))
    assert torch.equal(generate(cfg.problem, 64, 3).locs, inst.locs)  # seeded


def test_eval_keeps_the_preset_frame_and_reports_km() -> None:
    from common.vrp import stream_seed
    from evaluation.instances import load_instances

    cfg = load_config("japan-proxy")
    fis = load_instances("japan-proxy", None, 4, 0)[0]
    inst = generate(cfg.problem, 4, stream_seed(0, 99))
    km = km_per_unit(cfg.problem)
    for i, fi in enumerate(fis):
        assert torch.allclose(fi.to_instances().locs[0], inst.locs[i], atol=1e-6)  # the model's own frame
        actions = [a for c in range(1, 13) for _ in range(-(-int(fi.demand[c]) // fi.capacity)) for a in (c, 0)]
        path = inst.locs[i][[0, *actions]].double().numpy()
        model_units = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        assert abs(fi.cost(actions) - km * model_units) < 1e-6 * km * model_units  # costs in km
