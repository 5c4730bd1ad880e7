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


LIVE_DRILL_PATH = "sine:amplitude=1.5,wavelength=5,length=38"


@pytest.fixture
def live_drill(tmp_path):
    """The live diagnosis drill: `rover-gcs demo` on clean mocap at 10x (extra demo arguments,
    e.g. ``--effects FILE``), then `rover-gcs diagnose` on the run's contract pose log.
    Returns (demo result dict, run dir, diagnosis result dict)."""
    import json
    import subprocess

    from gcs.live.procs import command

    def run(duration_s: float, *demo_args: str):
        demo_json = tmp_path / "demo.json"
        r = subprocess.run(command("rover-gcs", "demo", "--duration", str(duration_s),
                                   "--speedup", "10", "--quiet", "--disturbance", "clean",
                                   "--path", LIVE_DRILL_PATH, "--mocap-rate", "20",
                                   "--truth-hz", "20", *demo_args,
                                   "--runs", str(tmp_path / "runs"), "--json", str(demo_json)),
                           capture_output=True, text=True, timeout=150)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        demo = json.loads(demo_json.read_text())
        run_dir = Path(demo["run_dir"])
        diag_json = tmp_path / "diag.json"
        r = subprocess.run(command("rover-gcs", "diagnose", str(run_dir / "pose_log.csv"),
                                   "--quiet", "--json", str(diag_json)),
                           capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        return demo, run_dir, json.loads(diag_json.read_text())

    return run
