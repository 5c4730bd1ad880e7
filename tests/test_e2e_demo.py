"""`rover-gcs demo` end to end: the three processes, the contracts-section-8 JSON, the run dir,
and no children left behind."""
import json
import subprocess
from pathlib import Path

import pytest

from rover_common.procs import command

pytestmark = [pytest.mark.e2e, pytest.mark.integration]

KEYS = {"rmse_lateral", "rmse_orientation", "rmse_estimate_xy", "duration_s", "speedup",
        "rc_overrides_sent", "mocap_frames", "tlog", "run_dir"}


SPEEDUP = 5
"""At 10x a shared VM's wall-clock stalls of a tenth of a second are a second of vehicle time:
the bridge's frames come late, the GCS holds for mocap silence (as it must) and sends fewer
overrides than the run has frames (seen on a slow phase: 61 overrides for 153 frames)."""


def test_demo_short_run(tmp_path):
    out = tmp_path / "demo.json"
    r = subprocess.run(command("rover-gcs", "demo", "--duration-s", "15", "--speedup", str(SPEEDUP), "--quiet",
                               "--runs", str(tmp_path / "runs"), "--json", str(out)),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    d = json.loads(out.read_text())
    assert KEYS <= set(d)
    assert d["speedup"] == SPEEDUP and d["duration_s"] == pytest.approx(15, abs=0.3)
    assert d["rmse_lateral"] < 0.15 and d["rmse_estimate_xy"] < 0.10
    # the bridge's stream is complete, and the GCS sent overrides for most of it: on a slow
    # phase of a shared machine its periodic tick comes late, and it sends one override per tick
    # (`gcs.live.loop`), never a burst of the missed ones; late frames can also make it hold for
    # mocap silence (vehicle time), as it must, but not for long
    assert d["mocap_frames"] >= 140 and d["rc_overrides_sent"] >= 0.6 * d["mocap_frames"], d
    assert d["hold_share"] < 0.25, d
    run = Path(d["run_dir"])
    for f in ("mavlink.tlog", "run.csv", "pose_log.csv", "summary.json", "events.log", "trajectory.png",
              "errors.png", "filter.png", "sitl.log", "bridge.log", "gcs.log", "demo.json"):
        assert (run / f).exists(), f
    assert "lateral RMSE" in r.stdout
    # every child was stopped: the SITL and the bridge printed their exit lines
    assert "rover-sitl exit" in (run / "sitl.log").read_text()
    assert "mocap-bridge final" in (run / "bridge.log").read_text()
