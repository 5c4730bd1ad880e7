"""Live sim-to-real drill end to end: `rover-gcs demo --effects` makes the SITL play a "real rover"
with a hidden 0.3 s command latency (the GCS does not know it); `rover-gcs diagnose` on the run's
contract pose log must rank latency first and select it. A large latency on purpose: in closed loop
the nominal fit absorbs a small one into tau_delta (docs/LIVE_DIAGNOSIS.md)."""
from pathlib import Path

import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.integration, pytest.mark.alone]

ROOT = Path(__file__).resolve().parents[1]
EFFECTS = ROOT / "config" / "effects" / "latency_0p3.yaml"


def test_live_latency_is_diagnosed(live_drills):
    demo, _, d = live_drills["latency"]
    assert demo["sitl_effects"] == str(EFFECTS)
    best = d["candidates"][0]
    assert best["effect"] == "latency" and best["significant"], [
        (c["effect"], c["shrink_pct"]) for c in d["candidates"]]
    # selected, and alone unless something stands beside it: on a slow phase of a shared machine
    # the RC transport's wall-clock jitter (`LIVE_DRILL_SPEEDUP` times as long in sim time) makes
    # the applied delay vary, and the diagnosis can pair the latency with a steering slew limit
    # (a varying delay looks like a delay plus smoothing; docs/LIVE_DIAGNOSIS.md)
    sel = {s["effect"]: s["params"] for s in d["selected"]}
    assert "latency" in sel and set(sel) <= {"latency", "steering_rate_limit"}, d["selected"]
    # hidden 0.3 s + the RC transport (a few ms of wall time, `LIVE_DRILL_SPEEDUP` times that
    # in sim time), minus what the nominal tau_delta absorbs (docs/LIVE_DIAGNOSIS.md)
    assert 0.2 < best["params"]["delay_s"] < 0.4 and 0.2 < sel["latency"]["delay_s"] < 0.4
    assert d["final"]["shrink_pct"] > 50
