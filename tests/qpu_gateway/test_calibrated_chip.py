"""A calibrated chip: the ISA's characteristics, placement scores, fidelity-aware packing against
brute force, the noise model from the calibration, and mitigation under it."""

from __future__ import annotations

import itertools
import json
import math
import random
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from common.wire.messages import QpuJob
from qpu_gateway.backends import Noise, SampledBackend, make_backend
from qpu_gateway.calibration import calibrate_readout
from qpu_gateway.core import Gateway, GatewayOptions
from qpu_gateway.fidelity import READ, depolarising_keep, native_ops, placement_score
from qpu_gateway.jobs import exact_values
from qpu_gateway.native import two_qubit_choice
from qpu_gateway.packing import pack, pack_scored, placements
from qpu_gateway.plan import main as plan_main
from qpu_gateway.topology import ASPEN8, Chip, from_user, load_chip


def test_every_isa_characteristic_is_read() -> None:
    raw = json.loads(ASPEN8.read_text())
    chip = load_chip("aspen-8")
    seen = 0
    for ins in raw["instructions"]:
        for site in ins["sites"]:
            ids = site["node_ids"]
            for c in site["characteristics"]:
                if not set(ids) <= chip.qubits:
                    continue
                got = chip.qubit_info[ids[0]] if len(ids) == 1 else chip.edge_info.get((min(ids), max(ids)))
                if got is None:  # an edge whose ends are usable but which offers no CZ/XY is not an edge
                    continue
                assert got[c["name"]] == c["value"]
                if "error" in c:
                    assert got[c["name"] + "_error"] == c["error"]
                seen += 1
    bench = {b["name"]: b for b in raw["benchmarks"]}
    for site in bench["randomized_benchmark_1q"]["sites"]:
        q = site["node_ids"][0]
        if q in chip.qubits:
            assert chip.qubit_fidelity(q, "fRB") == site["characteristics"][0]["value"]
    (together,) = bench["randomized_benchmark_simultaneous_1q"]["sites"]
    for q, c in zip(together["node_ids"], together["characteristics"]):
        if q in chip.qubits:
            assert chip.qubit_fidelity(q, "fRB_simultaneous") == c["value"]
    assert seen > 100 and chip.calibrated
    assert chip.gate_fidelity(21, 20, "CZ") == chip.edge_info[(20, 21)]["fCZ"]
    assert not load_chip("square:3x3").calibrated and placement_score(load_chip("square:3x3"), "line6",
                                                                      (0, 1, 2, 5, 4, 3)) == 1.0


def test_user_chip_files_carry_fidelities(tmp_path) -> None:
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"qubits": [{"id": 0, "fRO": 0.9}, {"id": 1, "fRO": 0.8, "fRB": 0.99}, 2],
                             "edges": [[0, 1, ["CZ", "XY"], {"fCZ": 0.9, "fXY": 0.97}], [1, 2, ["CZ"]]]}))
    chip = from_user(f)
    assert chip.qubit_fidelity(1, "fRB") == 0.99 and chip.qubit_fidelity(2, "fRO") is None
    assert chip.gate_fidelity(1, 0, "XY") == 0.97 and chip.gate_fidelity(1, 2, "CZ") is None
    assert two_qubit_choice(chip, 0, 1) == "XY"  # 0.97^2 = 0.941 > 0.9: two XY beat one CZ
    assert two_qubit_choice(chip, 1, 2) == "CZ"
    for bad, msg in ((
            {"qubits": [{"id": 0, "fRO": 1.5}, 1], "edges": [[0, 1]]}, "fRO"),
            ({"qubits": [0, 1], "edges": [[0, 1, ["CZ"], {"fXY": 0.9}]]}, "does not offer XY")):
        f.write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=msg):
            from_user(f)


def test_placement_score_is_the_product_of_its_gates_and_readouts() -> None:
    chip = load_chip("aspen-8")
    plc = (32, 33, 34, 35, 36, 37)
    ops = native_ops("line6", plc, chip)
    expect = 1.0
    for name, _, qs in ops:
        if name in ("CZ", "XY"):
            expect *= chip.edge_info[(min(qs), max(qs))]["f" + name]
        elif name == "RX":
            expect *= chip.qubit_info[qs[0]]["fRB_simultaneous"]
    for pos in READ["line6"]:
        expect *= chip.qubit_info[plc[pos]]["fRO"]
    assert math.isclose(placement_score(chip, "line6", plc), expect)
    assert sum(name in ("CZ", "XY") for name, _, _ in ops) >= 8  # 3 states x 2 + 2 couplings, XY counted twice
    assert depolarising_keep(0.75, 1) == 0.5 and math.isclose(depolarising_keep(0.85, 2), 0.8)


def _calibrated_random_chip(n: int, p: float, seed: int) -> Chip:
    r = random.Random(seed)
    edges = {(a, b): frozenset({"CZ"}) for a, b in itertools.combinations(range(n), 2) if r.random() < p}
    return Chip(f"random-{seed}", frozenset(range(n)), edges,
                {q: {"fRO": r.uniform(0.8, 1.0), "fRB": r.uniform(0.97, 1.0)} for q in range(n)},
                {e: {"fCZ": r.uniform(0.7, 1.0)} for e in edges})


def _brute(chip: Chip, layout: str, count: int | None, threshold: float = 0.0) -> tuple[int, float]:
    """(most placements, best product) over every set of disjoint placements (or of `count`)."""
    score = {p: placement_score(chip, layout, p) for p in placements(chip, layout)}
    cands = [p for p in score if score[p] >= threshold]
    best = (0, 0.0)
    most = len(chip.qubits) // len(cands[0]) if cands else 0
    for r in range(most + 1) if count is None else [count]:
        for combo in itertools.combinations(cands, r):
            qs = [q for p in combo for q in p]
            if len(qs) == len(set(qs)):
                best = max(best, (r, math.prod(score[p] for p in combo)))
    return best


@pytest.mark.parametrize("layout", ["factorized", "line6"])
def test_fidelity_packing_is_exact_against_brute_force(layout: str) -> None:
    counts = []
    for seed in range(6):
        chip = _calibrated_random_chip(9 if layout == "factorized" else 12, 0.4 if layout == "factorized" else 0.25,
                                       seed)
        if not placements(chip, layout):
            continue
        full = pack_scored(chip, layout, "fidelity")
        n, prod = _brute(chip, layout, None)
        counts.append(n)
        assert full.optimal and full.count == n == pack(chip, layout).count
        assert math.isclose(full.score, prod, rel_tol=1e-9), seed
        assert full.scores == sorted(full.scores, reverse=True)
        for k in range(1, n + 1):
            best_k = pack_scored(chip, layout, "fidelity", count=k)
            assert best_k.count == k and math.isclose(best_k.score, _brute(chip, layout, k)[1], rel_tol=1e-9)
        every = sorted(placement_score(chip, layout, p) for p in placements(chip, layout))
        cut = every[len(every) // 2]
        above = pack_scored(chip, layout, "threshold", threshold=cut)
        assert all(s >= cut for s in above.scores)
        assert (above.count, pytest.approx(above.score)) == _brute(chip, layout, None, cut)
    assert max(counts) >= 2  # some chip holds several placements: the choice among packings is tested


def test_plan_cli_prints_the_best_placements(capsys) -> None:
    assert plan_main(["--layout", "line6", "--count", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    chip = load_chip("aspen-8")
    assert len(out["placements"]) == 2 and out["scores"] == sorted(out["scores"], reverse=True)
    assert out["scores"][0] == max(placement_score(chip, "line6", p) for p in placements(chip, "line6"))
    assert math.isclose(out["score"], out["scores"][0] * out["scores"][1])
    for p, s in zip(out["placements"], out["scores"]):
        assert all(chip.has_edge(a, b) for a, b in zip(p, p[1:]))
        assert math.isclose(s, placement_score(chip, "line6", tuple(p)))
    with pytest.raises(ConfigError, match="cannot hold 3 disjoint 4q"):
        plan_main(["--layout", "4q", "--count", "3"])
    with pytest.raises(ConfigError, match="--threshold"):
        plan_main(["--layout", "4q", "--objective", "threshold"])


def _job(layout: str, shots: int, heads: int = 2, nodes: int = 3, seed: int = 0) -> QpuJob:
    g = torch.Generator().manual_seed(seed)
    return QpuJob("b", layout, "QK", shots, 1e9, torch.rand(heads, nodes, 3, generator=g) * 6 - 3,
                  torch.rand(heads, nodes, 3, generator=g) * 6 - 3)


def test_chip_noise_batched_equals_per_slot_and_rounds_add_reset_errors() -> None:
    """The batched path's chip noise (gates, readout, reset after the first round) has the per-slot
    path's distribution: the same job's values agree within their standard errors, both paths pull
    the values towards 0 (depolarising and readout shrink parities), a second round more."""
    chip = load_chip("aspen-8")
    job = _job("factorized", 20000, heads=2, nodes=8)
    exact = exact_values(job)
    got = {}
    for simulates, rounds in ((True, 1), (False, 1), (True, 2)):
        backend = SampledBackend(Noise(chip=True), seed=3)
        backend.simulates = simulates
        gw = Gateway(chip, backend, GatewayOptions(rounds=rounds))
        p = gw.submit(job)
        gw.process_pending()
        assert p.reply is not None and p.reply.ok
        got[simulates, rounds] = (p.reply.values, p.reply.stderr)
    (fast, se_f), (slow, se_s) = got[True, 1], got[False, 1]
    assert float(((fast - slow).abs() / (se_f**2 + se_s**2).sqrt()).max()) < 5
    shrink = float(fast.abs().sum() / exact.abs().sum())
    assert 0.3 < shrink < 0.95  # noise shrinks the values; the calibration's, not a vacuous one
    two = got[True, 2][0]
    assert float(two.abs().sum()) < float(fast.abs().sum())  # the 32 circuits do not fit one round of 15
    # fidelity packing puts a small call (8 circuits, 15 placements) on the best 8 placements
    small = _job("factorized", 1000, heads=1, nodes=1)
    used = {}
    for objective in ("count", "fidelity"):
        backend = SampledBackend(Noise(chip=True), seed=4)
        gw = Gateway(chip, backend, GatewayOptions(objective=objective))
        run_tasks = backend.run_tasks
        seen: list[tuple[int, ...]] = []

        def spy(tasks, placements, *args, _seen=seen, _run=run_tasks, **kw):  # type: ignore[no-untyped-def]
            _seen.extend(placements)
            return _run(tasks, placements, *args, **kw)

        backend.run_tasks = spy  # type: ignore[method-assign]
        p = gw.submit(small)
        gw.process_pending()
        assert p.reply is not None and p.reply.ok and p.reply.stats["circuits"] == 8
        used[objective] = set(seen)
    best8 = pack_scored(chip, "factorized", "fidelity", count=8)
    assert used["fidelity"] == set(best8.placements) and len(used["count"]) == 8
    score = {o: math.prod(placement_score(chip, "factorized", q) for q in used[o]) for o in used}
    assert score["fidelity"] > score["count"], score
    everything = [placement_score(chip, "factorized", q) for q in pack(chip, "factorized").placements]
    # the best 8 disjoint placements beat the best 8 of the largest packing (they need not be among them)
    assert best8.score > math.prod(sorted(everything)[-8:])


def test_readout_mitigation_calibrated_against_the_chip_noise() -> None:
    chip = load_chip("aspen-8")
    job = _job("factorized", 20000, heads=2, nodes=3, seed=1)
    errs = {}
    for mitigate in (False, True):
        backend = make_backend("sampled", Noise(symmetrize=mitigate, chip=True), seed=6)
        corr = calibrate_readout(backend, chip, 20000) if mitigate else None
        if corr is not None:  # each qubit's flip rate: its 1 - fRO, plus the errors of preparing |1>
            extra = [e - (1 - chip.qubit_info[q]["fRO"]) for q, e in corr.eps.items()]
            assert min(extra) > -0.01 and 0.0 < float(np.mean(extra)) < 0.05, extra
        gw = Gateway(chip, backend, correction=corr)
        p = gw.submit(job)
        gw.process_pending()
        assert p.reply is not None
        errs[mitigate] = float((p.reply.values - exact_values(job)).abs().mean())
    assert errs[True] < errs[False], errs
    np.testing.assert_array_less(0.0, np.array(list(errs.values())))


def test_each_call_starts_on_the_next_placement_so_no_key_node_is_pinned_to_one() -> None:
    """A `line6` job's circuits come in (head, query, key, setting) order, 10 per query, and a call
    takes 5 of them; were circuit n of every call on placement n, each (key, setting) would run on
    one placement for every query and head (the worst one damping that key's column throughout).
    Call c starts on placement c mod 5: every (key, setting) meets every placement, and each
    placement runs a fifth of the circuits."""
    chip = load_chip("aspen-8")
    backend = SampledBackend(Noise(chip=True), seed=0)
    gw = Gateway(chip, backend)
    seen: list[tuple[Any, tuple[int, ...]]] = []
    run_tasks = backend.run_tasks

    def spy(tasks, placements, *args, **kw):  # type: ignore[no-untyped-def]
        seen.extend(zip(tasks, placements))
        return run_tasks(tasks, placements, *args, **kw)

    backend.run_tasks = spy  # type: ignore[method-assign]
    p = gw.submit(_job("line6", 200, heads=2, nodes=5))
    gw.process_pending()
    assert p.reply is not None and p.reply.ok and len(seen) == 2 * 25 * 2
    five = set(pack(chip, "line6").placements)
    where: dict[tuple[int, Any], set[tuple[int, ...]]] = {}
    for t, plc in seen:
        where.setdefault((t.b, t.setting), set()).add(plc)
    assert all(w == five for w in where.values()), where
    count = {plc: sum(1 for _, q in seen if q == plc) for plc in five}
    assert set(count.values()) == {20}
