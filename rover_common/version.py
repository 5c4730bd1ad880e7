"""The installed package's version, for every program's `--version`."""
from __future__ import annotations

from importlib import metadata

DIST = "rover-tracking"


def package_version() -> str:
    """The `rover-tracking` distribution's version (pyproject.toml), or 'unknown' uninstalled."""
    try:
        return metadata.version(DIST)
    except metadata.PackageNotFoundError:
        return "unknown"
