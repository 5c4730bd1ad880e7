"""The hub between the control loop and the page, and the stall meter: pure, sub-second."""
from __future__ import annotations

import dataclasses
import time

import pytest

from gcs.live import supervisor as sup
from gcs.live.loop import LiveConfig, VehicleLoop
from gcs.live.stalls import StallMeter
from gcs.ui.hub import OPERATOR_HOLD, UiHub


def test_stall_meter_counts_gaps_longer_than_two_control_periods_of_vehicle_time():
    m = StallMeter(control_rate_hz=10.0, speedup=10.0)   # limit 0.02 s wall
    t = 0.0
    for gap in (0.002, 0.002, 0.27, 0.002, 0.05, 0.002):
        t += gap
        m.observe(t)
    s = m.summary()
    assert s["count"] == 2
    assert s["max_wall_s"] == pytest.approx(0.27)
    assert s["max_vehicle_s"] == pytest.approx(2.7)
    assert s["total_vehicle_s"] == pytest.approx(3.2)
    m.observe(t + 5.0, active=False)   # not driving: no stall
    m.observe(t + 5.001)
    assert m.summary()["count"] == 2


@pytest.fixture
def loop(tmp_path):   # a real (dry-run) VehicleLoop: its set-up takes a second or more
    lp = VehicleLoop("r1", LiveConfig(path="sine:amplitude=0.3,wavelength=8,length=10"), None, tmp_path,
                     None, dry_run=True, echo=False, plots=False)
    lp.start_driving()
    yield lp
    lp.finish()


@pytest.mark.integration
def test_commands_are_refused_not_blocked(loop):
    hub = UiHub(max_commands=2)
    hub.attach([loop])
    assert hub.submit("r1", "hold") == "queued"
    assert hub.submit("*", "hold") == "queued"
    assert hub.submit("r1", "hold").startswith("busy")       # bounded queue: refused at once
    assert hub.submit("r9", "hold").startswith("unknown rover")
    assert hub.submit("r1", "launch").startswith("unknown command")
    hub.service([loop], time.monotonic())
    assert loop.sv.action == "hold" and loop.sv.reason == OPERATOR_HOLD and loop.sv.latched
    assert loop.hold_events == 1                              # one hold, however often pressed
    snap = hub.latest["rovers"][0]
    assert snap["operator_hold"] and snap["pending"]["command"] == "hold"


@pytest.mark.integration
def test_resume_releases_only_an_operator_hold(loop):
    hub = UiHub()
    hub.attach([loop])
    fence = "geofence: estimate outside"
    loop.sv = dataclasses.replace(loop.sv, action="hold", reason=fence, latched=True)
    hub.submit("r1", "resume")
    hub.service([loop], time.monotonic())
    assert loop.sv.latched and loop.sv.reason == fence
    assert hub.log[-1][3].startswith("refused")
    loop.sv = sup.start(time.monotonic())
    hub.submit("r1", "hold")
    hub.service([loop], time.monotonic())
    hub.submit("r1", "resume")
    hub.service([loop], time.monotonic())
    assert not loop.sv.latched and loop.sv.action == "hold"   # the supervisor resumes on good frames


@pytest.mark.integration
def test_disarm_ends_that_rovers_run(loop):
    hub = UiHub()
    hub.attach([loop])
    hub.submit("r1", "disarm")
    hub.service([loop], time.monotonic())
    assert loop.phase == "finishing" and loop.exit_reason.startswith("operator DISARM")
    hub.submit("r1", "hold")
    hub.service([loop], time.monotonic())
    assert hub.log[-1][3].startswith("refused")
