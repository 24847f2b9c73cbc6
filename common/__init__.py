"""What every qroute role shares: problems, the policy, quantum heads, config, wire formats."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def data_path(*parts: str) -> Path:
    """A file or folder of the data shipped with the package (common/data/, see its README):
    found through the package, so a non-editable install reads the same files."""
    return Path(str(files("common").joinpath("data", *parts)))
