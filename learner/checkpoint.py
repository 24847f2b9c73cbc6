"""Checkpoints: written atomically with a sha256 beside each, loaded with weights_only=True.

    checkpoints/ckpt_000000120.pt          torch.save of the trainer state
    checkpoints/ckpt_000000120.pt.sha256   "<hex>  ckpt_000000120.pt" (sha256sum's format)

A save serialises in memory, writes the digest file (temp + fsync + rename), then the checkpoint
(temp + fsync + rename), then syncs the folder: a kill at any point leaves every earlier checkpoint
as it was, and at worst a digest without its checkpoint (ignored) or a temp file (removed at the
next start). A failed write (disk full, file-size limit) raises OSError and deletes nothing.

Loading a run folder takes the newest checkpoint that matches its digest and loads; a corrupt or
truncated newer one is skipped with a warning naming it (files from before digests existed are
taken if they load). Retention keeps the newest `keep` and the versions the caller protects (the
best by validation cost); the one just written, hashed from the bytes in memory, is the newest
intact one, so a run always keeps an intact checkpoint however its older files were damaged.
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

from common.errors import CheckpointError
from learner.runfiles import write_atomic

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


def _sync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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
    write_atomic(_digest_path(path), f"{digest}  {path.name}\n".encode())
    write_atomic(path, data)
    _sync_dir(directory)
    rotate(directory, keep, {version, *protect})
    return path


def rotate(directory: Path, keep: int, protect: set[int]) -> None:
    files = checkpoint_files(directory)
    keep_set = {p for p in files[-keep:]} | {p for p in files if version_of(p) in protect}
    for p in files:
        if p not in keep_set:
            p.unlink(missing_ok=True)
            _digest_path(p).unlink(missing_ok=True)
    for d in directory.glob(f"ckpt_*.pt{DIGEST}"):  # digests whose checkpoint never landed
        if not d.with_name(d.name[: -len(DIGEST)]).exists():
            d.unlink(missing_ok=True)


def verify(path: Path) -> str | None:
    """None when `path` matches its digest (or has none, from before digests); else what is wrong."""
    dp = _digest_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if not dp.exists():
        return None
    try:
        want = dp.read_text().split()[0]
    except (OSError, IndexError):
        return "its digest file is unreadable"
    if hashlib.sha256(data).hexdigest() != want:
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
