"""QPU gateway: chips, packing against brute force, native programs against the logical circuits."""

from __future__ import annotations

import itertools
import json
import math
import random

import numpy as np
import pytest
from pyquil import Program
from pyquil.quilatom import Qubit
from pyquil.quilbase import Gate

from common.errors import ConfigError
from common.quantum.circuits import (
    gate_list,
    pair_program_4q,
    pair_program_line6,
    program_from,
    state_program,
    template,
    wavefunction,
)
from common.wire.protocol import LAYOUT_WIDTH
from qpu_gateway.backends import Slot, slot_probabilities, slot_probabilities_pyquil
from qpu_gateway.native import (
    _H,
    _X,
    check_native,
    compile_native,
    compile_template,
    native_1q,
    rx,
    ry,
    rz,
    xy_matrix,
    zyz,
)
from qpu_gateway.packing import pack, placements
from qpu_gateway.topology import Chip, from_user, line, load_chip, square_lattice


def _random_chip(n: int, p: float, seed: int) -> Chip:
    r = random.Random(seed)
    edges = {(a, b): frozenset({"CZ"}) for a, b in itertools.combinations(range(n), 2) if r.random() < p}
    return Chip(f"random-{seed}", frozenset(range(n)), edges)


def _brute_force(chip: Chip, layout: str) -> int:
    cands = [frozenset(p) for p in placements(chip, layout)]
    best = 0

    def rec(i: int, used: frozenset, k: int) -> None:
        nonlocal best
        best = max(best, k)
        for j in range(i, len(cands)):
            if not cands[j] & used:
                rec(j + 1, used | cands[j], k + 1)
    rec(0, frozenset(), 0)
    return best


def _is_valid(chip: Chip, layout: str, plc: tuple[int, ...]) -> bool:
    need = {"line6": [(i, i + 1) for i in range(5)], "4q": [(0, 1), (1, 2), (2, 3), (3, 0)],
            "factorized": [(0, 1)]}[layout]
    return len(set(plc)) == LAYOUT_WIDTH[layout] and all(chip.has_edge(plc[a], plc[b]) for a, b in need)


@pytest.mark.parametrize("layout", ["line6", "4q", "factorized"])
def test_packing_is_valid_and_optimal_on_small_graphs(layout: str) -> None:
    for seed in range(12):
        chip = _random_chip(9 + seed % 4, 0.35 if layout != "4q" else 0.5, seed)
        pk = pack(chip, layout)
        used = [q for p in pk.placements for q in p]
        assert len(used) == len(set(used))  # vertex-disjoint
        assert all(_is_valid(chip, layout, p) for p in pk.placements)
        assert pk.optimal and pk.count == _brute_force(chip, layout), (seed, pk.describe())


def test_aspen8_respects_dead_qubits_and_isa_gates() -> None:
    chip = load_chip("aspen-8")
    assert len(chip.qubits) == 30 and 10 not in chip.qubits and 31 not in chip.qubits
    assert chip.edge_gates(1, 2) == {"XY"} and chip.edge_gates(0, 7) == {"CZ"}
    assert chip.edge_gates(2, 15) == {"CZ", "XY"}
    assert not chip.has_edge(10, 11)  # qubit 10 is dead
    line6 = pack(chip, "line6")
    assert line6.count == 5 and line6.optimal  # the paper's five 6-qubit lines
    assert pack(chip, "factorized").count == 15 and pack(chip, "4q").count == 2
    lattice = pack(square_lattice(7, 12), "line6")
    assert lattice.count == 14 and lattice.utilisation == 1.0


def test_user_chip_files_and_errors(tmp_path) -> None:
    (tmp_path / "c.txt").write_text("# a triangle\n0 1 CZ\n1 2 XY\n0 2\n")
    chip = from_user(tmp_path / "c.txt")
    assert chip.edge_gates(1, 2) == {"XY"} and chip.edge_gates(0, 2) == {"CZ"}
    (tmp_path / "c.json").write_text('{"qubits": [0, 1, 2], "edges": [[0, 1, ["CZ", "XY"]], [1, 2]]}')
    assert from_user(tmp_path / "c.json").edge_gates(0, 1) == {"CZ", "XY"}
    (tmp_path / "bad.txt").write_text("0 1 CNOT\n")
    with pytest.raises(ConfigError, match="unknown two-qubit gates"):
        from_user(tmp_path / "bad.txt")
    with pytest.raises(ConfigError):
        load_chip("square:7by12")
    assert line(6).edges == [(i, i + 1) for i in range(5)]


def test_native_identities() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        u = rx(rng.uniform(-4, 4)) @ ry(rng.uniform(-4, 4)) @ rz(rng.uniform(-4, 4))
        phi, theta, lam = zyz(u)
        v = rz(phi) @ ry(theta) @ rz(lam)
        assert abs(abs(np.trace(v.conj().T @ u)) - 2) < 1e-9
        m = np.eye(2, dtype=complex)
        for g in native_1q(u, 0):
            m = {"RZ": rz, "RX": rx}[g.name](complex(g.params[0]).real) @ m
        assert abs(abs(np.trace(m.conj().T @ u)) - 2) < 1e-9
    # CZ from two XY(pi/2) (see qpu_gateway.native)
    from pyquil.simulation.matrices import XY as pyquil_xy

    xy = xy_matrix
    assert np.allclose(xy_matrix(0.7), pyquil_xy(0.7))
    i2 = np.eye(2)
    xb = np.kron(i2, _X)
    hh = np.kron(_H, _H)
    u = hh @ xb @ xy(math.pi / 2) @ xb @ xy(math.pi / 2) @ hh @ np.kron(rz(math.pi / 2), rz(math.pi / 2))
    cz = np.diag([1, 1, 1, -1])
    assert abs(abs(np.trace(cz.conj().T @ u)) - 4) < 1e-12


def _physical_wavefunction(program: Program, qubits: tuple[int, ...]) -> np.ndarray:
    m = {q: i for i, q in enumerate(qubits)}
    p = Program()
    for ins in program.instructions:
        if isinstance(ins, Gate):
            p += Gate(ins.name, ins.params, [Qubit(m[int(q.index)]) for q in ins.qubits])
    return wavefunction(p, len(qubits))


@pytest.mark.parametrize("chip_name", ["aspen-8", "square:3x4"])
def test_native_programs_equal_the_logical_circuits(chip_name: str) -> None:
    chip = load_chip(chip_name)
    rng = np.random.default_rng(7)
    for layout, k in (("line6", 6), ("4q", 4), ("factorized", 2)):
        for plc in pack(chip, layout).placements[:6]:
            for basis in (None, "X", "Y", "Z"):
                key, query = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
                orient = ["QK", "KK", "KQ", "QQ"][int(rng.integers(4))]
                if layout == "line6":
                    logical = pair_program_line6(key, query, "QK", basis)
                elif layout == "4q":
                    logical = pair_program_4q(key, query, orient, basis)
                else:
                    logical = state_program(key, None if basis is None else (basis, "X"))
                nat = compile_native(logical, plc, chip)
                check_native(nat.program, chip)
                a = wavefunction(logical, k)
                b = _physical_wavefunction(nat.program, plc)
                assert abs(abs(np.vdot(a, b)) - 1) < 1e-9, (layout, plc, basis)
                slot = Slot(0, plc, nat, 0)  # the sampled backend's own simulation agrees with pyquil's
                assert np.allclose(slot_probabilities(slot), slot_probabilities_pyquil(slot), atol=1e-12)
    if chip_name == "aspen-8":  # an XY-only edge is compiled with XY gates and no CZ on it
        plc = (14, 15, 2, 1, 16, 17)
        nat = compile_native(pair_program_line6([0.1, 0.2, 0.3], [0.4, 0.5, 0.6]), plc, chip)
        assert nat.two_qubit["XY"] > 0
        check_native(nat.program, chip)


@pytest.mark.parametrize("chip_name", ["aspen-8", "square:3x4"])
def test_compiling_a_template_without_pyquil_gives_the_same_native_gates(chip_name: str) -> None:
    """`compile_template` (what the density backend compiles) and `compile_native` of the template's
    pyquil program give the same native gates, angles to the bit, on every placement of every layout."""
    chip = load_chip(chip_name)
    rng = np.random.default_rng(11)
    for layout, roles in (("line6", ("key", "query")), ("4q", ("key", "query")), ("state", ("state",))):
        for plc in placements(chip, "factorized" if layout == "state" else layout):
            orient = ["QK", "KK", "KQ", "QQ"][int(rng.integers(4))]
            setting = ("X", "Y") if layout == "state" else str(rng.choice(["X", "Y", "Z"]))
            angles = {r: rng.uniform(-3, 3, 3) for r in roles}
            angles[roles[0]][int(rng.integers(3))] = 0.0  # a vanishing rotation drops its gate in both
            ops = template(layout, orient, setting)
            want = compile_native(program_from(ops, angles), plc, chip, measure=False).ops
            assert compile_template(gate_list(ops, angles, plc), chip) == want, (layout, plc)
            assert want


def test_check_native_rejects_foreign_gates_and_edges() -> None:
    from pyquil.gates import CNOT, CZ, RX, XY
    chip = load_chip("aspen-8")
    for bad in (Program(CNOT(0, 1)), Program(RX(0.3, 0)), Program(CZ(1, 2)), Program(XY(1.0, 0, 7)),
                Program(RX(math.pi / 2, 10))):
        with pytest.raises(ValueError):
            check_native(bad, chip)


# ----------------------------------------------------------------------------- service (in process)
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import msgpack  # noqa: E402
import torch  # noqa: E402

from common.quantum.analytic import pair_expectations  # noqa: E402
from common.wire import keys  # noqa: E402
from common.wire.messages import QpuJob, QpuReply  # noqa: E402
from common.wire.session import free_port, open_session  # noqa: E402
from qpu_gateway.backends import Noise, make_backend  # noqa: E402
from qpu_gateway.calibration import calibrate_readout  # noqa: E402
from qpu_gateway.core import Gateway, GatewayOptions  # noqa: E402
from qpu_gateway.jobs import exact_values  # noqa: E402
from qpu_gateway.service import GatewayServer  # noqa: E402


def _job(layout: str, orientation: str = "QK", heads: int = 2, nodes: int = 3, shots: int = 3000, seed: int = 0,
         job_id: str = "j", deadline_ms: float = 1e6) -> QpuJob:
    g = torch.Generator().manual_seed(seed)
    return QpuJob(job_id, layout, orientation, shots, deadline_ms, torch.rand(heads, nodes, 3, generator=g) * 6 - 3,
                  torch.rand(heads, nodes, 3, generator=g) * 6 - 3)


def _run(gw: Gateway, *jobs: QpuJob) -> list[QpuReply]:
    pend = [gw.submit(j) for j in jobs]
    gw.process_pending()
    return [p.reply for p in pend]


def test_exact_values_are_pair_expectations_per_query_and_key() -> None:
    job = _job("4q", "KQ", shots=0)
    v = exact_values(job)
    for h, i, j in itertools.product(range(2), range(3), range(3)):
        ref = pair_expectations(job.keys[h, j], job.queries[h, i], "KQ")
        assert torch.allclose(v[h, i, j], ref, atol=1e-12)
    (r,) = _run(Gateway(load_chip("aspen-8"), make_backend("exact")), job)
    assert r.ok and torch.allclose(r.values, v) and r.stats["calls"] == 0


@pytest.mark.parametrize("layout,orientation", [("line6", "QK"), ("4q", "QK"), ("4q", "KK"), ("factorized", "QK"),
                                                ("factorized", "QQ")])
def test_sampled_estimates_within_four_standard_errors(layout: str, orientation: str) -> None:
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", seed=3))
    job = _job(layout, orientation)
    (r,) = _run(gw, job)
    assert r.ok, r.error
    z = (r.values - exact_values(job)).abs() / r.stderr.clamp(min=1e-12)
    assert float(z.max()) < 4.5 and float(r.stderr.max()) < 0.05
    per_call = gw.packing(layout).count
    assert r.stats["calls"] == -(-r.stats["circuits"] // per_call)


def test_pyquil_backend_runs_native_programs_on_pyqvm() -> None:
    gw = Gateway(load_chip("aspen-8"), make_backend("pyquil", target="pyqvm"))
    job = _job("factorized", heads=1, nodes=1, shots=100)  # PyQVM re-runs the program per shot: keep it small
    (r,) = _run(gw, job)
    assert r.ok and r.backend == "pyquil (pyqvm)"
    z = (r.values - exact_values(job)).abs() / r.stderr.clamp(min=1e-12)
    assert float(z.max()) < 4.5


def test_readout_mitigation_reduces_the_error_of_a_noisy_backend() -> None:
    chip = load_chip("aspen-8")
    noisy = Noise(p01=0.04, p10=0.12)
    job = _job("4q", shots=20000, heads=2, nodes=3)
    errs = {}
    for mitigate in (False, True):
        backend = make_backend("sampled", Noise(noisy.p01, noisy.p10, symmetrize=mitigate), seed=5)
        corr = calibrate_readout(backend, chip, 20000) if mitigate else None
        if corr is not None:
            assert all(abs(e - 0.08) < 0.01 for e in corr.eps.values())
        (r,) = _run(Gateway(chip, backend, correction=corr), job)
        errs[mitigate] = float((r.values - exact_values(job)).abs().mean())
    assert errs[True] < 0.5 * errs[False], errs


def test_deadline_passed_gets_a_timeout_error() -> None:
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled"))
    p = gw.submit(_job("factorized", deadline_ms=1.0))
    time.sleep(0.01)
    gw.process_pending()
    assert not p.reply.ok and p.reply.error.startswith("timeout")


# ----------------------------------------------------------------------------- service over Zenoh
def _gateway(tmp_path, *args: str) -> tuple[subprocess.Popen[str], str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    p = subprocess.Popen([sys.executable, "-m", "qpu_gateway", "--run-id", "gw", "--listen", endpoint, *args],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return p, endpoint


def _wait_alive(s, timeout: float = 60) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if list(s.liveliness().get(keys.alive("gw", "gateway"), timeout=1.0)):
            return
        time.sleep(0.1)
    raise AssertionError("the gateway did not come up")


def _ask(s, payload: bytes, timeout: float = 60) -> QpuReply:
    for r in s.get(keys.qpu_jobs("gw"), payload=payload, timeout=timeout):
        if r.ok is not None:
            return QpuReply.decode(r.ok.payload.to_bytes())
    raise AssertionError("no reply")


def _stop(p: subprocess.Popen[str]) -> str:
    p.terminate()
    out, _ = p.communicate(timeout=60)
    return out


def test_four_concurrent_clients_are_answered_from_shared_calls(tmp_path) -> None:
    p, endpoint = _gateway(tmp_path, "--window-ms", "400", "--backend", "sampled")
    try:
        replies: dict[int, QpuReply] = {}
        jobs = {k: _job("factorized", heads=1, nodes=2, seed=k, job_id=f"c{k}") for k in range(4)}
        with open_session(connect=[endpoint]) as first:
            _wait_alive(first)
        barrier = threading.Barrier(4)

        def client(k: int) -> None:
            with open_session(connect=[endpoint]) as s:
                time.sleep(0.3)
                barrier.wait()
                replies[k] = _ask(s, jobs[k].encode())
        threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert len(replies) == 4
        for k, r in replies.items():
            assert r.ok and r.job_id == f"c{k}", r.error
            z = (r.values - exact_values(jobs[k])).abs() / r.stderr.clamp(min=1e-12)
            assert float(z.max()) < 4.5
        # 4 jobs x 16 circuits = 64 circuits on 15 edges: 5 shared calls instead of 4 x 2 = 8
        assert {r.stats["batch_jobs"] for r in replies.values()} == {4}
        assert {r.stats["batch_calls"] for r in replies.values()} == {5}
        assert all(r.stats["shared_calls"] >= 1 for r in replies.values())
    finally:
        _stop(p)


def test_busy_replies_when_the_queue_is_full(tmp_path) -> None:
    p, endpoint = _gateway(tmp_path, "--window-ms", "1500", "--max-queue", "2", "--max-batch", "2")
    try:
        with open_session(connect=[endpoint]) as s:
            _wait_alive(s)
            slow = [_job("line6", heads=2, nodes=3, shots=100, job_id=f"b{k}") for k in range(6)]  # ~1 s each
            handles = [s.get(keys.qpu_jobs("gw"), payload=j.encode(), timeout=60) for j in slow]
            replies = [QpuReply.decode(next(iter(h)).ok.payload.to_bytes()) for h in handles]
        busy = [r for r in replies if not r.ok and r.error.startswith("busy")]
        ok = [r for r in replies if r.ok]
        assert busy and ok and len(busy) + len(ok) == 6
    finally:
        _stop(p)


def test_fuzzed_jobs_get_errors_while_valid_jobs_are_served(tmp_path) -> None:
    p, endpoint = _gateway(tmp_path, "--window-ms", "1", "--backend", "exact")
    rng = random.Random(0)
    good = msgpack.unpackb(_job("4q", heads=1, nodes=2, shots=0).encode(), raw=False)
    mutations = [("layout", "5q"), ("orientation", "XX"), ("shots", -1), ("shots", 10**9), ("deadline_ms", 0),
                 ("deadline_ms", "soon"), ("job_id", ""), ("keys", {"dtype": "f64", "shape": [1, 2, 4],
                                                                   "data": b"\x00" * 64}),
                 ("queries", {"dtype": "f64", "shape": [1, 1, 3], "data": b"\x00" * 24}), ("schema", 7),
                 ("keys", None), ("type", "rollout")]
    try:
        with open_session(connect=[endpoint]) as s:
            _wait_alive(s)
            errors = served = 0
            for k in range(1000):
                if k % 50 == 0:
                    r = _ask(s, _job("4q", heads=1, nodes=2, shots=0, job_id=f"ok{k}").encode())
                    assert r.ok and r.job_id == f"ok{k}"
                    served += 1
                kind = k % 3
                if kind == 0:
                    payload = rng.randbytes(rng.randrange(0, 200))
                elif kind == 1:
                    f, v = mutations[k % len(mutations)]
                    payload = msgpack.packb({**good, f: v, "job_id": f"bad{k}"} if f != "job_id" else {**good, f: v},
                                            use_bin_type=True)
                else:
                    enc = _job("4q", heads=1, nodes=2, shots=0).encode()
                    payload = enc[: rng.randrange(0, len(enc))]
                r = _ask(s, payload)
                assert not r.ok and r.error.startswith("bad job"), r
                errors += 1
            assert errors == 1000 and served == 20
            stats = json.loads(next(iter(s.get(keys.qpu_stats("gw"), timeout=5))).ok.payload.to_bytes())
            assert stats["errors"] == 1000 and stats["answered"] == 20
    finally:
        out = _stop(p)
    assert "Traceback" not in out


# ----------------------------------------------------------------------------- hardware in the loop
def test_policy_through_the_gateway_matches_the_analytic_heads() -> None:
    """Exact backend: the gateway path gives the analytic compatibilities, so the same routes."""
    from common.model.policy import AttentionModel
    from common.quantum.remote import GatewayClient, JobOptions, attach_gateway
    from common.vrp import generate
    from tests.helpers import small_config

    cfg = small_config("paper")
    policy = AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 3, 11)
    with torch.no_grad():
        ref = policy.decode(inst, "greedy")
    port = free_port()
    gw = Gateway(load_chip("aspen-8"), make_backend("exact"), GatewayOptions(window_ms=5.0))
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as gs, \
            open_session(connect=[f"tcp/127.0.0.1:{port}"]) as cs:
        t = threading.Thread(target=GatewayServer(gw).serve, args=(gs, "hil"), daemon=True)
        t.start()
        time.sleep(0.3)
        shown: list[tuple[int, int]] = []
        client = GatewayClient(cs, "hil", JobOptions("4q", cfg.model.orientation, 0),
                               on_progress=lambda done, total, s: shown.append((done, total)))
        assert attach_gateway(policy, client) == cfg.model.encoder_layers
        with torch.no_grad():
            out = policy.decode(inst, "greedy")
        gw.stop.set()
        t.join(10)
    assert torch.equal(out.actions, ref.actions) and torch.allclose(out.cost, ref.cost)
    assert len(client.history) == 3 * cfg.model.encoder_layers  # one job per instance and layer
    assert all(h["calls"] == 0 and h["backend"] == "exact" for h in client.history)
    # the batch in flight, as the actors show it in Rerun: each layer's batch of 3 jobs ends answered
    assert shown.count((3, 3)) == cfg.model.encoder_layers and all(0 <= d <= t == 3 for d, t in shown)


def test_hardware_episode_call_counts(tmp_path) -> None:
    """The paper's episode: 450 pair circuits; line6 needs 180 calls (paper: 270, with the vanishing
    Y setting skipped), factorized 24 calls (two rounds per call)."""
    import json

    from experiments.hardware_episode import main

    assert main(["--train-epochs", "1", "--runs-dir", str(tmp_path), "--shots", "200", "--json",
                 str(tmp_path / "ep.json")]) == 0
    fig = json.loads((tmp_path / "ep.json").read_text())
    line6, fact = fig["line6"], fig["factorized"]
    assert line6["pair_circuits"] == 450 and line6["settings"] == {"pair": 2}  # 3 layers x 6 heads x 5 x 5
    assert line6["circuit_runs"] == 900 and line6["calls"] == 180  # 2 settings; 5 placements per call
    assert line6["placements_per_call"] == 5 and line6["calls"] == line6["circuit_runs"] // 5
    assert fact["state_circuits"] == 180 and fact["circuit_runs"] == 720  # 4 settings per state
    assert fact["calls"] == 24 and fact["rounds"] == 2 and fact["placements_per_call"] == 15
    assert fact["calls"] == -(-fact["circuit_runs"] // (15 * 2))


def test_chip_study_repeats_each_configuration_and_recomputes_its_figures(tmp_path) -> None:
    """`qpu_study --chip-study --repeats 2`: every configuration twice (sampling seeds 0 and 1),
    one row each; the exact cost is the exact heads' decode of the same instances, the calls are the
    episode's per instance, and a noiseless run at 500 shots keeps most routes."""
    import csv

    import torch

    from common.config import load_config
    from common.vrp import generate
    from experiments.qpu_study import main

    out = tmp_path / "study"
    assert main(["--chip-study", "--instances", "2", "--repeats", "2", "--train-epochs", "1",
                 "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "chip_study.csv").open()))
    assert len(rows) == 2 * 10 and [int(r["repeat"]) for r in rows[:4]] == [0, 1, 0, 1]
    configs = {(r["layout"], r["noise"], r["mitigated"], r["objective"]) for r in rows}
    assert len(configs) == 10
    from experiments.hardware_episode import get_policy

    class A:
        checkpoint, train_epochs = None, 1

    policy, _ = get_policy(A(), tmp_path / "again")  # the same seed and budget: the same model
    policy.eval()
    inst = generate(load_config("paper", overrides=["problem.num_customers=4"]).problem, 2, 777)
    with torch.no_grad():
        exact = float(policy.decode(inst, "greedy").cost.mean())
    for r in rows:
        assert abs(float(r["exact_cost"]) - exact) < 1e-6
        assert int(r["calls"]) == 2 * (180 if r["layout"] == "line6" else 24)  # the episode's calls per instance
        assert 0.0 <= float(r["same_route"]) <= float(r["same_cost"]) <= 1.0  # an equal route has an equal cost
        if r["noise"] == "none":
            assert float(r["same_route"]) >= 0.5
    with pytest.raises(Exception, match="--repeats"):
        main(["--chip-study", "--repeats", "0", "--out", str(tmp_path / "bad")])


def test_a_stopping_client_abandons_its_batch_in_flight() -> None:
    """An actor stopped while the gateway holds its jobs ends its batch at once with
    GatewayCancelled, not after the job timeout (nor, as before, a SIGKILL from its supervisor)."""
    from common.quantum.remote import GatewayCancelled, GatewayClient, JobOptions

    port = free_port()
    held: list[object] = []  # the gateway that never answers: queries kept open, unanswered
    got = threading.Event()
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as gs, \
            open_session(connect=[f"tcp/127.0.0.1:{port}"]) as cs:
        q = gs.declare_queryable(keys.qpu_jobs("slow"), lambda query: (held.append(query), got.set()))
        time.sleep(0.3)
        cancel = threading.Event()
        client = GatewayClient(cs, "slow", JobOptions("4q", "QK", 100, timeout_s=30.0), cancel=cancel)
        threading.Thread(target=lambda: got.wait(60) and cancel.set(), daemon=True).start()
        job = _job("4q", heads=1, nodes=2)
        with pytest.raises(GatewayCancelled, match="stopping"):
            client.evaluate(job.keys, job.queries)
        assert got.is_set() and len(held) == 1  # the job reached the gateway, and was still unanswered
        held.clear()
        q.undeclare()


# A gateway process that takes jobs and never answers them (their queries held open), then is killed
HANGING_GATEWAY = r"""
import sys, time
from common.wire import keys
from common.wire.session import open_session
held = []
with open_session(connect=[sys.argv[1]], mode="client") as s:
    token = s.liveliness().declare_token(keys.alive("restart", "gateway", "0"))
    q = s.declare_queryable(keys.qpu_jobs("restart"), lambda query: held.append(query))
    print("ready", flush=True)
    while True:
        time.sleep(0.1)
"""


def test_a_client_resends_its_jobs_when_their_gateway_is_killed_and_another_answers(tmp_path) -> None:
    """kill -9 of a gateway holding a job, behind a relay and a router as in a fleet: the client
    sends the job again and the gateway started after it answers. (In the hour's chaos soak of
    2026-12-23 one actor's job went unanswered for its whole 120 s after the gateway's kill, and
    the actor exited and was restarted; not reproduced here, where the killed gateway's queries end
    at once. The client now also gives up on the jobs sent before a gateway's token goes away,
    tests/learner/test_intake.py.)"""
    from common.quantum.remote import GatewayClient, JobOptions
    from qpu_gateway.service import GatewayServer
    from supervision.link_faults import FaultyLink
    from tests.helpers import ROOT

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    # through a router, as a fleet runs, the gateway through a relay as in benchmarks/chaos.py
    with open_session(listen=[ep], mode="router"), open_session(connect=[ep], mode="client") as cs:
        relay = FaultyLink(port).start()
        hanging = subprocess.Popen([sys.executable, "-c", HANGING_GATEWAY, relay.endpoint], stdout=subprocess.PIPE,
                                   text=True, cwd=ROOT)
        try:
            assert hanging.stdout is not None and hanging.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            client = GatewayClient(cs, "restart", JobOptions("4q", "QK", 0, timeout_s=600.0, retries=600))
            job = _job("4q", heads=1, nodes=2)
            result: list[object] = []
            worker = threading.Thread(target=lambda: result.append(client.evaluate(job.keys, job.queries)),
                                      daemon=True)
            worker.start()
            time.sleep(1.0)  # the job reaches the hanging gateway, which holds it
            assert not result
            hanging.kill()
            hanging.wait(30)
            gw = Gateway(load_chip("aspen-8"), make_backend("exact"), GatewayOptions(window_ms=5.0))
            with open_session(connect=[ep], mode="client") as gs:
                serving = threading.Thread(target=GatewayServer(gw).serve, args=(gs, "restart"), daemon=True)
                serving.start()
                worker.join(120)  # a hang detector: without the resend the job waits its 600 s
                gw.stop.set()
                serving.join(10)
        finally:
            hanging.kill()
            hanging.wait(30)
            relay.close()
    assert result and client.gateways_gone >= 1 and client.retried >= 1
    values = result[0][0]  # type: ignore[index]
    want = pair_expectations(job.keys[:, None, :, :], job.queries[:, :, None, :], "QK")
    assert torch.allclose(values.double(), want.double(), atol=1e-6)
