"""Ship a trained run as a model: a slim checkpoint (configuration and weights) and a model card.

    python -m launch.export runs/RUN --name kool-cvrp20 [--out pretrained] [--command "..."] [--eval-num 1000]

Writes `OUT/NAME/ckpt_<version>.pt` with its `.sha256` (loadable wherever a checkpoint is taken:
`python -m launch.eval --checkpoint OUT/NAME ...`; it holds no optimizer or baseline state, so it
does not resume training), `OUT/NAME/README.md` (the model card) and `OUT/NAME/card.json`: the
command that trained it, the episodes and the training time (the sum of the run's epoch times)
with the machines the run recorded, its validation curve's last and best values, and its greedy
and augmented-greedy (8 symmetries) mean costs on `--eval-num` instances of the preset's
distribution, the instances `launch.eval --instances PRESET --num N --seed 0` draws.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from common.errors import ConfigError, run_main
from common.threads import set_threads
from evaluation.model_card import export


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launch.export", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run folder or checkpoint file")
    ap.add_argument("--name", required=True, help="the model's name (its folder under --out)")
    ap.add_argument("--out", type=Path, default=Path("pretrained"))
    ap.add_argument("--command", default=None, help="the command that trained the run (default: an equivalent one)")
    ap.add_argument("--eval-num", type=int, default=1000, help="instances for the card's figures (0: none)")
    ap.add_argument("--note", action="append", default=[], metavar="TEXT",
                    help="a line for the card that its figures cannot say (e.g. what ran beside the training)")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)
    if not args.name or "/" in args.name or args.name.startswith("."):
        raise ConfigError(f"--name must be a plain folder name, got {args.name!r}")
    if args.eval_num < 0:
        raise ConfigError("--eval-num must be >= 0")
    set_threads(args.threads)
    folder = export(args.run, args.name, args.out, args.command, args.eval_num, args.note)
    print((folder / "README.md").read_text())
    print(f"model in {folder}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
