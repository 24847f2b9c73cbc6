"""Checkpoints: written atomically with a sha256 beside each, loaded with weights_only=True.

    checkpoints/ckpt_000000120.pt          torch.save of the trainer state
    checkpoints/ckpt_000000120.pt.sha256   "<hex>  ckpt_000000120.pt" (sha256sum's format)

A save serialises in memory, then: (1) the digest file lists the new digest and, when the file
name holds an earlier save of the same version (the epoch end saves its version twice), that
save's digest too; (2) the checkpoint is written; (3) the digest file lists the new digest alone;
then the folder is synced. Each step is a temp file, fsync and rename, so at every point the data
under the name matches a digest listed beside it: a kill or a full disk at any step leaves that
version intact (the old save or the new), and every earlier checkpoint as it was. A digest
without its checkpoint is ignored, a temp file removed at the next start. A failed write (disk
full, file-size limit) raises OSError and deletes nothing.

Loading a run folder takes the newest checkpoint that matches its digest and loads; a corrupt or
truncated newer one is skipped with a warning naming it (files from before digests existed are
taken if they load). Retention keeps the newest `keep` intact checkpoints and the versions the
caller protects (the best by validation cost): a damaged file does not count and is moved aside
(`NAME.damaged`), so damaged newer files cannot push intact older ones out. The one just written,
hashed from the bytes in memory, is intact by construction.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from common.config import Config, config_from_dict
from common.device import resolve_device
from common.errors import CheckpointError
from common.model.policy import AttentionModel
from learner.runfiles import sync_dir, write_atomic

log = logging.getLogger(__name__)

PATTERN = "ckpt_{version:09d}.pt"
_NAME = re.compile(r"ckpt_(\d{9,})\.pt")
DIGEST = ".sha256"


def checkpoint_files(directory: str | Path) -> list[Path]:
    """The checkpoint files of a folder, oldest first (by version)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.fullmatch(p.name))]
    return [p for _, p in sorted(found)]


def version_of(path: Path) -> int:
    m = _NAME.fullmatch(path.name)
    return int(m.group(1)) if m else -1


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + DIGEST)


def save_checkpoint(directory: str | Path, version: int, state: dict[str, Any], keep: int = 3,
                    protect: Iterable[int] = ()) -> Path:
    """Write `state` as ckpt_<version>.pt with its digest; rotate (see the module doc)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / PATTERN.format(version=version)
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    line = f"{digest}  {path.name}\n"
    earlier = _digests(path) if _digest_path(path).exists() and verify(path) is None else []
    over = bool(earlier) and earlier != [digest]  # an intact earlier save with other content under the name
    # (1) the digest file: with `over`, both the save under the name and this one match
    write_atomic(_digest_path(path), (line + "".join(f"{d}  {path.name}\n" for d in earlier if over)).encode())
    write_atomic(path, data)  # (2); each write_atomic fsyncs the folder after its rename
    if over:
        write_atomic(_digest_path(path), line.encode())  # (3)
    rotate(directory, keep, {version, *protect}, fresh=path)
    return path


def rotate(directory: Path, keep: int, protect: set[int], fresh: Path | None = None) -> None:
    """Keep the newest `keep` intact checkpoints (`fresh`, just written, is intact by construction)
    and the protected versions; move damaged files aside; delete the rest and stray digests."""
    intact: list[Path] = []
    for p in reversed(checkpoint_files(directory)):
        if len(intact) >= keep and version_of(p) not in protect:
            p.unlink(missing_ok=True)
            _digest_path(p).unlink(missing_ok=True)
            continue
        problem = None if p == fresh else verify(p)
        if problem is None:
            intact.append(p)
            continue
        log.warning("moving a damaged checkpoint aside: %s (%s)", p.name, problem)
        os.replace(p, p.with_name(p.name + ".damaged"))
        _digest_path(p).unlink(missing_ok=True)
    sync_dir(directory)
    for d in directory.glob(f"ckpt_*.pt{DIGEST}"):  # digests whose checkpoint never landed
        if not d.with_name(d.name[: -len(DIGEST)]).exists():
            d.unlink(missing_ok=True)


def _digests(path: Path) -> list[str]:
    """The digests listed beside `path` (one, or two during a save over the same name)."""
    return [line.split()[0] for line in _digest_path(path).read_text().splitlines() if line.split()]


def verify(path: Path) -> str | None:
    """None when `path` matches a digest listed beside it (or has none, from before digests);
    else what is wrong."""
    dp = _digest_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if not dp.exists():
        return None
    try:
        want = _digests(path)
    except (OSError, UnicodeDecodeError):
        return "its digest file is unreadable"
    if not want:
        return "its digest file is unreadable"
    if hashlib.sha256(data).hexdigest() not in want:
        return "its content does not match its sha256"
    return None


def remove_stale_temps(directory: str | Path) -> int:
    """Delete temp files a killed writer left behind (`write_atomic`'s `.NAME.*.tmp`)."""
    stale = list(Path(directory).glob(".*.tmp"))
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


def latest_checkpoint(directory: str | Path) -> Path | None:
    files = checkpoint_files(directory)
    return files[-1] if files else None


def _read(path: Path) -> dict[str, Any]:
    problem = verify(path)
    if problem is not None:
        raise CheckpointError(f"checkpoint {path}: {problem}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several kinds on truncated or foreign files
        raise CheckpointError(f"cannot read checkpoint {path}: not a checkpoint file "
                              f"({type(exc).__name__})") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise CheckpointError(f"{path} is not a qroute checkpoint")
    return state


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint file, or the newest intact one in a run or checkpoints folder."""
    return load_checkpoint_with_path(path)[0]


def load_checkpoint_with_path(path: str | Path) -> tuple[dict[str, Any], Path]:
    """(state, file) as `load_checkpoint`; a folder falls back past damaged files, saying so."""
    path = Path(path)
    if path.is_dir():
        files = checkpoint_files(path / "checkpoints") or checkpoint_files(path)
        if not files:
            raise CheckpointError(f"no checkpoint in {path}")
        problems = []
        for f in reversed(files):
            try:
                state = _read(f)
            except CheckpointError as exc:
                problems.append(str(exc))
                log.warning("skipping a damaged checkpoint: %s", exc)
                continue
            if problems:
                log.warning("resuming from %s, the newest intact checkpoint (%d newer damaged)", f.name, len(problems))
            return state, f
        raise CheckpointError(f"no intact checkpoint in {path}: {problems[0]}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    return _read(path), path


def policy_from_checkpoint(path: str | Path, compile_decoder: bool | None = None, device: str = "cpu",
                           precision: str | None = None) -> tuple[AttentionModel, Config, dict[str, Any]]:
    """(policy in eval mode on `device`, config, state) of a checkpoint; `compile_decoder` and
    `precision` override the training run's choices (compiling pays off only for many instances);
    the run's `train.device` is not used (a CUDA-trained checkpoint loads on the CPU)."""
    state = load_checkpoint(path)
    cfg = config_from_dict(state["config"])
    if compile_decoder is not None:
        cfg.train.compile_decoder = compile_decoder
    if precision is not None:
        cfg.train.precision = precision
    cfg.train.device = device
    cfg.validate()
    policy = AttentionModel(cfg)
    policy.load_state_dict(state["model"])
    policy.to(resolve_device(device)).eval()
    return policy, cfg, state
