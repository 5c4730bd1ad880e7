"""`rover-gcs simulate` end to end on the independent reference vectors."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.integration
def test_simulate_matches_reference(tmp_path, shared_dir):
    src = shared_dir / "reference/model_vectors/vector22.csv"
    out = tmp_path / "out.csv"
    js = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(src), "-o", str(out),
                        "--json", str(js)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    got = np.genfromtxt(out, delimiter=",", names=True)
    ref = np.genfromtxt(src, delimiter=",", names=True)
    assert got.dtype.names == ("t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "steer", "wheel_speed")
    m = ref["t"] <= 20
    assert np.hypot(got["x"] - ref["x"], got["y"] - ref["y"])[m].max() < 3e-3
    assert np.abs(got["vx"] - ref["vx"])[m].max() < 1e-3
    assert json.loads(js.read_text())["rows"] == len(ref)


@pytest.mark.integration
def test_simulate_rejects_malformed(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,steer_pwm,throttle_pwm\n0,1500,1600\n1,abc,1600\n")
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(bad), "-o",
                        str(tmp_path / "o.csv")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "bad.csv:3: column 2 (steer_pwm)" in r.stderr
