"""Where a run's Rerun data goes: a saved recording (the default), a viewer the user already runs,
a native viewer spawned here, or the web viewer served here; and how to open a saved recording."""

from __future__ import annotations

import contextlib
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError
from common.rerun_log import RECORDING_MAX_MB
from common.wire.session import free_port
from supervision.children import Child, wait_port
from supervision.watch import RunFailed

VIEWER_MODES = ("none", "save", "connect", "spawn", "serve")


@dataclass(frozen=True)
class ViewerOptions:
    """`mode`: none (log nothing), save (runs/<run>/recording*.rrd), connect (stream to
    `connect_url`), spawn (a native viewer started here), serve (the web viewer, bound to `bind`,
    on `web_port`); `max_mb`: the size limit of each role's saved recording (common/rerun_log.py)."""

    mode: str = "save"
    connect_url: str | None = None
    bind: str = "127.0.0.1"
    web_port: int = 9090
    max_mb: float = RECORDING_MAX_MB

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_mb) and self.max_mb > 0):
            raise ConfigError(f"--rerun-max-mb must be a positive number, got {self.max_mb}")
        if self.mode not in VIEWER_MODES:
            raise ValueError(f"viewer mode {self.mode!r} is not one of {', '.join(VIEWER_MODES)}")


def start_viewer(opts: ViewerOptions, log_dir: Path) -> tuple[Child | None, str, str | None]:
    """(viewer process or None, rerun mode for the roles, gRPC URL) for `opts`; the viewer's log in
    `log_dir`."""
    if opts.mode in ("none", "save"):
        return None, opts.mode, None
    if opts.mode == "connect":
        return None, "connect", opts.connect_url
    import rerun_cli

    binary = str(Path(rerun_cli.__file__).parent / "rerun")
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if opts.mode == "serve":
        argv = [binary, "--serve-web", "--bind", opts.bind, "--port", str(port), "--web-viewer-port",
                str(opts.web_port), "--hide-welcome-screen"]
        url = f"rerun+http://{'127.0.0.1' if opts.bind in ('0.0.0.0', '::') else opts.bind}:{port}/proxy"
    else:
        argv = [binary, "--port", str(port), "--hide-welcome-screen", "--expect-data-soon"]
    viewer = Child("viewer", argv, log_dir / "viewer.log")
    viewer.start()
    if not wait_port(port, 30.0, viewer):
        raise RunFailed(f"the Rerun viewer did not start (see {viewer.log_path}): {viewer.last_line()}")
    if opts.mode == "serve":
        print(f"web viewer: http://{opts.bind}:{opts.web_port}/?url={url}")
    return viewer, "connect", url


def keep_serving(viewer: Child | None, opts: ViewerOptions) -> None:
    """A served web viewer outlives the run until Ctrl-C."""
    if viewer is not None and opts.mode == "serve":
        print("the web viewer keeps serving; Ctrl-C to stop it")
        try:
            if viewer.proc is not None:
                viewer.proc.wait()
        except KeyboardInterrupt:
            viewer.stop()


def print_recording_hint(run_dir: Path, mode: str) -> None:
    """How to open the run's saved Rerun recording (one file per process, shown as one recording)."""
    if mode == "save" and any(Path(run_dir).glob("recording*.rrd")):
        bin_dir = Path(sys.executable).parent
        with contextlib.suppress(ValueError):
            bin_dir = bin_dir.relative_to(Path.cwd())
        qroute = str(bin_dir / "qroute") if (bin_dir / "qroute").exists() else "qroute"
        print(f"watch it: {qroute} view {run_dir}  (the same as: rerun {run_dir}/recording*.rrd)")
