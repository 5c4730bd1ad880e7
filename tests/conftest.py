"""Shared test fixtures: repository paths and the default vehicle profile."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("ROVER_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def vehicle():
    from sitl_rover.vehicle import load_vehicle

    return load_vehicle("dcsc_rover")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.skip(f"shared/ not found at {SHARED}")
    return SHARED
