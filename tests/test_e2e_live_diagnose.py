"""Live sim-to-real drill end to end: `rover-gcs demo --effects` makes the SITL play a "real rover"
with a hidden 0.3 s command latency (the GCS does not know it); `rover-gcs diagnose` on the run's
contract pose log must rank latency first and select it. A large latency on purpose: in closed loop
the nominal fit absorbs a small one into tau_delta (docs/LIVE_DIAGNOSIS.md)."""
import json
import subprocess
from pathlib import Path

import pytest

from gcs.live.procs import command

pytestmark = [pytest.mark.e2e, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[1]
EFFECTS = ROOT / "config" / "effects" / "latency_0p3.yaml"
PATH = "sine:amplitude=1.5,wavelength=5,length=38"


def test_live_latency_is_diagnosed(tmp_path):
    demo_json = tmp_path / "demo.json"
    r = subprocess.run(command("rover-gcs", "demo", "--duration", "60", "--speedup", "10", "--quiet",
                               "--disturbance", "clean", "--path", PATH, "--mocap-rate", "20",
                               "--truth-hz", "20", "--effects", str(EFFECTS),
                               "--runs", str(tmp_path / "runs"), "--json", str(demo_json)),
                       capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    demo = json.loads(demo_json.read_text())
    assert demo["sitl_effects"] == str(EFFECTS)
    run = Path(demo["run_dir"])
    diag_json = tmp_path / "diag.json"
    r = subprocess.run(command("rover-gcs", "diagnose", str(run / "pose_log.csv"), "--quiet",
                               "--json", str(diag_json)),
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    d = json.loads(diag_json.read_text())
    best = d["candidates"][0]
    assert best["effect"] == "latency" and best["significant"], [
        (c["effect"], c["shrink_pct"]) for c in d["candidates"]]
    assert [s["effect"] for s in d["selected"]][:1] == ["latency"]
    # hidden 0.3 s + the RC transport (~0.05 s of sim time at 10x), minus what the nominal
    # tau_delta absorbs: 0.314 s measured (docs/LIVE_DIAGNOSIS.md)
    assert 0.2 < best["params"]["delay_s"] < 0.4
    assert d["final"]["shrink_pct"] > 50
