"""`qroute`: one command for every entry point. `qroute SUBCOMMAND [options]` runs the same code
as the `python -m` module it names (which stays), with the same options; `qroute SUBCOMMAND
--help` lists them.
"""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

# subcommand -> (module whose main(argv) it runs, one line for `qroute --help`)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("launch.local", "train a preset: serial (--actors 0) or a learner and N actors on loopback"),
    "eval": ("launch.eval", "route instances (files, folders, a suite, a preset's draw) with a model; .sol files"),
    "validate": ("launch.validate", "each checkpoint of runs on a validation set: which one to export"),
    "export": ("launch.export", "turn a run into a shipped model: slim checkpoint, sha256, model card"),
    "view": ("launch.cli", "open a run's saved Rerun recording in the viewer"),
    "learner": ("learner.__main__", "the distributed learner alone (for runs across machines)"),
    "actor": ("actors.__main__", "one actor: sample episodes under the learner's newest weights"),
    "gateway": ("qpu_gateway.__main__", "the QPU gateway: pack quantum-head circuits onto a chip and run them"),
    "router": ("common.wire.router", "a Zenoh router the roles join in client mode (runs across machines)"),
    "plan": ("qpu_gateway.plan", "the gateway's placements of a layout on a chip, with their scores"),
    "study": ("experiments.compare_heads", "the paper's comparison: quantum against classical heads over seeds"),
    "haul-study": ("experiments.haul_study", "long hauls on dedicated trips (japan-proxy): with against without"),
    "qpu-study": ("experiments.qpu_study", "route cost against shots and noise on the gateway's sampled backend"),
    "hardware-episode": ("experiments.hardware_episode", "the paper's hardware experiment's setting, simulated"),
    "keys": ("common.wire.signing", "the learner's Ed25519 signing key pair"),
    "ids": ("common.wire.auth", "actors' identity files and the gateway's secret, from the run secret"),
    "certs": ("common.wire.pki", "a run's CA and mutual-TLS certificates for runs across machines"),
    "japan-data": ("common.vrp.japan", "rebuild the japan-proxy data set from GeoNames places"),
}


def usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: qroute SUBCOMMAND [options]   (qroute SUBCOMMAND --help: its options)", "",
             "Reinforcement-learning vehicle routing (SDVRP/CVRP) with quantum attention heads.", "",
             "subcommands (each the same as `python -m MODULE`):"]
    lines += [f"  {name:<{width}}  {line} ({_shown(mod) if name != 'view' else 'qroute view'})"
              for name, (mod, line) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def _shown(module: str) -> str:
    return module.removesuffix(".__main__")  # `python -m learner` runs learner/__main__.py


def view(argv: Sequence[str]) -> int:
    """`qroute view RUN_DIR [rerun options]`: the run's recording files, every process's, as one."""
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: qroute view RUN_DIR [rerun viewer options]\n\nOpens RUN_DIR/recording*.rrd (the learner's, "
              "the actors' and the gateway's parts of one recording) in the Rerun viewer.")
        return 0
    run = Path(argv[0])
    files = sorted(run.glob("recording*.rrd")) if run.is_dir() else [run] if run.is_file() else []
    if not files:
        print(f"error: no Rerun recording in {run} (recording*.rrd; was the run started with --no-rerun?)",
              file=sys.stderr)
        return 2
    binary = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    return subprocess.call([binary, *map(str, files), *argv[1:]])


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"error: no subcommand {name!r}; one of: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    if name == "view":
        return view(rest)
    from common.errors import run_main  # what `python -m MODULE` runs: one line and exit 2 on a QrouteError

    module = importlib.import_module(SUBCOMMANDS[name][0])
    return run_main(module.main, rest)


if __name__ == "__main__":
    raise SystemExit(main())
