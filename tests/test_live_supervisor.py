"""Safety supervisor rules (pure): mocap silence on both clocks, covariance, geofence, heartbeat."""
import math

import pytest

from gcs.live import supervisor as sup


def lim(**kw):
    base = dict(mocap_timeout_s=1.0, max_pos_std_m=0.5, heartbeat_timeout_s=3.0, expected_speedup=1.0,
                min_wall_timeout_s=0.0, resume_after_s=0.3, min_heartbeat_wall_s=0.0,
                confirm_wall_s=0.0)
    base.update(kw)
    return sup.SafetyLimits(**base)


def feed(s, t0, t1, dt, wall0, speedup=1.0, valid=True):
    t = t0
    while t <= t1 + 1e-9:
        s = sup.on_frame(s, t, wall0 + (t - t0) / speedup, valid)
        s = sup.on_heartbeat(s, wall0 + (t - t0) / speedup)
        t += dt
    return s


def test_drives_while_frames_flow():
    L = lim()
    s = feed(sup.start(0.0), 0.0, 5.0, 0.1, 0.0)
    s, v = sup.check(s, 5.0, (0.0, 0.0), (1e-3, 1e-3), L)
    assert v.action == "drive" and not v.changed


def test_wall_silence_scaled_by_speedup():
    L = lim(expected_speedup=10.0)
    s = feed(sup.start(0.0), 0.0, 2.0, 0.1, 0.0, speedup=10.0)   # ends at wall 0.2
    s, v = sup.check(s, 0.2 + 0.09, None, None, L)                # 0.9 s vehicle time
    assert v.action == "drive"
    s, v = sup.check(s, 0.2 + 0.11, None, None, L)                # 1.1 s vehicle time
    assert v.action == "hold" and v.changed and "mocap silent" in v.reason


def test_invalid_frames_count_on_stamp_clock():
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s = feed(s, 1.1, 2.05, 0.1, 1.1, valid=False)   # frames keep coming, all invalid
    s, v = sup.check(s, 2.05, None, None, lim(mocap_timeout_s=5.0))
    assert v.action == "drive"          # 1.0 s of invalid frames < 5 s
    s, v = sup.check(s, 2.05, None, None, lim(mocap_timeout_s=0.9))
    assert v.action == "hold" and "mocap" in v.reason


def test_resume_after_good_frames():
    L = lim()
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.check(s, 2.5, None, None, L)
    assert v.action == "hold"
    s = feed(s, 2.5, 2.6, 0.1, 2.5)          # 0.1 s of good frames: not yet
    s, v = sup.check(s, 2.6, None, None, L)
    assert v.action == "hold"
    s = feed(s, 2.7, 3.0, 0.1, 2.7)
    s, v = sup.check(s, 3.0, None, None, L)
    assert v.action == "drive" and v.changed and v.reason.startswith("resumed")


def test_no_resume_when_disabled():
    L = lim(auto_resume=False)
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.check(s, 2.5, None, None, L)
    s = feed(s, 2.5, 5.0, 0.1, 2.5)
    s, v = sup.check(s, 5.0, None, None, L)
    assert v.action == "hold"


def test_covariance_hold_with_hysteresis():
    L = lim()
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.check(s, 1.0, (0, 0), (0.36, 0.01), L)      # std 0.6 m > 0.5
    assert v.action == "hold" and "covariance" in v.reason
    s = feed(s, 1.1, 2.0, 0.1, 1.1)
    s, v = sup.check(s, 2.0, (0, 0), (0.16, 0.01), L)      # 0.4 m: under limit, above half
    assert v.action == "hold"
    s, v = sup.check(s, 2.0, (0, 0), (0.04, 0.01), L)      # 0.2 m
    assert v.action == "drive"
    s, v = sup.check(s, 2.0, (0, 0), (math.nan, 0.01), L)
    assert v.action == "hold"


def test_geofence_latches():
    L = lim(geofence=(-1.0, 10.0, -2.0, 2.0))
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.check(s, 1.0, (5.0, 2.5), (1e-3, 1e-3), L)
    assert v.action == "hold" and v.reason.startswith("geofence") and s.latched
    s = feed(s, 1.1, 3.0, 0.1, 1.1)
    s, v = sup.check(s, 3.0, (5.0, 0.0), (1e-3, 1e-3), L)
    assert v.action == "hold"


def test_heartbeat_loss_stops():
    L = lim(expected_speedup=2.0)
    s = sup.start(0.0)
    s = sup.on_heartbeat(s, 0.0)
    s = sup.on_frame(s, 0.0, 1.4, True)
    s, v = sup.check(s, 1.4, None, None, L)
    assert v.action == "drive"
    s = sup.on_frame(s, 0.1, 1.6, True)
    s, v = sup.check(s, 1.6, None, None, L)   # 1.6 s wall * 2 = 3.2 s vehicle > 3
    assert v.action == "stop" and "heartbeat" in v.reason


def test_bad_geofence_rejected():
    with pytest.raises(ValueError):
        sup.SafetyLimits(geofence=(1.0, 0.0, 0.0, 1.0))


def test_heartbeat_wall_floor():
    L = lim(expected_speedup=10.0, min_heartbeat_wall_s=1.0)
    s = sup.on_heartbeat(sup.start(0.0), 0.0)
    s = sup.on_frame(s, 0.0, 0.9, True)
    s, v = sup.check(s, 0.9, None, None, L)      # 9 s vehicle time, but under the 1 s wall floor
    assert v.action == "drive"
    s = sup.on_frame(s, 0.1, 1.1, True)
    s, v = sup.check(s, 1.1, None, None, L)
    assert v.action == "stop"


def test_vehicle_clock_ignores_wall_stalls_but_catches_real_silence():
    L = lim(expected_speedup=10.0, mocap_clock="vehicle", wall_backstop_s=0.5)
    s = feed(sup.start(0.0), 0.0, 2.0, 0.1, 0.0, speedup=10.0)      # last frame t=2.0 at wall 0.2
    # the GCS was starved for 0.15 s wall (1.5 s "vehicle" by the wall), but telemetry says the
    # vehicle clock only reached 2.3 s: not silent
    s, v = sup.check(s, 0.35, None, None, L, vehicle_time_s=2.3)
    assert v.action == "drive"
    s, v = sup.check(s, 0.36, None, None, L, vehicle_time_s=3.05)   # 1.05 s of vehicle time
    assert v.action == "hold" and "vehicle time" in v.reason
    # no telemetry at all: the wall backstop still catches it
    s2 = feed(sup.start(0.0), 0.0, 2.0, 0.1, 0.0, speedup=10.0)
    s2 = sup.on_heartbeat(s2, 0.6)
    s2, v = sup.check(s2, 0.2 + 0.49, None, None, L, vehicle_time_s=2.0)
    assert v.action == "drive"
    s2, v = sup.check(s2, 0.2 + 0.51, None, None, L, vehicle_time_s=2.0)
    assert v.action == "hold"


def test_silence_needs_confirmation():
    L = lim(confirm_wall_s=0.03)
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.check(s, 2.1, None, None, L)
    assert v.action == "drive"                  # first sight: pending
    s = sup.on_frame(s, 1.1, 2.11, True)        # the late frame shows up: never held
    s, v = sup.check(s, 2.2, None, None, L)
    assert v.action == "drive"
    s, v = sup.check(s, 3.2, None, None, L)
    assert v.action == "drive"
    s, v = sup.check(s, 3.24, None, None, L)
    assert v.action == "hold"


def test_force_hold_counts_and_needs_fresh_good_frames():
    L = lim()
    s = feed(sup.start(0.0), 0.0, 2.0, 0.1, 0.0)
    s, v = sup.force_hold(s, 2.0, "watchdog: test")
    assert v.action == "hold" and v.changed and s.events[-1][1:] == ("hold", "watchdog: test")
    s, v2 = sup.force_hold(s, 2.05, "watchdog: test")
    assert not v2.changed                                   # one event per hold, not per call
    s, v = sup.check(s, 2.1, (0.0, 0.0), (1e-3, 1e-3), L)
    assert v.action == "hold"                               # no good run of frames since
    s = feed(s, 2.1, 2.6, 0.1, 2.1)
    s, v = sup.check(s, 2.6, (0.0, 0.0), (1e-3, 1e-3), L)
    assert v.action == "drive" and v.changed


def test_force_hold_latched_stays():
    L = lim()
    s = feed(sup.start(0.0), 0.0, 1.0, 0.1, 0.0)
    s, v = sup.force_hold(s, 1.0, "second publisher", latch=True)
    s = feed(s, 1.0, 3.0, 0.1, 1.0)
    s, v = sup.check(s, 3.0, (0.0, 0.0), (1e-3, 1e-3), L)
    assert v.action == "hold" and s.latched


def _wait(pred, timeout_s):
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def test_watchdog_holds_on_its_own_deadline_and_clears():
    """The data path is stuck (no valid frame is processed, nobody ticks): the watchdog thread
    still trips within its limit, sends neutral at the override rate, and clears afterwards."""
    import time

    L = lim(mocap_timeout_s=0.1, confirm_wall_s=0.0)
    now = time.monotonic()
    stamps = {"valid": now, "tick": now}
    sent, holds = [], []
    wd = sup.Watchdog(L, override_hz=50.0, last_valid_wall=lambda: stamps["valid"],
                      last_tick_wall=lambda: stamps["tick"], send_neutral=lambda: sent.append(time.monotonic()),
                      request_hold=lambda: holds.append(1), period_s=0.01, stall_s=10.0).start()
    try:
        t0 = time.monotonic()
        assert _wait(lambda: bool(wd.tripped), 2.0)
        waited = time.monotonic() - t0
        assert waited >= wd.silence_s * 0.9 and waited < wd.silence_s + 0.5
        assert "no valid mocap frame" in wd.tripped and holds == [1]
        assert _wait(lambda: len(sent) >= 5, 2.0)
        stamps["valid"] = time.monotonic() + 100.0          # frames flow again
        assert _wait(lambda: not wd.tripped, 1.0)
        assert wd.trips == 1 and [e[1] for e in wd.events] == ["trip", "clear"]
    finally:
        wd.stop()


def test_watchdog_trips_on_a_stalled_loop_and_survives_send_errors():
    import time

    L = lim(mocap_timeout_s=1.0)
    far = time.monotonic() + 1e6
    stamps = {"tick": time.monotonic()}

    def boom():
        raise OSError("link down")

    wd = sup.Watchdog(L, override_hz=10.0, last_valid_wall=lambda: far, last_tick_wall=lambda: stamps["tick"],
                      send_neutral=boom, request_hold=lambda: None, period_s=0.01, stall_s=0.1).start()
    try:
        assert _wait(lambda: bool(wd.tripped), 2.0) and "stalled" in wd.tripped
        assert _wait(lambda: wd.errors >= 1, 1.0) and wd._thread.is_alive()
    finally:
        wd.stop()
