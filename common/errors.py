"""User-facing errors: one clear line and exit code 2 at the entry points."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence

log = logging.getLogger(__name__)

EXIT_USAGE = 2


class QrouteError(Exception):
    """An error caused by the user's input (file, config value, checkpoint); printed as one line."""


class InstanceError(QrouteError):
    """A malformed or inconsistent instance file."""


class ConfigError(QrouteError):
    """An unknown preset or a bad configuration value."""


class CheckpointError(QrouteError):
    """A missing or corrupt checkpoint."""


class InfeasibleSolution(QrouteError):
    """A solution that violates the problem's constraints."""


def require_positive(args: object, *names: str) -> None:
    """ConfigError naming the first option among `names` (attribute names) that is not > 0."""
    for name in names:
        if not getattr(args, name) > 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)!r}")


LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def setup_logging() -> None:
    """Every process's log lines: INFO and up, one format (entry points and study workers)."""
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)


def run_main(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Run an entry point, turning QrouteError into one line on stderr and exit code 2."""
    setup_logging()
    try:
        return main(argv)
    except QrouteError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
