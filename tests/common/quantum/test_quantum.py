"""Quantum heads: analytic = statevector = pyquil circuits; line6 exact only for QK; training works."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.model.attention import QuantumCompat
from common.quantum.analytic import compatibility_matrix, pair_expectations
from common.quantum.circuits import factorized_settings, run_pair
from common.quantum.statevector import reference_line6_expectations, reference_pair_expectations
from tests.learning import CONTROL, check, learn

ORIENTATIONS = ["QK", "KK", "KQ", "QQ"]


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_pair_expectations_equal_statevector(orientation: str) -> None:
    """2,000 random angle sets per orientation, float64, to 1e-10."""
    rng = np.random.default_rng(42)
    key = rng.uniform(-2 * np.pi, 2 * np.pi, (2000, 3))
    query = rng.uniform(-2 * np.pi, 2 * np.pi, (2000, 3))
    got = pair_expectations(torch.tensor(key), torch.tensor(query), orientation).numpy()
    ref = np.array([reference_pair_expectations(k, q, orientation) for k, q in zip(key, query)])
    assert np.abs(got - ref).max() < 1e-10
    assert ref.min() >= -0.75 - 1e-12 and ref.max() <= 0.25 + 1e-12  # spin-spin bounds


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_pair_expectations_gradcheck_and_broadcast(orientation: str) -> None:
    g = torch.Generator().manual_seed(0)
    key = torch.randn(3, 1, 3, dtype=torch.float64, generator=g, requires_grad=True)
    query = torch.randn(1, 4, 3, dtype=torch.float64, generator=g, requires_grad=True)
    assert pair_expectations(key, query, orientation).shape == (3, 4, 2)
    assert torch.autograd.gradcheck(lambda k, q: pair_expectations(k, q, orientation), (key, query))


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_factorised_matrix_equals_pair_loop(orientation: str) -> None:
    g = torch.Generator().manual_seed(1)
    n = 7
    key = torch.randn(2, n, 3, dtype=torch.float64, generator=g)
    query = torch.randn(2, n, 3, dtype=torch.float64, generator=g)
    w = torch.randn(2, 2, dtype=torch.float64, generator=g)
    u = compatibility_matrix(key, query, w, orientation)
    for b in range(2):
        for i in range(n):
            for j in range(n):
                e = pair_expectations(key[b, j], query[b, i], orientation)
                assert abs(float(u[b, i, j] - (w[b] * e).sum())) < 1e-12


def test_quantum_head_module_matches_pair_expectations() -> None:
    torch.manual_seed(0)
    head = QuantumCompat(16, 3).double()
    h = torch.randn(2, 5, 16, dtype=torch.float64)
    q, k, scale = head.factors(h)
    u = scale * q @ k.transpose(-1, -2)
    key, query = head.head_angles(h)
    e = pair_expectations(key[:, :, None, :, :], query[:, :, :, None, :])  # [B, M, i(query), j(key), 2]
    ref = (e * head.obs_weights[None, :, None, None, :]).sum(-1)
    assert torch.allclose(u, ref, atol=1e-12)


def test_line6_exact_for_qk_only() -> None:
    """The paper's SWAP-free layout reproduces the 4-qubit circuit only for the QK orientation."""
    rng = np.random.default_rng(3)
    errs = {o: 0.0 for o in ORIENTATIONS}
    for _ in range(300):
        k, q = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-np.pi, np.pi, 3)
        for o in ORIENTATIONS:
            d = np.subtract(reference_line6_expectations(k, q, o), reference_pair_expectations(k, q, o))
            errs[o] = max(errs[o], float(np.abs(d).max()))
    assert errs["QK"] < 1e-12
    for o in ("KK", "KQ", "QQ"):
        assert errs[o] > 0.01, (o, errs[o])  # measured 2026-12-13: KK 0.044, KQ 0.18, QQ 0.042 (max abs)


@pytest.mark.parametrize("layout", ["4q", "line6", "factorized"])
def test_pyquil_programs_exact_from_wavefunction(layout: str) -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        k, q = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-np.pi, np.pi, 3)
        e, se = run_pair(k, q, layout, "QK")
        assert np.abs(e - reference_pair_expectations(k, q, "QK")).max() < 1e-10 and not se.any()
    for o in ("KK", "KQ", "QQ"):
        if layout != "line6":
            e, _ = run_pair(k, q, layout, o)
            assert np.abs(e - reference_pair_expectations(k, q, o)).max() < 1e-10


@pytest.mark.parametrize("layout", ["4q", "line6", "factorized"])
def test_pyquil_sampled_within_four_standard_errors(layout: str) -> None:
    rng = np.random.default_rng(11)
    z = []
    for _ in range(8):
        k, q = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-np.pi, np.pi, 3)
        ref = np.array(reference_pair_expectations(k, q, "QK"))
        e, se = run_pair(k, q, layout, "QK", shots=4000, rng=rng)
        assert (se > 0).all()
        z.extend(((e - ref) / se).tolist())
    assert np.abs(z).max() < 4.0, z


def test_factorized_layout_is_linear_in_nodes() -> None:
    """n nodes: the gateway expands a factorized job into n key + n query state circuits per
    setting (4 each for QK), against settings x n^2 pair circuits for 4q and line6; the counts the
    budget uses equal the circuits actually built."""
    import torch

    from common.wire.messages import QpuJob
    from qpu_gateway.jobs import active_bases, circuit_count, expand

    st = factorized_settings("QK")
    assert len(st["key"]) == len(st["query"]) == 4
    ang = torch.rand(1, 5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    built = {}
    for layout in ("factorized", "4q", "line6"):
        job = QpuJob("j", layout, "QK", 100, 1000.0, ang, ang.flip(1))
        tasks = expand(0, job)
        assert len(tasks) == circuit_count(job)
        built[layout] = len(tasks)
    n = 5
    assert built["factorized"] == 40 == n * 4 + n * 4  # linear in n
    assert built["4q"] == n * n * len(active_bases("4q", "QK")) and built["line6"] == n * n * 2
    assert built["factorized"] < built["line6"] < 3 * n * n


@pytest.mark.parametrize("update", ["reinforce", CONTROL])
def test_quantum_policy_learns(tmp_path: Path, update: str) -> None:
    """The paper's model with quantum heads (shrunk: d 64, 2 layers x 4 quantum heads, 2 epochs x 40
    x 128, SDVRP with Kool's demands) learns: its greedy validation cost ends below the case's bound,
    and the same run with the advantages negated (tests/learning.py, CONTROL) stays above it. The
    bound lies between the spreads over seeds of the trained runs and of runs with the advantages
    shuffled (docs/testing.md), not just above one CPU's trajectory."""
    check(learn("quantum", tmp_path / "run", update), "quantum", update)
