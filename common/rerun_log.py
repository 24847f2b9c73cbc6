"""Rerun logging: one recording per run, shared by every process (docs/design.md, A run on disk).

Every process opens a stream with application id `qroute` and recording id = the run id, so the
viewer merges what the learner, the actors and the gateway log. Library code gets a
:class:`Recorder` (which wraps an explicit `rr.RecordingStream`, or nothing: then every call is a
no-op); only entry points choose the sink with :func:`open_recording`:

- `save` (default): `runs/<run>/recording.rrd` for the learner (or the serial trainer),
  `recording-<role>.rrd` for the other processes (`.1.rrd`, `.2.rrd`, ... after a resume or a
  restart: nothing saved is overwritten); `rerun runs/<run>/recording*.rrd` shows them as one
  recording;
- `connect`: stream to a running viewer or server at a gRPC URL (`launch.local --viewer` spawns
  the native viewer, `--serve` starts the web viewer bound to 127.0.0.1, and every process
  connects to it);
- `none`: log nothing.

A saved recording has a size limit per role (`--rerun-max-mb`, RECORDING_MAX_MB by default: every
part of the role's recording, earlier lives' included): past it only scalars are logged (routes,
attention images, the chip and text stop, with one warning), past 1.25 times it nothing more, and
a restart of a role already past it opens no new part. The limit bounds what is written while the
role runs; Rerun's index, added when the file is closed, comes on top (a third of a file with one
chunk per log, tests/common/test_rerun_log.py). The curves stay in metrics.csv whatever the
recording holds.

Entities: `train/<group>/*` and `train/step/<group>/*` scalars (grouped by scale: costs,
throughput, signals, ...; `metric_path`) on the `policy_version` timeline (plus wall time),
`routes/<instance>` (depot, customers sized by demand, each visit's delivery, one strip per trip,
the cost, trips and split customers as text; every amount on hover, so no label piles on
another), `actors/<id>/route` and `actors/<id>/gateway/*` (each batch's wait for the gateway;
the share answered while in flight), `attention/<layer>/<head>` images, `qpu/stats/<group>/*`
(one quantity per plot: rates per second, latency, queue, utilisation; `GATEWAY_GROUPS`) and
`qpu/chip` (qubits, couplers, every layout's placements coloured by the circuits each has run).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from common.errors import ConfigError

log = logging.getLogger(__name__)

APP = "qroute"
MODES = ("save", "connect", "none")
TRIP_COLORS = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                        [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
                       dtype=np.uint8)


# The per-epoch and per-update curves by scale, one plot each (costs ~ 10, instances/s ~ 100s,
# lr ~ 1e-4 would flatten one another): `train/<group>/<name>`, `train/step/<group>/<name>`.
GROUPS = {"cost": "costs", "baseline_cost": "costs", "val_cost": "costs", "cost_km": "costs_km",
          "val_cost_km": "costs_km", "instances_per_s": "throughput", "epoch_s": "throughput",
          "accepted_batches": "batches", "dropped_batches": "batches", "rejected_batches": "batches",
          "skipped_steps": "batches", "lr": "learning_rate", "win_rate": "shares", "importance": "shares",
          "policy_lag": "shares"}  # the rest (loss, grad norms, advantage sd, baseline updates): signals


RECORDING_MAX_MB = 256.0  # a role's saved recording, all its parts: routes stop past it, scalars past 1.25x
SHOWN_SPLITS = 5  # split customers listed in a route's text; every amount is on hover (labels would pile up)

USE_NONE, USE_LEAST, USE_MOST = [200, 200, 200], [255, 170, 0], [190, 0, 0]  # placements: unused, least, most

# The gateway's plots, one quantity (and scale) each: `qpu/stats/<group>/<name>`.
GATEWAY_GROUPS = [("rates", "calls, busy replies, timeouts per s", ("calls_per_s", "busy_per_s", "timeouts_per_s")),
                  ("circuits", "circuits per s", ("circuits_per_s",)), ("shots", "shots per s", ("shots_per_s",)),
                  ("latency", "batch latency (ms)", ("latency_ms",)), ("queue", "queue depth (jobs)", ("queue_depth",)),
                  ("utilisation", "utilisation (share of slots)", ("utilisation",))]


def metric_path(prefix: str, name: str) -> str:
    return f"{prefix}/{GROUPS.get(name, 'signals')}/{name}"


def _curves(prefix: str, groups: list[tuple[str, str]]) -> list[rrb.TimeSeriesView]:
    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop)
    return [rrb.TimeSeriesView(origin=f"{prefix}/{g}", name=name, plot_legend=legend) for g, name in groups]


def blueprint(attention: list[str] | None = None, actors: list[str] | None = None) -> rrb.Blueprint:
    """Curves on the left (costs, throughput and optimisation signals apart), routes and attention
    (heads side by side, layers stacked) in the middle, one view per actor (`actors`; None: one
    view of them all) with its batch in flight at the gateway, the gateway on the right. Every
    process of a run sends the same one (a viewer shown several files takes the last file's)."""
    epoch = _curves("/train", [("costs", "costs (per epoch)"), ("throughput", "throughput (per epoch)"),
                               ("signals", "optimisation (per epoch)"), ("learning_rate", "learning rate"),
                               ("shares", "win rate, importance, lag")])
    step = _curves("/train/step", [("costs", "costs (per update)"), ("signals", "optimisation (per update)"),
                                   ("shares", "importance, lag (per update)")])
    wait = "actors' wait for the gateway per batch of jobs (s)"
    if actors:
        actor_views: list[Any] = [rrb.Spatial2DView(origin=f"/actors/{a}/route", name=f"actor {a}: latest route")
                                  for a in actors]
        in_flight = rrb.TimeSeriesView(origin="/actors", name=wait,
                                       contents=[f"/actors/{a}/gateway/batch_seconds" for a in actors])
    else:
        actor_views = [rrb.Spatial2DView(origin="/actors", name="actors' latest sampled routes")]
        in_flight = rrb.TimeSeriesView(origin="/actors", name=wait, contents=["/actors/**/batch_seconds"])
    gateway = rrb.Tabs(*[rrb.TimeSeriesView(origin=f"/qpu/stats/{g}", name=name) for g, name, _ in GATEWAY_GROUPS],
                       name="QPU gateway")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Tabs(*epoch, name="per epoch"), rrb.Tabs(*step, name="per update")),
            rrb.Vertical(rrb.Grid(*[rrb.Spatial2DView(origin=f"/routes/{i}", name=f"greedy route {i}")
                                    for i in range(4)], name="greedy routes (evaluation set)"),
                         rrb.Grid(*actor_views, name="actors"),
                         rrb.Spatial2DView(origin="/attention", name="attention (rows: layers, columns: heads)")),
            rrb.Vertical(in_flight, gateway,
                         rrb.Spatial2DView(origin="/qpu/chip", name="chip: placements coloured by circuits run")),
            column_shares=[2, 3, 2],
        ),
        collapse_panels=True,
    )


class Recorder:
    CHECK_S = 2.0  # how often the saved file's size is looked at

    def __init__(self, rec: rr.RecordingStream | None = None, role: str = "learner", path: Path | None = None,
                 earlier_bytes: int = 0, max_bytes: int | None = None) -> None:
        """`path`: the file a saved recording goes to; `earlier_bytes`: the role's earlier parts;
        `max_bytes`: the limit on both together (None: none)."""
        self.rec = rec
        self.role = role
        self.t0 = time.time()
        self.seconds = 0.0  # time spent logging (for the overhead figure)
        self._coords: dict[int, tuple[float, float]] = {}  # the chip's qubit positions, once logged
        self.path, self.earlier_bytes, self.max_bytes = path, earlier_bytes, max_bytes
        self.level = "full"  # "scalars" past max_bytes, "off" past 1.25 times it
        self._checked = -float("inf")

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    def size(self) -> int:
        """The bytes of the role's recording on disk (this part as written so far, and the earlier)."""
        try:
            return self.earlier_bytes + (self.path.stat().st_size if self.path is not None else 0)
        except OSError:
            return self.earlier_bytes

    def _room(self, heavy: bool) -> bool:
        """Whether a log goes out: a heavy one (routes, images, text) only below the size limit."""
        if self.rec is None:
            return False
        if self.max_bytes is not None and time.monotonic() - self._checked >= self.CHECK_S:
            self._checked = time.monotonic()
            size, limit = self.size(), self.max_bytes
            level = "off" if size > 1.25 * limit else "scalars" if size > limit else "full"
            if level != self.level and level != "full":
                log.warning("rerun: %s's recording holds %.1f MB, past its limit of %.1f MB (--rerun-max-mb): %s",
                            self.role, size / 2**20, limit / 2**20,
                            "nothing more is logged" if level == "off" else "only scalars from now on")
                self.level = level
        return self.level == "full" or (self.level == "scalars" and not heavy)

    def _time(self, version: int | None) -> None:
        assert self.rec is not None
        if version is not None:
            self.rec.set_time("policy_version", sequence=int(version))
        self.rec.set_time("wall_time", duration=time.time() - self.t0)

    def scalars(self, prefix: str, values: dict[str, Any], version: int | None, grouped: bool = False) -> None:
        """Finite values as `prefix/name` (`grouped`: `prefix/<group>/name`, by `metric_path`)."""
        if not self._room(heavy=False) or self.rec is None:
            return
        t = time.perf_counter()
        self._time(version)
        for k, v in values.items():
            if v is None:
                continue
            f = float(v)
            if np.isfinite(f):
                self.rec.log(metric_path(prefix, k) if grouped else f"{prefix}/{k}", rr.Scalars(f))
        self.seconds += time.perf_counter() - t

    def gateway_stats(self, values: dict[str, float]) -> None:
        """The gateway's figures, each on its own plot (`GATEWAY_GROUPS`: `qpu/stats/<group>/<name>`)."""
        for group, _, names in GATEWAY_GROUPS:
            mine = {k: v for k, v in values.items() if k in names}
            if mine:
                self.scalars(f"qpu/stats/{group}", mine, None)

    def route(self, path: str, locs: torch.Tensor, demand: torch.Tensor, capacity: float, actions: torch.Tensor,
              cost: float, version: int | None, split: bool = True) -> None:
        """One instance's route: depot, customers sized by demand, deliveries per visit, strips per trip."""
        if not self._room(heavy=True) or self.rec is None:
            return
        t = time.perf_counter()
        self._time(version)
        xy = locs.detach().cpu().numpy().astype(np.float32)
        dem = demand.detach().cpu().numpy().astype(np.float64) / float(capacity)
        trips = route_trips([int(a) for a in actions.tolist()])
        self.rec.log(f"{path}/depot", rr.Points2D(xy[:1], radii=0.025, colors=[[0, 0, 0]], labels=["depot"]))
        self.rec.log(f"{path}/customers", rr.Points2D(xy[1:], radii=0.008 + 0.02 * np.sqrt(dem[1:]),
                                                      colors=[[120, 120, 120]], show_labels=False,
                                                      labels=[f"{i}: {dem[i]:.2f}" for i in range(1, len(xy))]))
        strips = [xy[[0, *trip, 0]] for trip in trips]
        self.rec.log(f"{path}/trips", rr.LineStrips2D(strips, colors=TRIP_COLORS[np.arange(len(strips)) % 10],
                                                      labels=[f"trip {k + 1}" for k in range(len(strips))],
                                                      show_labels=False))  # on hover
        visits, amounts = deliveries(trips, dem, split)
        if visits:
            pos = xy[[v for v, _ in visits]]
            colors = TRIP_COLORS[[k % 10 for _, k in visits]]
            self.rec.log(f"{path}/deliveries", rr.Points2D(pos, radii=0.006, colors=colors, show_labels=False,
                                                           labels=[f"{a:.2f}" for a in amounts]))
            parts: dict[int, list[str]] = {}
            for (v, k), amount in zip(visits, amounts):
                parts.setdefault(v, []).append(f"{amount:.2f} (trip {k + 1})")
            split_at = [v for v, p in parts.items() if len(p) > 1]  # customers served by several trips: one label each
            self.rec.log(f"{path}/split_deliveries", rr.Points2D(
                xy[split_at].reshape(-1, 2), radii=0.007, colors=[[0, 0, 0]],
                labels=[" + ".join(parts[v]) for v in split_at], show_labels=False))  # on hover: never piled up
        else:
            split_at, parts = [], {}
        text = f"cost {cost:.4f}, {len(trips)} trips"
        if split:
            text += f", {len(split_at)} split customers"
            text += "".join(f"\n- customer {v}: {' + '.join(parts[v])}" for v in split_at[:SHOWN_SPLITS])
            text += f"\n- ... {len(split_at) - SHOWN_SPLITS} more on hover" if len(split_at) > SHOWN_SPLITS else ""
        self.rec.log(f"{path}/cost", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
        self.seconds += time.perf_counter() - t

    def attention(self, layer: int, mats: torch.Tensor, kinds: list[str], version: int | None) -> None:
        """mats [M, N, N] attention weights of one instance; one image per head."""
        if not self._room(heavy=True) or self.rec is None:
            return
        t = time.perf_counter()
        self._time(version)
        import matplotlib

        cmap = matplotlib.colormaps["viridis"]
        n = mats.shape[-1]
        for h in range(mats.shape[0]):
            m = mats[h].detach().cpu().numpy()
            rgb = (cmap(m / max(1e-9, float(m.max())))[..., :3] * 255).astype(np.uint8)
            path = f"attention/layer{layer}/{h:02d}-{kinds[h]}"
            self.rec.log(path, rr.Image(rgb), rr.Transform3D(translation=[h * (n + 2), layer * (n + 2), 0]))
        self.seconds += time.perf_counter() - t

    def chip(self, qubits: list[int], edges: list[tuple[int, int]], coords: dict[int, tuple[float, float]],
             placements: dict[str, list[tuple[int, ...]]]) -> None:
        if not self._room(heavy=True) or self.rec is None:
            return
        pos = np.array([coords[q] for q in qubits], dtype=np.float32)
        self.rec.log("qpu/chip/qubits", rr.Points2D(pos, radii=0.12, labels=[str(q) for q in qubits],
                                                    colors=[[90, 90, 90]]), static=True)
        self.rec.log("qpu/chip/couplers", rr.LineStrips2D([[coords[a], coords[b]] for a, b in edges],
                                                          colors=[[200, 200, 200]]), static=True)
        self._coords = coords
        self.placement_use({layout: [(p, 0) for p in plcs] for layout, plcs in placements.items()})

    def placement_use(self, use: dict[str, list[tuple[tuple[int, ...], int]]]) -> None:
        """Every layout's placements, each coloured by the circuits it has run (grey: none yet;
        orange to dark red: the layout's least- to most-used), its count on hover; once circuits
        run, the layouts that ran none are cleared, so they do not hide the ones in use."""
        if not self._room(heavy=True) or self.rec is None or not self._coords:
            return
        self._time(None)
        coords = self._coords
        running = any(n for rows in use.values() for _, n in rows)
        for layout, rows in use.items():
            if running and not any(n for _, n in rows):  # a layout no job uses: off the chip, not drawn over the rest
                self.rec.log(f"qpu/chip/placements/{layout}", rr.Clear(recursive=False))
                continue
            if not rows:
                continue
            top = max(n for _, n in rows)
            colors = [USE_NONE if n == 0 else [int(a + (b - a) * n / top) for a, b in zip(USE_LEAST, USE_MOST)]
                      for _, n in rows]
            strips = [[coords[q] for q in (*p, p[0])] if layout == "4q" else [coords[q] for q in p] for p, _ in rows]
            self.rec.log(f"qpu/chip/placements/{layout}", rr.LineStrips2D(
                strips, radii=0.1, colors=colors, show_labels=False,
                labels=[f"{layout} on {'-'.join(map(str, p))}: {n:,} circuits" for p, n in rows]))

    def text(self, path: str, body: str) -> None:
        if self._room(heavy=True) and self.rec is not None:
            self.rec.log(path, rr.TextLog(body))

    def close(self) -> None:
        if self.rec is not None:
            try:
                self.rec.flush()
                self.rec.disconnect()
            except Exception as exc:  # a viewer that went away must not fail the run
                log.warning("rerun: %s", exc)
            self.rec = None


def route_trips(actions: list[int]) -> list[list[int]]:
    trips: list[list[int]] = []
    cur: list[int] = []
    for a in actions:
        if a == 0:
            if cur:
                trips.append(cur)
            cur = []
        else:
            cur.append(a)
    if cur:
        trips.append(cur)
    return trips


def deliveries(trips: list[list[int]], demand: np.ndarray, split: bool) -> tuple[list[tuple[int, int]], list[float]]:
    """(customer, trip) per visit and the amount delivered there (capacity 1, split rule)."""
    left = demand.copy()
    visits, amounts = [], []
    for k, trip in enumerate(trips):
        load = 1.0
        for c in trip:
            d = min(left[c], load) if split else left[c]
            left[c] -= d
            load -= d
            visits.append((c, k))
            amounts.append(float(d))
    return visits, amounts


def attention_paths(layers: int, kinds: list[str]) -> list[str]:
    return [f"layer{k}/{h:02d}-{kind}" for k in range(layers) for h, kind in enumerate(kinds)]


def open_recording(run_id: str, role: str, mode: str = "save", run_dir: str | Path | None = None,
                   url: str | None = None, send_blueprint: bool = True,
                   attention: list[str] | None = None, actors: list[str] | None = None,
                   max_mb: float = RECORDING_MAX_MB) -> Recorder:
    """The process's part of the run's recording (see the module doc); `max_mb`: the size limit of
    a saved one, all the role's parts together."""
    if mode not in MODES:
        raise ConfigError(f"--rerun must be one of {', '.join(MODES)}, got {mode!r}")
    if not (math.isfinite(max_mb) and max_mb > 0):
        raise ConfigError(f"--rerun-max-mb must be a positive number, got {max_mb}")
    if mode == "none":
        return Recorder(None, role)
    if mode == "save":
        if run_dir is None:
            raise ConfigError("rerun: saving needs the run folder")
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        stem = "recording" if role == "learner" else f"recording-{role}"
        path, earlier, k = Path(run_dir) / f"{stem}.rrd", 0, 1
        while path.exists():  # a resumed run or a restarted actor: never overwrite what was saved
            earlier += path.stat().st_size
            path = Path(run_dir) / f"{stem}.{k}.rrd"
            k += 1
        limit = int(max_mb * 2**20)
        if earlier > limit:  # a role restarted often: no new part once its recording is past the limit
            log.warning("rerun: %s's recording holds %.1f MB, past its limit of %.1f MB (--rerun-max-mb): this "
                        "life logs nothing", role, earlier / 2**20, max_mb)
            return Recorder(None, role)
        rec = rr.RecordingStream(APP, recording_id=run_id)
        rec.save(str(path), default_blueprint=blueprint(attention, actors) if send_blueprint else None)
        return Recorder(rec, role, path, earlier, limit)
    if not url:
        raise ConfigError("--rerun connect needs --rerun-url (e.g. rerun+http://127.0.0.1:9876/proxy)")
    rec = rr.RecordingStream(APP, recording_id=run_id)
    rec.connect_grpc(url, default_blueprint=blueprint(attention, actors) if send_blueprint else None)
    return Recorder(rec, role)


def add_rerun_args(ap: Any) -> None:
    g = ap.add_argument_group("rerun")
    g.add_argument("--rerun", default="save", choices=MODES, help="save (default) to the run folder, connect, none")
    g.add_argument("--rerun-url", default=None, help="gRPC URL of a viewer/server for --rerun connect")
    g.add_argument("--rerun-max-mb", type=float, default=RECORDING_MAX_MB,
                   help="size limit of this role's saved recording, all its parts (default %(default)s MB): past "
                        "it only scalars, past 1.25 times it nothing")
    g.add_argument("--rerun-actors", default="",
                   help="the run's actor ids, comma-separated: one view each in the layout every process sends")


def actor_ids(text: str) -> list[str] | None:
    """`--rerun-actors a0,a1` -> ["a0", "a1"]; "" -> None (one view of all actors)."""
    return [x for x in text.split(",") if x] or None


# ----------------------------------------------------------------------------- reading back
def read_recording(path: str | Path) -> dict[str, dict[str, list[Any]]]:
    """{entity path: {column: values}} of an .rrd file (Rerun's own reader), time columns included
    as integers (policy_version) where present."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    store = RrdReader(str(path)).store()
    for ch in store.stream().to_chunks():
        rb = ch.to_record_batch()
        cols = out.setdefault(str(ch.entity_path), {})
        for name in rb.schema.names:
            if name in ("log_time", "wall_time") or name.startswith("rerun.controls"):
                continue
            cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out
