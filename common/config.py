"""Typed configuration: named presets, TOML files and `section.field=value` overrides.

A run is fully described by a :class:`Config` (problem, model, training). Presets are complete
configurations; every field can be overridden from a TOML file or the command line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.device import PRECISIONS, valid_device
from common.errors import ConfigError
from common.wire.protocol import ORIENTATIONS

MODEL_FIELDS_OFF: dict[str, Any] = {"distance_bias": "none", "local_k": 0}
"""Model fields added after the first release, with the value that leaves Kool's model as it was
(`Config.model_hash` leaves them out at that value)."""

DISTANCE_BIASES = ("none", "icam", "linear", "log")
"""The attention's distance bias (ModelConfig.distance_bias)."""

ROUTE_SIZES = ("x", "uniform", "mixed")
"""How the uchoa source draws its route size (common/vrp/uchoa.py)."""


@dataclass
class ProblemConfig:
    """The instance distribution a policy is trained on."""

    kind: str = "cvrp"
    """`sdvrp` (split deliveries allowed) or `cvrp`."""
    num_customers: int = 20
    """Customers per instance (the depot comes on top)."""
    demand_low: int = 1
    """Smallest customer demand, in integer units."""
    demand_high: int = 9
    """Largest customer demand, in integer units (inclusive)."""
    capacity: int = 30
    """Vehicle capacity in the same units; the model sees demand / capacity."""
    source: str = "uniform"
    """`uniform`: depot and customers uniform in the unit square; `japan-proxy`: `num_customers` of
    the 288 suppliers of common/data/japan-proxy (factory at Anjo as depot, demands and capacity from the file);
    `uchoa`: CVRPLIB-like instances by Uchoa et al.'s X recipe (common/vrp/uchoa.py: depot, customer and
    demand types and the capacity drawn per instance; demand_low/high and capacity are not used)."""
    route_size: str = "x"
    """uchoa: the route size r that sets each instance's capacity, `x` (the recipe's triangular
    distribution on [3, 25], mode 6) or `uniform` (uniform on [3, 25]: more long routes)."""
    num_customers_max: int = 0
    """> num_customers: each generated batch (or set) has one size, drawn uniformly in
    [num_customers, num_customers_max] from its seed (training across sizes); 0: always num_customers."""
    max_haul_km: float = 0.0
    """japan-proxy: suppliers farther than this from the factory (km) are served by dedicated trips
    and taken out of the policy's routing (common/vrp/haul.py); 0: the policy routes every supplier."""

    @property
    def split(self) -> bool:
        return self.kind == "sdvrp"


@dataclass
class ModelConfig:
    """The Attention Model (Kool et al. 2019) with pluggable encoder heads."""

    embed_dim: int = 128
    """d_h, the width of every node embedding."""
    encoder_layers: int = 3
    """Number of encoder layers (MHA + skip + norm + FF + skip + norm)."""
    classical_heads: int = 8
    """Classical dot-product heads per encoder layer."""
    quantum_heads: int = 0
    """Quantum (4-qubit circuit) heads per encoder layer."""
    ff_hidden: int = 512
    """Hidden width of the encoder's feed-forward sublayer."""
    decoder_heads: int = 8
    """Heads of the decoder's glimpse attention (always classical)."""
    normalization: str = "batch"
    """`batch` (as in the paper), `instance` or `layer`."""
    tanh_clip: float = 10.0
    """Logits are `clip * tanh(compat)`."""
    dynamic_demand: bool | None = None
    """Project the remaining demand into the decoder's keys/values (Kool's SDVRP model); None: on for SDVRP."""
    orientation: str = "QK"
    """CNOT orientation of the quantum heads: QK (default), KK, KQ or QQ."""
    ff_dropout: float = 0.0
    """Dropout after the encoder feed-forward's ReLU (the paper: "ReLU activation and dropout",
    no rate given; its presets use 0.1, our choice)."""
    quantum_weights: str = "learned"
    """How a quantum head scores: `learned` per-head weights w1, w2 on <S1.S3>, <S2.S4> (ours), or
    `fixed` equal weights (w1 = w2 = 4.5, the learned ones' mean initial size): the ablation."""
    distance_bias: str = "none"
    """An additive bias -alpha * g(d_ij) on every attention score from the distance between nodes,
    alpha learned per head, in the encoder and in the decoder (its glimpse and its logits, from the
    current node): `icam` g = log(N) * d (Zhou et al.'s ICAM, N the nodes), `linear` g = d, `log`
    g = log(d + 0.01) (ReLD's -log(distance) term); `none`: Kool's model (common/model/attention.py)."""
    local_k: int = 0
    """> 0: the decoder's logits plus a local policy's over the current node's `local_k` nearest
    feasible nodes, seen in relative coordinates rescaled by the farthest of them (ELG's local view:
    the same at every instance size; common/model/policy.py `LocalView`); 0: off."""


@dataclass
class TrainConfig:
    """REINFORCE with a (greedy-rollout) baseline."""

    epochs: int = 100
    """Number of epochs."""
    batches_per_epoch: int = 2500
    """Gradient steps per epoch."""
    batch_size: int = 512
    """Episodes per gradient step."""
    lr: float = 1e-4
    """Initial Adam learning rate."""
    lr_schedule: str = "constant"
    """`constant` or `paper` (exponential decay for `lr_decay_epochs` epochs, then constant)."""
    lr_decay: float = 1.0
    """Per-epoch decay factor of the `paper` schedule."""
    lr_decay_epochs: int = 90
    """Epochs over which the `paper` schedule decays."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    baseline: str = "ttest"
    """`ttest` (rollout, paired one-sided t-test), `paper` (rollout, win-rate rule), `exponential`, or
    `group`: each instance sampled `group_size` times, each time under another of the 8 symmetries
    of the unit square, and each episode's baseline the mean cost of the others of its group
    (Kool et al.'s leave-one-out baseline, "Buy 4 REINFORCE samples, get a baseline for free!",
    2019, with POMO's augmentation, Kwon et al. 2020): no rollout, no baseline policy, no warm-up;
    `multistart`: each instance sampled `group_size` times, each episode from another first
    customer (drawn from the batch's data seed; all of them when group_size is the instance's
    size), the first step forced and not counted in the log-likelihood, and each episode's
    baseline the mean cost of the others of its group (POMO's multi-start training, Kwon et al.
    2020, with the leave-one-out mean)."""
    group_size: int = 8
    """`group` and `multistart` baselines: episodes per instance (`group`: 2..8, the symmetries
    used; `multistart`: 2..num_customers, the first customers); batch_size must be a multiple
    (batch_size / group_size distinct instances per step)."""
    baseline_decode: str = "greedy"
    """How the rollout baseline's episodes are made: `greedy` (Kool et al.) or `sample` (the paper:
    each training episode is compared with one sampled from the baseline policy, on its own
    sampling stream). Held-set comparisons (the t-test, the warm-up epoch) stay greedy."""
    warmup_epochs: int = 1
    """Epochs of exponential-baseline warm-up before the rollout baseline takes over (0: none)."""
    exp_beta: float = 0.8
    """Smoothing of the exponential baseline."""
    ttest_alpha: float = 0.05
    """Significance of the t-test baseline rule."""
    ttest_size: int = 10000
    """Size of the held evaluation set of the t-test rule."""
    val_size: int = 1000
    """Size of the fixed greedy evaluation set reported each epoch."""
    seed: int = 1234
    """Seeds the data stream, the model initialisation and the sampling."""
    threads: int = 0
    """torch intra-op threads for this process (0: all cores)."""
    max_policy_lag: int = 4
    """Distributed mode: rollout batches older than this many versions are dropped."""
    compile_decoder: bool = False
    """torch.compile the decoder's step (inductor, C++ on CPU), ~10 s of compilation per batch
    shape: measured at n = 20, b = 512, the decode loop alone 1.4-1.7x faster on one thread, whole
    training steps 2.6 % and inference 8.7 % faster on two (README, Performance). Routes equal the
    eager ones up to float rounding (a near-tie may resolve differently). Needs a C++ compiler."""
    device: str = "cpu"
    """Where the learner's model, data and optimizer live: `cpu`, `cuda`, `cuda:N`, `mps` or `auto`
    (CUDA when present, else MPS, else CPU). Rollout messages and checkpoints stay on the CPU, so a
    run's files do not depend on it (common/device.py)."""
    init: str = ""
    """A checkpoint (file, run folder or shipped model folder) whose policy weights start a new run
    (fine-tuning, e.g. `pretrained/kool-cvrp20` on `general-cvrp`); its problem kind and model must
    be this run's, or it is a CVRP model of the same settings starting an SDVRP run (the
    remaining-demand projection the SDVRP model adds starts at zero: learner/trainer.py
    `init_weights`). Optimizer, baseline (a copy of the loaded policy), counters and epochs start
    afresh; a resumed run reads its own checkpoint, not this one. Empty: random initial weights."""
    precision: str = "auto"
    """`fp32`, `bf16` (autocast of the encoder and decoder matmuls; costs, masks, softmax of the
    logits, log-likelihoods and the optimizer in fp32) or `auto`, the default (bf16 only where a
    start-up probe shows bf16 GEMMs at least 2x faster: CPUs with AMX or AVX512-BF16, GPUs with
    bf16; fp32 elsewhere). The learner resolves `auto` at its start and records the choice in the
    run's config.toml, checkpoints and machines.json; its actors use the learner's choice."""


@dataclass
class Config:
    """A complete run configuration."""

    preset: str = "kool-cvrp20"
    problem: ProblemConfig = field(default_factory=ProblemConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> Config:
        """Raise ConfigError naming the first bad value."""
        p, m, t = self.problem, self.model, self.train
        checks: list[tuple[bool, str]] = [
            (p.kind in ("sdvrp", "cvrp"), f"problem.kind must be sdvrp or cvrp, got {p.kind!r}"),
            (p.num_customers >= 1, f"problem.num_customers must be >= 1, got {p.num_customers}"),
            (1 <= p.demand_low <= p.demand_high, "problem.demand_low/high must satisfy 1 <= low <= high"),
            (p.capacity >= 1, f"problem.capacity must be >= 1, got {p.capacity}"),
            (p.split or p.demand_high <= p.capacity, "cvrp: problem.demand_high must not exceed capacity"),
            (p.source in ("uniform", "japan-proxy", "uchoa"), f"problem.source unknown: {p.source!r}"),
            (p.route_size in ROUTE_SIZES, f"problem.route_size must be one of {ROUTE_SIZES}, got {p.route_size!r}"),
            (p.num_customers_max == 0 or p.num_customers_max >= p.num_customers,
             "problem.num_customers_max must be 0 or >= num_customers"),
            (p.max_haul_km >= 0, f"problem.max_haul_km must be >= 0, got {p.max_haul_km}"),
            (p.max_haul_km == 0 or p.source == "japan-proxy", "problem.max_haul_km applies to the japan-proxy source"),
            (m.embed_dim >= 8, "model.embed_dim must be >= 8"),
            (m.encoder_layers >= 0, "model.encoder_layers must be >= 0"),
            (m.classical_heads >= 0 and m.quantum_heads >= 0, "model heads must be >= 0"),
            (m.classical_heads + m.quantum_heads >= 1, "model needs at least one encoder head"),
            (m.classical_heads + m.quantum_heads <= m.embed_dim, "more heads than embedding dimensions"),
            (1 <= m.decoder_heads <= m.embed_dim, "model.decoder_heads out of range"),
            (m.ff_hidden >= 1, "model.ff_hidden must be >= 1"),
            (m.normalization in ("batch", "instance", "layer"), f"model.normalization: {m.normalization!r}"),
            (m.tanh_clip > 0, "model.tanh_clip must be > 0"),
            (m.orientation in ORIENTATIONS, f"model.orientation: {m.orientation!r}"),
            (0 <= m.ff_dropout < 1, f"model.ff_dropout must be in [0, 1), got {m.ff_dropout}"),
            (m.quantum_weights in ("learned", "fixed"), f"model.quantum_weights: {m.quantum_weights!r}"),
            (m.local_k >= 0, f"model.local_k must be >= 0, got {m.local_k}"),
            (m.distance_bias in DISTANCE_BIASES, f"model.distance_bias: {m.distance_bias!r} (one of "
                                                   f"{', '.join(DISTANCE_BIASES)})"),
            (t.epochs >= 0 and t.batches_per_epoch >= 1, "train.epochs >= 0 and batches_per_epoch >= 1"),
            (t.batch_size >= 2, "train.batch_size must be >= 2"),
            (t.lr > 0 and math.isfinite(t.lr), f"train.lr must be positive, got {t.lr}"),
            (t.lr_schedule in ("constant", "paper"), f"train.lr_schedule: {t.lr_schedule!r}"),
            (0 < t.lr_decay <= 1, "train.lr_decay must be in (0, 1]"),
            (t.grad_clip > 0, "train.grad_clip must be > 0"),
            (t.baseline in ("ttest", "paper", "exponential", "group", "multistart"), f"train.baseline: {t.baseline!r}"),
            (t.baseline != "group" or 2 <= t.group_size <= 8,
             f"train.group_size must be in 2..8 for the group baseline, got {t.group_size}"),
            (t.baseline != "multistart" or 2 <= t.group_size <= p.num_customers,
             f"train.group_size must be in 2..{p.num_customers} (problem.num_customers) for the multistart "
             f"baseline, got {t.group_size}"),
            (t.baseline not in ("group", "multistart") or t.batch_size % max(t.group_size, 1) == 0,
             f"train.batch_size ({t.batch_size}) must be a multiple of train.group_size ({t.group_size})"),
            (t.baseline_decode in ("greedy", "sample"),
             f"train.baseline_decode must be greedy or sample, got {t.baseline_decode!r}"),
            (t.warmup_epochs >= 0, "train.warmup_epochs must be >= 0"),
            (0 <= t.exp_beta < 1, "train.exp_beta must be in [0, 1)"),
            (0 < t.ttest_alpha < 1, "train.ttest_alpha must be in (0, 1)"),
            (t.ttest_size >= 2 and t.val_size >= 1, "train.ttest_size >= 2 and val_size >= 1"),
            (t.max_policy_lag >= 0, "train.max_policy_lag must be >= 0"),
            (valid_device(t.device), f"train.device must be cpu, cuda, cuda:N, mps or auto, got {t.device!r}"),
            (t.precision in PRECISIONS, f"train.precision must be fp32, bf16 or auto, got {t.precision!r}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return dump_toml(self.to_dict())

    def model_hash(self) -> str:
        """A short hash of what fixes the parameter shapes (problem kind and model). A model field
        added later is left out while it has its off value (MODEL_FIELDS_OFF), so a model that does
        not use it keeps the hash it had before the field existed: a learner and actors of two
        releases agree on it, and an older release's learner resumed by a newer one still feeds
        the older actors."""
        model = {k: v for k, v in dataclasses.asdict(self.model).items()
                 if not (k in MODEL_FIELDS_OFF and v == MODEL_FIELDS_OFF[k])}
        text = dump_toml({"kind": self.problem.kind, "model": model})
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def group(self) -> int:
        """Episodes per distinct instance in a training batch (`group` and `multistart`; else 1)."""
        return self.train.group_size if self.train.baseline in ("group", "multistart") else 1

    @property
    def multistart(self) -> bool:
        """Whether training episodes start from forced first customers (`multistart` baseline)."""
        return self.train.baseline == "multistart"

    @property
    def dynamic_demand(self) -> bool:
        d = self.model.dynamic_demand
        return self.problem.split if d is None else bool(d)


def _kool(kind: str, n: int) -> dict[str, Any]:
    cap = {20: 30, 50: 40, 100: 50}[n]
    return {
        "problem": {"kind": kind, "num_customers": n, "demand_low": 1, "demand_high": 9, "capacity": cap},
        "model": {"classical_heads": 8, "quantum_heads": 0, "ff_hidden": 512, "decoder_heads": 8},
        "train": {"epochs": 100, "batches_per_epoch": 2500, "batch_size": 512, "lr": 1e-4,
                  "lr_schedule": "constant", "baseline": "ttest", "warmup_epochs": 1},
    }


_PAPER: dict[str, Any] = {
    # 14 suppliers, demand k/10 with k uniform in 1..23 (capacity 10 units = 1).
    "problem": {"kind": "sdvrp", "num_customers": 14, "demand_low": 1, "demand_high": 23, "capacity": 10},
    "model": {"classical_heads": 0, "quantum_heads": 6, "ff_hidden": 128, "decoder_heads": 6, "ff_dropout": 0.1},
    "train": {"epochs": 600, "batches_per_epoch": 100, "batch_size": 128, "lr": 2.0**-11,
              "lr_schedule": "paper", "lr_decay": 0.99, "lr_decay_epochs": 90, "baseline": "paper",
              "baseline_decode": "sample", "warmup_epochs": 1, "ttest_size": 2000, "val_size": 512},
}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": _PAPER,
    # The paper's real-data protocol on the public proxy: 12 suppliers per episode (capacity 10 units).
    "japan-proxy": {**_PAPER, "problem": {"kind": "sdvrp", "num_customers": 12, "demand_low": 1, "demand_high": 23,
                                           "capacity": 10, "source": "japan-proxy"}},
    # the paper's comparator differs "only in H1...H6": 6 classical heads
    "paper-classical": {**_PAPER, "model": {**_PAPER["model"], "classical_heads": 6, "quantum_heads": 0}},
    **{f"kool-{k}{n}": _kool(k, n) for k in ("cvrp", "sdvrp") for n in (20, 50, 100)},
    # issue 18: CVRPLIB-like instances (the X recipe), one size per batch drawn in 20..100
    **{f"general-{k}": {**_kool(k, 50), "problem": {"kind": k, "num_customers": 20, "num_customers_max": 100,
                                                     "source": "uchoa"}} for k in ("cvrp", "sdvrp")},
}
# issue 41: the general recipe with distance-aware attention (ICAM's bias in encoder and decoder);
# the shipped presets keep Kool's model, so their checkpoints load and route as before
for _k in ("cvrp", "sdvrp"):
    _g = PRESETS[f"general-{_k}"]
    PRESETS[f"general-{_k}-icam"] = {**_g, "model": {**_g["model"], "distance_bias": "icam"}}


def _apply(target: Any, values: dict[str, Any], where: str) -> None:
    names = {f.name: f for f in dataclasses.fields(target)}
    for key, value in values.items():
        if key not in names:
            section = f"[{where.rstrip('.')}]" if where else "the top level"
            raise ConfigError(f"unknown config field {where}{key} (the fields of {section}: "
                              f"{', '.join(sorted(names))})")
        current = getattr(target, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config field {where}{key} is a section, got {value!r}")
            _apply(current, value, f"{where}{key}.")
        else:
            setattr(target, key, _coerce(value, names[key].type, f"{where}{key}"))


def _coerce(value: Any, typ: Any, name: str) -> Any:
    t = str(typ)
    try:
        if t.startswith("bool"):
            if isinstance(value, str):
                if value.lower() in ("none", "auto") and "None" in t:
                    return None
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                return value.lower() in ("true", "1")
            if value is None and "None" in t:
                return None
            return bool(value)
        if t == "int":
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if t == "float":
            out = float(value)
            if not math.isfinite(out):
                raise ValueError(value)
            return out
        if t == "str":
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"bad value for {name}: {value!r} (expected {t})") from None
    return value


def parse_override(text: str) -> dict[str, Any]:
    """`train.lr=1e-3` -> {"train": {"lr": "1e-3"}}."""
    if "=" not in text:
        raise ConfigError(f"override must look like section.field=value, got {text!r}")
    key, value = text.split("=", 1)
    parts = key.strip().split(".")
    out: dict[str, Any] = {}
    node = out
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value.strip()
    return out


def load_config(
    preset: str | None = None,
    file: str | Path | None = None,
    overrides: list[str] | None = None,
) -> Config:
    """Build a configuration: a preset, then a TOML file, then `section.field=value` overrides."""
    cfg = Config()
    if file is not None:
        try:
            data = tomllib.loads(Path(file).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {file}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {file} is not valid TOML: {exc}") from None
        preset = preset or data.get("preset")
    name = preset or cfg.preset
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})")
    cfg.preset = name
    _apply(cfg, PRESETS[name], "")
    if file is not None:
        try:
            _apply(cfg, {k: v for k, v in data.items() if k != "preset"}, "")
        except ConfigError as exc:
            raise ConfigError(f"{file}: {exc}") from None
    for text in overrides or []:
        _apply(cfg, parse_override(text), "")
    return cfg.validate()


def config_from_dict(data: dict[str, Any]) -> Config:
    cfg = Config()
    _apply(cfg, data, "")
    return cfg.validate()


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for flat sections of scalars (all our configs need)."""
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        elif value is None:
            continue  # TOML has no null: absent means the default (auto)
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in tables:
        name = f"{prefix}{key}"
        lines.append("")
        lines.append(f"[{name}]")
        lines.append(dump_toml(value, prefix=f"{name}.").strip("\n"))
    return "\n".join(lines).strip("\n") + "\n"


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):  # a basic string: backslash, quote and every control character escaped
        return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c)
                             for c in value) + '"'
    raise TypeError(f"cannot write {value!r} as TOML")


def add_config_args(ap: Any) -> None:
    """The command-line options every entry point shares for choosing and overriding a config."""
    ap.add_argument("--preset", default=None, help=f"one of {', '.join(sorted(PRESETS))}")
    ap.add_argument("--config", default=None, help="TOML file with [problem], [model], [train] sections")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--batches", type=int, default=None, help="batches per epoch")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)


def overrides_from_args(args: Any) -> list[str]:
    """`--set` values plus the shortcut flags (--epochs, --batches, --batch-size, --seed)."""
    out = list(args.overrides)
    for name in ("epochs", "batches", "batch_size"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    for flag, key in ((args.epochs, "train.epochs"), (args.batches, "train.batches_per_epoch"),
                      (args.batch_size, "train.batch_size"), (args.seed, "train.seed")):
        if flag is not None:
            out.append(f"{key}={flag}")
    return out
