"""Encoder multi-head attention with pluggable compatibility heads.

A head type maps node embeddings h [B, N, d] to per-head query/key factors (q [B, M, N, F],
k [B, M, N, F], scale) whose product ``scale * q @ k^T`` is the compatibility u[b, m, i, j] of
query node i with key node j. The classical head's factors are the projected queries and keys;
the quantum head's are the Pauli features of its key/query states (common.quantum.analytic).
Masking, softmax, values and the output projection are shared, so any mix of head types sits
in one layer.

Distance-aware attention (ModelConfig.distance_bias, issue 41): each score gets an additive bias
-alpha_m * g(d_ij) from the distance of nodes i and j (`distance_terms`: g = log(N) d for ICAM's
form, d, or log(d + 0.01)), alpha learned per head and layer (initialised to 1), for classical and
quantum heads alike (the quantum heads' expectation values are left as they are: the bias is
added to the score they give). Off (`none`), no parameter is added: the state_dict and the
scores are Kool's.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.config import ModelConfig
from common.quantum.analytic import compatibility_factors


class ClassicalCompat(nn.Module):
    """Dot-product heads: u_ij = q_i . k_j / sqrt(d_k)."""

    def __init__(self, embed_dim: int, num_heads: int, key_dim: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.key_dim = key_dim
        self.proj = nn.Linear(embed_dim, 2 * num_heads * key_dim, bias=False)

    def factors(self, h: Tensor) -> tuple[Tensor, Tensor, float]:
        b, n, _ = h.shape
        q, k = self.proj(h).view(b, n, 2, self.num_heads, self.key_dim).permute(2, 0, 3, 1, 4)
        return q, k, 1.0 / math.sqrt(self.key_dim)


class QuantumCompat(nn.Module):
    """4-qubit circuit heads: u_ij = w1 <S1.S3> + w2 <S2.S4> for key j, query i (docs/design.md, Conventions)."""

    def __init__(self, embed_dim: int, num_heads: int, orientation: str = "QK", weights: str = "learned") -> None:
        super().__init__()
        self.num_heads = num_heads
        self.orientation = orientation
        # Key angles (t1, t2, a) and query angles (p1, p2, b) per head: linear, no bias.
        self.angles = nn.Linear(embed_dim, num_heads * 6, bias=False)
        nn.init.normal_(self.angles.weight, std=1.5 / math.sqrt(embed_dim))
        # Per-head observable weights, large enough that the softmax is not flat at start
        # (each <S.S> lies in [-3/4, 1/4]); random signs.
        sign = torch.where(torch.rand(num_heads, 2) < 0.5, -1.0, 1.0)
        self.obs_weights = nn.Parameter(sign * (3.0 + 3.0 * torch.rand(num_heads, 2)))
        if weights == "fixed":  # the ablation: equal, constant weights (the same state_dict keys)
            self.obs_weights = nn.Parameter(torch.full((num_heads, 2), 4.5), requires_grad=False)
        # Hardware-in-the-loop: a callable mapping a batch's key / query angles [B, M, N, 3] to
        # expectation values [B, M, N(query), N(key), 2] (e.g. through the QPU gateway). None:
        # the exact analytic path.
        self.expectations: Callable[[Tensor, Tensor], Tensor] | None = None

    def head_angles(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """Key and query angles [B, M, N, 3]."""
        b, n, _ = h.shape
        a = self.angles(h).view(b, n, self.num_heads, 2, 3).permute(3, 0, 2, 1, 4)
        return a[0], a[1]

    def factors(self, h: Tensor) -> tuple[Tensor, Tensor, float]:
        key, query = self.head_angles(h)
        q, k = compatibility_factors(key, query, self.obs_weights[None], self.orientation)
        return q, k, 1.0

    def external_compatibility(self, h: Tensor) -> Tensor:
        """u [B, M, N, N] = w1 e1 + w2 e2 from `self.expectations` (hardware-in-the-loop)."""
        assert self.expectations is not None
        key, query = self.head_angles(h)
        e = self.expectations(key, query).to(h.dtype)
        return (e * self.obs_weights[None, :, None, None, :]).sum(-1)


LOG_EPS = 0.01  # the `log` bias: log(d + LOG_EPS), finite on the diagonal


def distance_terms(kind: str, locs: Tensor) -> Tensor | None:
    """g(d) [B, N, N] for the pairwise distances of `locs` [B, N, 2] (the bias is -alpha * g);
    None for `none`."""
    if kind == "none":
        return None
    x = locs.float() if locs.dtype in (torch.bfloat16, torch.float16) else locs
    d = torch.cdist(x, x)
    if kind == "icam":
        return d * math.log(locs.shape[1])
    if kind == "linear":
        return d
    if kind == "log":
        return torch.log(d + LOG_EPS)
    raise ValueError(f"unknown distance bias {kind!r}")


def _at_least_fp32(t: Tensor) -> Tensor:
    return t.float() if t.dtype in (torch.bfloat16, torch.float16) else t


def _quantum_attention(head: QuantumCompat, h: Tensor, vm: Tensor, bias: Tensor | None = None) -> Tensor:
    """Softmax attention of the quantum heads, always in fp32 (no autocast): the angles and the
    Pauli features are trigonometric, and bf16's 8 mantissa bits would blur them. `bias`
    [B, M, N, N]: added to the scores."""
    with torch.autocast(h.device.type, enabled=False):
        h, vm = _at_least_fp32(h), _at_least_fp32(vm)
        if head.expectations is not None:
            u = head.external_compatibility(h)
            return torch.softmax(u if bias is None else u + bias, -1) @ vm
        q, k, scale = head.factors(h)
        return F.scaled_dot_product_attention(q, k, vm, None if bias is None else bias.to(q.dtype), scale=scale)


class MultiHeadAttention(nn.Module):
    """MHA over all nodes with `num_classical` dot-product and `num_quantum` circuit heads."""

    def __init__(self, embed_dim: int, num_classical: int, num_quantum: int, orientation: str = "QK",
                 quantum_weights: str = "learned", distance_bias: str = "none") -> None:
        super().__init__()
        m = num_classical + num_quantum
        self.value_dim = embed_dim // m
        self.heads = nn.ModuleList()
        if num_classical:
            self.heads.append(ClassicalCompat(embed_dim, num_classical, embed_dim // m))
        if num_quantum:
            self.heads.append(QuantumCompat(embed_dim, num_quantum, orientation, quantum_weights))
        self.num_heads = m
        self.values = nn.Linear(embed_dim, m * self.value_dim, bias=False)
        self.out = nn.Linear(m * self.value_dim, embed_dim, bias=False)
        self.distance_bias = distance_bias
        if distance_bias != "none":
            self.dist_alpha = nn.Parameter(torch.ones(m))  # per head, in `compatibility`'s order

    def bias(self, g: Tensor | None) -> Tensor | None:
        """The scores' distance bias [B, M, N, N] = -alpha_m * g (g [B, N, N]: `distance_terms`)."""
        if g is None or self.distance_bias == "none":
            return None
        return -self.dist_alpha[None, :, None, None] * g[:, None]

    def _values(self, h: Tensor) -> Tensor:
        b, n, _ = h.shape
        return self.values(h).view(b, n, self.num_heads, self.value_dim).transpose(1, 2)

    def head_modules(self) -> list[ClassicalCompat | QuantumCompat]:
        return [h for h in self.heads if isinstance(h, ClassicalCompat | QuantumCompat)]

    def head_kinds(self) -> list[str]:
        """"classical" or "quantum" for every head, in the order of `compatibility`."""
        return [("quantum" if isinstance(hd, QuantumCompat) else "classical")
                for hd in self.head_modules() for _ in range(hd.num_heads)]

    def forward(self, h: Tensor, g: Tensor | None = None) -> Tensor:
        """`g` [B, N, N]: the distance terms of the bias (None: no bias)."""
        v = self._values(h)
        bias = self.bias(g)
        outs, start = [], 0
        for head in self.head_modules():
            vm = v[:, start:start + head.num_heads]
            hb = None if bias is None else bias[:, start:start + head.num_heads]
            if isinstance(head, QuantumCompat):
                outs.append(_quantum_attention(head, h, vm, hb))
            else:
                q, k, scale = head.factors(h)
                if q.dtype == torch.bfloat16 and q.device.type == "cpu":
                    # bf16 autocast: torch's CPU bf16 attention kernel is ~10x slower than fp32's in
                    # the backward pass (torch 2.13, measured), so this head attends in fp32
                    with torch.autocast("cpu", enabled=False):
                        outs.append(F.scaled_dot_product_attention(q.float(), k.float(), vm.float(),
                                                                   None if hb is None else hb.float(), scale=scale))
                else:
                    outs.append(F.scaled_dot_product_attention(q, k, vm, None if hb is None else hb.to(q.dtype),
                                                               scale=scale))
            start += head.num_heads
        o = torch.cat([x.to(v.dtype) for x in outs], 1) if len(outs) > 1 else outs[0].to(v.dtype)
        b, _, n, _ = o.shape
        return self.out(o.transpose(1, 2).reshape(b, n, -1))

    def compatibility(self, h: Tensor, g: Tensor | None = None) -> Tensor:
        """[B, M, N, N] scores of every head (classical heads first), the distance bias included
        (`g`), for inspection."""
        mats = []
        for head in self.head_modules():
            q, k, scale = head.factors(h)
            mats.append(scale * q @ k.transpose(-1, -2))
        u = torch.cat(mats, 1)
        bias = self.bias(g)
        return u if bias is None else u + bias


class Normalization(nn.Module):
    def __init__(self, embed_dim: int, kind: str) -> None:
        super().__init__()
        self.kind = kind
        if kind == "batch":
            self.norm: nn.Module = nn.BatchNorm1d(embed_dim, affine=True)
        elif kind == "instance":
            self.norm = nn.InstanceNorm1d(embed_dim, affine=True)
        elif kind == "layer":
            self.norm = nn.LayerNorm(embed_dim)
        else:
            raise ValueError(f"unknown normalization {kind!r}")

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "batch":
            return self.norm(x.reshape(-1, x.shape[-1])).view(x.shape)
        if self.kind == "instance":
            return self.norm(x.transpose(1, 2)).transpose(1, 2)
        return self.norm(x)


class EncoderLayer(nn.Module):
    """h <- norm(h + MHA(h)); h <- norm(h + FF(h)), FF = Linear, ReLU, dropout, Linear."""

    def __init__(self, m: ModelConfig) -> None:
        """One layer of the model `m` describes (embed_dim, its classical and quantum heads, ff_hidden,
        ff_dropout, normalization, the quantum heads' orientation and weights)."""
        super().__init__()
        d = m.embed_dim
        self.mha = MultiHeadAttention(d, m.classical_heads, m.quantum_heads, m.orientation, m.quantum_weights,
                                      m.distance_bias)
        self.norm1 = Normalization(d, m.normalization)
        self.ff = nn.Sequential(nn.Linear(d, m.ff_hidden), nn.ReLU(), nn.Linear(m.ff_hidden, d))
        self.ff_dropout = m.ff_dropout  # applied between ReLU and the second Linear (keeps the ff.* keys)
        self.norm2 = Normalization(d, m.normalization)

    def forward(self, h: Tensor, g: Tensor | None = None) -> Tensor:
        h = self.norm1(h + self.mha(h, g))
        ff = self.ff[1](self.ff[0](h))
        if self.ff_dropout > 0:
            ff = F.dropout(ff, self.ff_dropout, self.training)
        return self.norm2(h + self.ff[2](ff))
