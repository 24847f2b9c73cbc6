"""Messages between roles: msgpack maps with a schema version, tensors as raw little-endian bytes.

Never pickle. Every decoder checks types, shapes, integer ranges (0..2^63-1), ids
(`keys.valid_chunk`) and the finiteness of every float, and raises :class:`WireError` (one line
naming the problem) on anything malformed, so a garbled payload is logged and dropped by the
receiver instead of crashing it. Decoding is structural only: what a well-formed message means is
checked at each role's intake (the learner's in learner/intake.py), and who sent it by the run
tag around the payload (common/wire/auth.py).

- :class:`WeightsMessage`: a policy's `state_dict` as safetensors bytes plus a header (kind
  `policy` or `baseline`, version, config hash, baseline version, whether actors must roll out the
  baseline, and the run's configuration so that an actor started by hand can adopt it).
- :class:`AckMessage`: the learner's acknowledgements `{actor:incarnation: last sequence number
  handled}` after each batch, which actors use for flow control.
- :class:`RolloutBatch`: the instances an actor sampled and their data seed, the routes, costs,
  baseline episodes' routes and costs, the actor's log-likelihoods, the policy and baseline versions, the actor id,
  its incarnation and a sequence number.
- :class:`QpuJob`: one layer's quantum-head angles for the QPU gateway, with layout, orientation,
  shots, a deadline and the asking client's id.
- :class:`QpuReply`: the gateway's answer to one job: values and standard errors, or an error.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import msgpack
import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor

from common.errors import QrouteError
from common.vrp.env import Instances
from common.wire.keys import valid_chunk
from common.wire.protocol import LAYOUTS, ORIENTATIONS

SCHEMA = 1
_DTYPES: dict[str, tuple[torch.dtype, np.dtype]] = {
    "f32": (torch.float32, np.dtype("<f4")), "f64": (torch.float64, np.dtype("<f8")),
    "i64": (torch.int64, np.dtype("<i8")), "i32": (torch.int32, np.dtype("<i4")),
    "i16": (torch.int16, np.dtype("<i2")), "u8": (torch.uint8, np.dtype("u1"))}
_BY_TORCH = {t: name for name, (t, _) in _DTYPES.items()}
MAX_ELEMENTS = 1 << 26
MAX_U63 = (1 << 63) - 1  # versions, sequence numbers, incarnations and seeds fit a signed 64-bit integer
MAX_ACKS = 4096


class WireError(QrouteError):
    """A message that cannot be decoded or fails its checks."""


# ---------------------------------------------------------------------------- tensors
def pack_tensor(t: Tensor) -> dict[str, Any]:
    t = t.detach().cpu().contiguous()
    if t.dtype not in _BY_TORCH:
        raise TypeError(f"no wire dtype for {t.dtype}")
    name = _BY_TORCH[t.dtype]
    return {"dtype": name, "shape": list(t.shape), "data": t.numpy().astype(_DTYPES[name][1], copy=False).tobytes()}


def unpack_tensor(obj: Any, what: str) -> Tensor:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise WireError(f"{what}: not a tensor record")
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if name not in _DTYPES:
        raise WireError(f"{what}: unknown dtype {name!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 6:
        raise WireError(f"{what}: bad shape {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"{what}: data is not bytes")
    count = math.prod(shape)
    if count > MAX_ELEMENTS:
        raise WireError(f"{what}: {count} elements is too many")
    np_dtype = _DTYPES[name][1]
    if len(data) != count * np_dtype.itemsize:
        raise WireError(f"{what}: {len(data)} bytes for shape {shape} of {name}")
    arr = np.frombuffer(data, dtype=np_dtype).reshape(shape)
    return torch.from_numpy(arr.copy())


def _unpack_map(payload: bytes, kind: str) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise WireError(f"{kind}: not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{kind}: not a map")
    if obj.get("schema") != SCHEMA:
        raise WireError(f"{kind}: schema {obj.get('schema')!r}, expected {SCHEMA}")
    if obj.get("type") != kind:
        raise WireError(f"expected a {kind} message, got {obj.get('type')!r}")
    return obj


def _field(obj: dict[str, Any], name: str, typ: type | tuple[type, ...], kind: str) -> Any:
    if name not in obj:
        raise WireError(f"{kind}: missing field {name!r}")
    value = obj[name]
    if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
        raise WireError(f"{kind}: field {name!r} has type {type(value).__name__}")
    return value


def _count(obj: dict[str, Any], name: str, kind: str, low: int = 0) -> int:
    """An integer field in [low, 2^63 - 1] (versions, sequence numbers, incarnations, seeds)."""
    value = _field(obj, name, int, kind)
    if not low <= value <= MAX_U63:
        raise WireError(f"{kind}: field {name!r} = {value} out of range {low}..2^63-1")
    return value


def _ident(obj: dict[str, Any], name: str, kind: str) -> str:
    value = _field(obj, name, str, kind)
    if not valid_chunk(value):
        raise WireError(f"{kind}: {name} {value[:40]!r} is not a valid id")
    return value


def _finite(t: Tensor) -> bool:
    return bool(torch.isfinite(t).all())


# ---------------------------------------------------------------------------- weights
@dataclass
class WeightsMessage:
    kind: str  # "policy" or "baseline"
    version: int
    config_hash: str
    baseline_version: int
    state: dict[str, Tensor]
    baseline_needed: bool = True
    config: dict[str, Any] | None = None  # the learner's run configuration (actors may adopt it)

    def encode(self) -> bytes:
        header = {"schema": SCHEMA, "type": "weights", "kind": self.kind, "version": self.version,
                  "config_hash": self.config_hash, "baseline_version": self.baseline_version,
                  "baseline_needed": self.baseline_needed,
                  "config": None if self.config is None else json.dumps(self.config),
                  "tensors": st_save({k: v.detach().cpu().contiguous() for k, v in self.state.items()})}
        return msgpack.packb(header, use_bin_type=True)

    @staticmethod
    def peek(payload: bytes) -> tuple[str, int]:
        """(kind, version) without loading the tensors."""
        m = WeightsMessage.decode(payload, load=False)
        return m.kind, m.version

    @classmethod
    def decode(cls, payload: bytes, load: bool = True) -> WeightsMessage:
        k = "weights"
        obj = _unpack_map(payload, k)
        kind = _field(obj, "kind", str, k)
        if kind not in ("policy", "baseline"):
            raise WireError(f"weights: kind {kind!r}")
        version = _count(obj, "version", k)
        bversion = _count(obj, "baseline_version", k)
        config = obj.get("config")
        if config is not None:
            try:
                config = json.loads(config)
            except (TypeError, ValueError):
                raise WireError("weights: config is not JSON") from None
            if not isinstance(config, dict):
                raise WireError("weights: config is not a map")
        blob = _field(obj, "tensors", bytes, k)
        state: dict[str, Tensor] = {}
        if load:
            try:
                state = st_load(blob)
            except Exception as exc:
                raise WireError(f"weights: bad safetensors payload ({type(exc).__name__})") from None
        return cls(kind, version, _field(obj, "config_hash", str, k), bversion, state,
                   bool(_field(obj, "baseline_needed", bool, k)), config)


@dataclass
class AckMessage:
    """The learner's acknowledgements: per actor source its highest sequence number trained on, at
    policy `version`; `final`: the learner has finished (or was stopped) and sends nothing more,
    so its actors stop (a learner that merely went out of reach sends no final word)."""

    version: int
    acks: dict[str, int]
    final: bool = False

    def encode(self) -> bytes:
        body: dict[str, Any] = {"schema": SCHEMA, "type": "acks", "version": self.version, "acks": self.acks}
        if self.final:
            body["final"] = True
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes) -> AckMessage:
        obj = _unpack_map(payload, "acks")
        acks = _field(obj, "acks", dict, "acks")
        if len(acks) > MAX_ACKS:
            raise WireError(f"acks: {len(acks)} entries, at most {MAX_ACKS}")
        if not all(isinstance(a, str) and len(a) <= 96 and isinstance(s, int) and not isinstance(s, bool)
                   and -1 <= s <= MAX_U63 for a, s in acks.items()):
            raise WireError("acks: must map actor keys to sequence numbers")
        final = obj.get("final", False)
        if not isinstance(final, bool):
            raise WireError("acks: final must be a boolean")
        return cls(_count(obj, "version", "acks"), acks, final)


# ---------------------------------------------------------------------------- rollouts
@dataclass
class RolloutBatch:
    actor: str
    incarnation: int
    seq: int
    policy_version: int
    baseline_version: int | None  # None: no baseline rollout in this batch
    inst: Instances
    actions: Tensor  # [B, T] long
    cost: Tensor  # [B]
    log_likelihood: Tensor  # [B] under the actor's policy version
    baseline_cost: Tensor | None  # [B] cost of the baseline policy's episodes, or None
    data_seed: int = -1
    baseline_actions: Tensor | None = None  # [B, T'] the baseline episodes' routes (with baseline_cost)

    @staticmethod
    def max_bytes(batch: int, nodes: int, loads_per_customer: int = 16) -> int:
        """An upper bound on the encoded size of a batch of `batch` instances of `nodes` nodes whose
        customers need at most `loads_per_customer` vehicle loads each (`max_steps`): the learner
        drops a larger payload before copying it."""
        steps = 2 * (nodes - 1) * (1 + loads_per_customer) + 2
        action = 2 if nodes < 32000 else 4
        per_instance = nodes * (8 + 4) + 4 * 5 + 2 * steps * action  # locs, demand; scalars; both routes
        return 4096 + batch * (per_instance + 64)  # the map's keys and tensor headers

    @property
    def source(self) -> tuple[str, int]:
        """The actor incarnation that produced the batch (sequence numbers count per source)."""
        return self.actor, self.incarnation

    @property
    def batch_size(self) -> int:
        return int(self.cost.shape[0])

    def to(self, device: torch.device | str) -> RolloutBatch:
        """The batch's tensors on `device` (decoded batches are on the CPU)."""
        def move(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(device)

        return replace(self, inst=self.inst.to(device), actions=self.actions.to(device), cost=self.cost.to(device),
                       log_likelihood=self.log_likelihood.to(device), baseline_cost=move(self.baseline_cost),
                       baseline_actions=move(self.baseline_actions))

    def encode(self) -> bytes:
        msg = {"schema": SCHEMA, "type": "rollout", "actor": self.actor, "incarnation": self.incarnation,
               "seq": self.seq, "policy_version": self.policy_version, "baseline_version": self.baseline_version,
               "data_seed": self.data_seed, "split": self.inst.split,
               "locs": pack_tensor(self.inst.locs.float()), "demand": pack_tensor(self.inst.demand.to(torch.int32)),
               "capacity": pack_tensor(self.inst.capacity.to(torch.int32)),
               "actions": pack_tensor(self.actions.to(torch.int16 if self.inst.num_nodes < 32000 else torch.int32)),
               "cost": pack_tensor(self.cost.float()), "log_likelihood": pack_tensor(self.log_likelihood.float()),
               "baseline_cost": None if self.baseline_cost is None else pack_tensor(self.baseline_cost.float()),
               "fixed_cost": None if self.inst.fixed_cost is None else pack_tensor(self.inst.fixed_cost.float())}
        if self.baseline_actions is not None:
            msg["baseline_actions"] = pack_tensor(self.baseline_actions.to(torch.int16 if self.inst.num_nodes < 32000
                                                                      else torch.int32))
        return msgpack.packb(msg, use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes) -> RolloutBatch:
        k = "rollout"
        obj = _unpack_map(payload, k)
        actor = _ident(obj, "actor", k)
        inc = _count(obj, "incarnation", k)
        seq = _count(obj, "seq", k)
        pv = _count(obj, "policy_version", k)
        bv = obj.get("baseline_version")
        if bv is not None:
            bv = _count(obj, "baseline_version", k)
        data_seed = _count(obj, "data_seed", k, low=-1)
        split = _field(obj, "split", bool, k)
        locs = unpack_tensor(obj.get("locs"), "rollout.locs").float()
        demand = unpack_tensor(obj.get("demand"), "rollout.demand").float()
        capacity = unpack_tensor(obj.get("capacity"), "rollout.capacity").float()
        actions = unpack_tensor(obj.get("actions"), "rollout.actions").long()
        cost = unpack_tensor(obj.get("cost"), "rollout.cost")
        ll = unpack_tensor(obj.get("log_likelihood"), "rollout.log_likelihood")
        bl = None if obj.get("baseline_cost") is None else unpack_tensor(obj["baseline_cost"], "rollout.baseline_cost")
        bla = obj.get("baseline_actions")
        bla = None if bla is None else unpack_tensor(bla, "rollout.baseline_actions").long()
        fixed = obj.get("fixed_cost")
        fixed = None if fixed is None else unpack_tensor(fixed, "rollout.fixed_cost").float()
        if locs.dim() != 3 or locs.shape[2] != 2 or locs.shape[0] == 0 or locs.shape[1] < 2:
            raise WireError(f"rollout: locs shape {list(locs.shape)}")
        b, n = locs.shape[:2]
        checks = [
            (demand.shape == (b, n), "demand shape"), (capacity.shape == (b,), "capacity shape"),
            (actions.dim() == 2 and actions.shape[0] == b, "actions shape"),
            (cost.shape == (b,) and ll.shape == (b,), "cost / log_likelihood shape"),
            (bl is None or bl.shape == (b,), "baseline_cost shape"),
            (fixed is None or (fixed.shape == (b,) and _finite(fixed) and bool((fixed >= 0).all())),
             "fixed_cost shape or value"),
            ((bl is None) == (bv is None), "baseline_cost without baseline_version or the reverse"),
            (_finite(locs) and _finite(demand) and _finite(capacity), "non-finite locs, demand or capacity"),
            (_finite(cost) and _finite(ll) and (bl is None or _finite(bl)),
             "non-finite cost, log_likelihood or baseline_cost"),
            (bool((demand >= 0).all()) and bool((demand[:, 0] == 0).all()), "negative demand or depot demand"),
            (bool((capacity > 0).all()), "non-positive capacity"),
            (actions.shape[1] >= 1, "empty routes"),
            (actions.numel() == 0 or (int(actions.min()) >= 0 and int(actions.max()) < n), "action out of range"),
            ((bla is None) == (bl is None), "baseline_cost without baseline_actions or the reverse"),
            (bla is None or (bla.dim() == 2 and bla.shape[0] == b and bla.shape[1] >= 1), "baseline_actions shape"),
            (bla is None or (int(bla.min()) >= 0 and int(bla.max()) < n), "baseline action out of range"),
            (bool((ll <= 1e-4).all()), "positive log-likelihood"),
        ]
        for ok, what in checks:
            if not ok:
                raise WireError(f"rollout: {what}")
        inst = Instances(locs, demand, capacity, split, fixed)
        return cls(actor, inc, seq, pv, bv, inst, actions, cost, ll, bl, data_seed, bla)


# ---------------------------------------------------------------------------- QPU gateway
MAX_QPU_HEADS, MAX_QPU_NODES, MAX_QPU_SHOTS = 64, 64, 1_000_000


@dataclass
class QpuJob:
    """One layer's quantum heads for one instance: key and query angles [H, n, 3] (theta1, theta2, alpha
    / phi1, phi2, beta). The reply's values[h, i, j] are (<S1.S3>, <S2.S4>) for query i and key j,
    i.e. `pair_expectations(keys[h, j], queries[h, i])`."""

    job_id: str
    layout: str
    orientation: str
    shots: int  # 0: exact values (the `exact` backend only)
    deadline_ms: float  # relative to receipt at the gateway
    keys: Tensor
    queries: Tensor
    client: str = "anon"  # who asked: the gateway's per-client share counts per client id
    sent_at: float = field(default_factory=time.time)  # the client's clock (Unix s): a job's age bounds its replays

    def encode(self) -> bytes:
        return msgpack.packb({"schema": SCHEMA, "type": "qpu_job", "job_id": self.job_id, "client": self.client,
                              "sent_at": self.sent_at, "layout": self.layout,
                              "orientation": self.orientation, "shots": self.shots, "deadline_ms": self.deadline_ms,
                              "keys": pack_tensor(self.keys.double()), "queries": pack_tensor(self.queries.double())},
                             use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes) -> QpuJob:
        k = "qpu_job"
        obj = _unpack_map(payload, k)
        job_id = _field(obj, "job_id", str, k)
        if not 0 < len(job_id) <= 128:
            raise WireError("qpu_job: job_id must have 1..128 characters")
        client = _ident(obj, "client", k) if "client" in obj else "anon"
        layout = _field(obj, "layout", str, k)
        if layout not in LAYOUTS:
            raise WireError(f"qpu_job: layout {layout!r} (one of {', '.join(LAYOUTS)})")
        orientation = _field(obj, "orientation", str, k)
        if orientation not in ORIENTATIONS:
            raise WireError(f"qpu_job: orientation {orientation!r} (one of {', '.join(ORIENTATIONS)})")
        shots = _field(obj, "shots", int, k)
        if not 0 <= shots <= MAX_QPU_SHOTS:
            raise WireError(f"qpu_job: shots {shots} out of range 0..{MAX_QPU_SHOTS}")
        deadline = obj.get("deadline_ms")
        if isinstance(deadline, bool) or not isinstance(deadline, int | float) or not 0 < deadline <= 3.6e6:
            raise WireError("qpu_job: deadline_ms must be a number in (0, 3.6e6]")
        sent_at = obj.get("sent_at")
        if isinstance(sent_at, bool) or not isinstance(sent_at, int | float) or not 0 <= sent_at <= 1e11:
            raise WireError("qpu_job: sent_at must be a time in Unix seconds")
        keys = unpack_tensor(obj.get("keys"), "qpu_job.keys")
        queries = unpack_tensor(obj.get("queries"), "qpu_job.queries")
        for name, t in (("keys", keys), ("queries", queries)):
            if t.dim() != 3 or t.shape[2] != 3 or not (1 <= t.shape[0] <= MAX_QPU_HEADS) \
                    or not (1 <= t.shape[1] <= MAX_QPU_NODES):
                raise WireError(f"qpu_job: {name} shape {list(t.shape)}, expected [heads<={MAX_QPU_HEADS}, "
                                f"nodes<={MAX_QPU_NODES}, 3]")
            if not t.is_floating_point() or not bool(torch.isfinite(t).all()):
                raise WireError(f"qpu_job: {name} must be finite floats")
        if keys.shape != queries.shape:
            raise WireError(f"qpu_job: keys {list(keys.shape)} and queries {list(queries.shape)} differ")
        return cls(job_id, layout, orientation, shots, float(deadline), keys.double(), queries.double(), client,
                   float(sent_at))


@dataclass
class QpuReply:
    job_id: str
    ok: bool
    error: str = ""
    values: Tensor | None = None  # [H, n, n, 2]
    stderr: Tensor | None = None  # [H, n, n, 2]
    backend: str = ""
    stats: dict[str, Any] | None = None  # circuits, settings, shots, calls, shared_calls, utilisation, ...

    def encode(self) -> bytes:
        obj: dict[str, Any] = {"schema": SCHEMA, "type": "qpu_reply", "job_id": self.job_id, "ok": self.ok,
                               "error": self.error, "backend": self.backend, "stats": self.stats or {}}
        if self.values is not None and self.stderr is not None:
            obj["values"] = pack_tensor(self.values.double())
            obj["stderr"] = pack_tensor(self.stderr.double())
        return msgpack.packb(obj, use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes) -> QpuReply:
        k = "qpu_reply"
        obj = _unpack_map(payload, k)
        ok = _field(obj, "ok", bool, k)
        values = unpack_tensor(obj.get("values"), "qpu_reply.values") if ok else None
        stderr = unpack_tensor(obj.get("stderr"), "qpu_reply.stderr") if ok else None
        for name, t in (("values", values), ("stderr", stderr)):
            if t is not None and (t.dim() != 4 or t.shape[3] != 2 or not t.is_floating_point() or not _finite(t)):
                raise WireError(f"qpu_reply: {name} must be finite floats shaped [heads, n, n, 2]")
        stats = obj.get("stats") or {}
        error, backend = obj.get("error", ""), obj.get("backend", "")
        if not isinstance(stats, dict) or not isinstance(error, str) or not isinstance(backend, str):
            raise WireError("qpu_reply: stats must be a map, error and backend strings")
        return cls(_field(obj, "job_id", str, k), ok, error[:500], values, stderr, backend[:200], stats)
