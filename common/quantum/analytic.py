"""Exact, differentiable quantum attention heads by factorisation.

Circuit per (key i, query j) pair (docs/design.md, Conventions): qubits 1,2 hold
``|K> = exp(-i a Z1 X2) Ry1(t1) Ry2(t2)|00>``, qubits 3,4 hold
``|Q> = exp(-i b Z3 X4) Ry3(p1) Ry4(p2)|00>``, then a layer of two commuting CNOTs
(orientation QK: 4->1 and 2->3), then ``e1 = <S1.S3>``, ``e2 = <S2.S4>``.

Derivation (computed in `common.quantum.paulis`, not typed in):
1. The CNOT layer U is Clifford: ``U^dag (S_a.S_b) U = sum_t c_t P_t^K (x) P_t^Q`` with two-qubit
   Pauli strings on the key and on the query qubits.
2. The input is a product state, so ``<P^K (x) P^Q> = <K|P^K|K> <Q|P^Q|Q>``.
3. ``<K|P|K>``: before the entangler the state is a product of two real single-qubit states with
   Bloch vectors (sin t, 0, cos t); the entangler G = Z(x)X maps P to P when they commute and to
   ``cos(2a) P + sin(2a) (-i P G)`` when they anticommute.
Hence ``e_k(i, j) = f(key_i)^T C_k f(query_j)`` with 16 Pauli features per state: a head's whole
compatibility matrix ``u = w1 e1 + w2 e2`` is one matrix product of per-node features, exact,
the cost class of a dot-product head.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import torch
from torch import Tensor

from common.quantum.paulis import ORIENTATIONS, entangler_rules, observable_terms

_RULES = entangler_rules()
_Q_INDEX = torch.tensor([q if q >= 0 else p for p, q, _ in _RULES])
_Q_SIGN = torch.tensor([s for _, _, s in _RULES], dtype=torch.float64)
_COMMUTES = torch.tensor([q < 0 for _, q, _ in _RULES])


@cache
def coupling_matrices(orientation: str = "QK") -> np.ndarray:
    """[2, 16, 16] C with ``e_k = f_K^T C_k f_Q`` (rows: key Pauli, columns: query Pauli)."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {sorted(ORIENTATIONS)}, got {orientation!r}")
    c = np.zeros((2, 16, 16))
    for k, terms in enumerate(observable_terms(orientation)):
        for coef, a, b in terms:
            c[k, a, b] += coef
    return c


@cache
def feature_support(orientation: str = "QK") -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Key and query Pauli features that any observable uses (the rest are never needed)."""
    c = np.abs(coupling_matrices(orientation)).sum(0)
    return tuple(np.nonzero(c.sum(1))[0].tolist()), tuple(np.nonzero(c.sum(0))[0].tolist())


def state_features(angles: Tensor) -> Tensor:
    """[..., 3] angles (t1, t2, a) -> [..., 16] two-qubit Pauli expectations <P> of the state.

    Index 4 * p1 + p2 with p in (I, X, Y, Z) = (0, 1, 2, 3); feature 0 (<II>) is 1.
    """
    t1, t2, a = angles.unbind(-1)
    one = torch.ones_like(t1)
    zero = torch.zeros_like(t1)
    r1 = torch.stack([one, torch.sin(t1), zero, torch.cos(t1)], -1)
    r2 = torch.stack([one, torch.sin(t2), zero, torch.cos(t2)], -1)
    prod = (r1[..., :, None] * r2[..., None, :]).flatten(-2)
    c2 = torch.cos(2 * a)[..., None]
    s2 = torch.sin(2 * a)[..., None]
    commutes = _COMMUTES.to(angles.device)
    sign = _Q_SIGN.to(device=angles.device, dtype=angles.dtype)
    rotated = prod * torch.where(commutes, torch.ones_like(c2), c2)
    return rotated + s2 * sign * prod[..., _Q_INDEX.to(angles.device)]


def pair_expectations(key_angles: Tensor, query_angles: Tensor, orientation: str = "QK") -> Tensor:
    """(<S1.S3>, <S2.S4>) of the pair circuit: key (t1, t2, a), query (p1, p2, b) -> [..., 2].

    Broadcasts over leading dimensions; exact and differentiable.
    """
    c = torch.as_tensor(coupling_matrices(orientation), dtype=key_angles.dtype, device=key_angles.device)
    fk = state_features(key_angles)
    fq = state_features(query_angles)
    fk, fq = torch.broadcast_tensors(fk, fq)
    return torch.einsum("...a,kab,...b->...k", fk, c, fq)


def compatibility_factors(
    key_angles: Tensor, query_angles: Tensor, weights: Tensor, orientation: str = "QK"
) -> tuple[Tensor, Tensor]:
    """Per-node factors of a head's compatibility matrix.

    key_angles, query_angles: [..., N, 3]; weights: [..., 2] (w1, w2), broadcast to the leading dims.
    Returns (q [..., N, F], k [..., N, F]) with ``u = q @ k^T``, u[..., i, j] = w1 e1(key j, query i)
    + w2 e2(key j, query i): rows are queries, columns keys, as in dot-product attention.
    """
    ks, qs = feature_support(orientation)
    c = torch.as_tensor(coupling_matrices(orientation), dtype=key_angles.dtype, device=key_angles.device)
    c = c[:, list(ks)][:, :, list(qs)]  # [2, Fk, Fq]
    cw = torch.einsum("...k,kab->...ab", weights, c)  # [..., Fk, Fq]
    fk = state_features(key_angles)[..., list(ks)]
    fq = state_features(query_angles)[..., list(qs)]
    k = fk @ cw  # [..., N, Fq]
    return fq, k


def compatibility_matrix(key_angles: Tensor, query_angles: Tensor, weights: Tensor, orientation: str = "QK"
                         ) -> Tensor:
    """[..., N(query), N(key)] compatibility through the factorisation."""
    q, k = compatibility_factors(key_angles, query_angles, weights, orientation)
    return q @ k.transpose(-1, -2)
