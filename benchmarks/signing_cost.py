"""The cost of the learner's signature and the run tag on the largest message, the weights.

    python -m benchmarks.signing_cost [--checkpoint pretrained/kool-cvrp20] [--reps 15]

Per publication the learner encodes the weights, signs them (Ed25519 over their SHA-256,
common/wire/signing.py) and seals them with the run tag (HMAC-SHA256, common/wire/auth.py); each
actor opens the tag and verifies the signature. Prints the medians over `--reps`, one thread.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from common.config import config_from_dict
from common.machine import describe
from common.wire.auth import RunAuth
from common.wire.messages import WeightsMessage
from common.wire.signing import LearnerSigner, LearnerVerifier
from learner.checkpoint import load_checkpoint


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="pretrained/kool-cvrp20")
    ap.add_argument("--reps", type=int, default=15)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ck = load_checkpoint(args.checkpoint)
    cfg = config_from_dict(ck["config"])
    key = "qroute/run/weights"
    signer = LearnerSigner.new()
    verifier, auth = LearnerVerifier(signer.public_hex, "bench"), RunAuth(bytes(32))
    times: dict[str, list[float]] = {"encode": [], "sign": [], "seal": [], "open": [], "verify": []}

    def timed(name: str, f):  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        out = f()
        times[name].append(time.perf_counter() - t)
        return out

    for _ in range(args.reps):
        body = timed("encode", lambda: WeightsMessage("policy", 1, cfg.model_hash(), 0, ck["model"], True,
                                                      cfg.to_dict()).encode())
        signed = timed("sign", lambda: signer.sign(key, body))  # noqa: B023
        sealed = timed("seal", lambda: auth.seal(key, signed))  # noqa: B023
        opened = timed("open", lambda: auth.open(key, sealed))  # noqa: B023
        timed("verify", lambda: verifier.open(key, opened))  # noqa: B023
    print(describe())
    print(f"{args.checkpoint}: weights message of {len(body):,} bytes, medians of {args.reps}:")
    for name, xs in times.items():
        print(f"  {name:7s} {statistics.median(xs) * 1e3:7.2f} ms")


if __name__ == "__main__":
    main()
