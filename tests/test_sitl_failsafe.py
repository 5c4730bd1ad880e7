"""RC override path over real sockets: RC_OVERRIDE_TIME, radio failsafe + FS_ACTION timings
(in sim time, at --speedup 4), sysid filtering, release, out-of-range PWM clamping."""
from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from test_sitl_support import SitlProc, command, recv, set_interval

pytestmark = pytest.mark.integration
M = mavutil.mavlink
IGN = 65535
SPEEDUP = 4


@pytest.fixture
def sitl(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", str(SPEEDUP)], tmp_path)
    yield s
    code, out, err = s.stop()
    assert code == 0 and "handler_errors=0" in out, out + err


def ready(m):
    for mid in (36, 65, 0):  # SERVO_OUTPUT_RAW, RC_CHANNELS, HEARTBEAT at 40 Hz
        set_interval(m, mid, 40)  # the most ArduPilot allows at SCHED_LOOP_RATE 50
    m.set_mode("MANUAL")
    assert recv(m, "COMMAND_ACK", 5, lambda a: a.command == 176).result == 0
    assert command(m, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0


def override_and_time(m, ch1, ch3):
    """Send an override and a TIMESYNC request in one TCP segment: both are handled at the
    same boot time, so the TIMESYNC reply's tc1 is the override's receipt time."""
    ts1 = time.monotonic_ns()
    data = (m.mav.rc_channels_override_encode(1, 1, ch1, IGN, ch3, IGN, IGN, IGN, IGN, IGN)
            .pack(m.mav) + m.mav.timesync_encode(0, ts1).pack(m.mav))
    m.write(data)
    r = recv(m, "TIMESYNC", 5, lambda x: x.ts1 == ts1 and x.tc1 != 0)
    assert r is not None
    return r.tc1 * 1e-9


def drive(m, seconds, ch1=1700, ch3=1650):
    end = time.time() + seconds
    while time.time() < end:
        m.mav.rc_channels_override_send(1, 1, ch1, IGN, ch3, IGN, IGN, IGN, IGN, IGN)
        time.sleep(0.02)


def test_radio_failsafe_zeroes_then_hold(sitl):
    m = sitl.connect()
    ready(m)
    drive(m, 0.5)
    srv = recv(m, "SERVO_OUTPUT_RAW", 5, lambda s: s.servo3_raw > 1500)
    assert srv is not None and srv.servo1_raw > 1500
    t_last = override_and_time(m, 1700, 1650)  # sim time of the last override
    t_zero = t_hold = None
    saw_text = False
    hold_seen = False
    end = time.time() + 10
    while time.time() < end and t_hold is None:
        x = m.recv_match(type=["SERVO_OUTPUT_RAW", "HEARTBEAT", "STATUSTEXT"], blocking=True,
                         timeout=0.5)
        if x is None:
            continue
        kind = x.get_type()
        if kind == "STATUSTEXT" and x.text == "Radio Failsafe":
            saw_text = True
        elif kind == "HEARTBEAT" and x.get_srcSystem() == 1 and x.custom_mode == 4:
            hold_seen = True
            assert x.system_status == M.MAV_STATE_CRITICAL
        elif kind == "SERVO_OUTPUT_RAW":
            t = x.time_usec * 1e-6
            if t_zero is None and t > t_last and x.servo3_raw == 1500 and x.servo1_raw == 1500:
                t_zero = t
            if hold_seen:
                t_hold = t
    assert t_zero is not None and t_hold is not None
    assert t_zero - t_last == pytest.approx(0.5, rel=0.10)
    assert t_hold - t_last == pytest.approx(0.5 + 1.5, rel=0.10)
    assert saw_text or recv(m, "STATUSTEXT", 2, lambda s: s.text == "Radio Failsafe")
    # the RC input is re-read on the next autopilot loop (20 ms) after the overrides are cleared
    rc = recv(m, "RC_CHANNELS", 5, lambda r: r.time_boot_ms / 1000 > t_hold + 0.05)
    assert rc.chan1_raw == 1500 and rc.chan3_raw == 1500  # overrides cleared
    # new frames clear the failsafe; the mode is not restored
    drive(m, 0.2, ch1=1500, ch3=1500)
    assert recv(m, "STATUSTEXT", 5, lambda s: s.text == "Radio Failsafe Cleared")
    assert recv(m, "HEARTBEAT", 2, lambda h: h.get_srcSystem() == 1).custom_mode == 4


def test_override_timeout_per_channel(sitl):
    m = sitl.connect()
    ready(m)
    t_set = override_and_time(m, 1700, 1500)
    t_exp = None
    end = time.time() + 5.0 / SPEEDUP * 2 + 2
    while time.time() < end and t_exp is None:
        # keep the RC link alive with ch3 only; ch1 is "ignore" and must expire on its own
        m.mav.rc_channels_override_send(1, 1, IGN, IGN, 1500, IGN, IGN, IGN, IGN, IGN)
        for _ in range(20):
            x = m.recv_match(type="RC_CHANNELS", blocking=False)
            if x is None:
                break
            if x.time_boot_ms / 1000 > t_set + 0.1 and x.chan1_raw != 1700:
                t_exp = x.time_boot_ms / 1000
                break
        time.sleep(0.01)
    assert t_exp is not None
    assert t_exp - t_set == pytest.approx(3.0, rel=0.10)
    assert recv(m, "HEARTBEAT", 2, lambda h: h.get_srcSystem() == 1).custom_mode == 0


def test_sysid_filter_release_and_clamping(sitl):
    m = sitl.connect()
    other = sitl.connect(sysid=42, compid=1)
    ready(m)
    end = time.time() + 0.5
    while time.time() < end:
        other.mav.rc_channels_override_send(1, 1, 1900, IGN, 1900, IGN, IGN, IGN, IGN, IGN)
        m.mav.rc_channels_override_send(1, 1, IGN, IGN, 1500, IGN, IGN, IGN, IGN, IGN)
        time.sleep(0.02)
    rc = recv(m, "RC_CHANNELS", 5, lambda r: r.time_boot_ms > 500)
    assert rc.chan1_raw == 1500 and rc.chan3_raw == 1500  # sysid 42 is not SYSID_MYGCS
    drive(m, 0.3, ch1=2600, ch3=2400)  # out of range: clamped to RC MIN/MAX -> SERVO MAX
    rc = recv(m, "RC_CHANNELS", 5, lambda r: r.chan1_raw == 2600)
    assert rc.chan3_raw == 2400
    srv = recv(m, "SERVO_OUTPUT_RAW", 5, lambda s: s.servo1_raw != 1500)
    assert (srv.servo1_raw, srv.servo3_raw) == (1900, 1900)
    drive(m, 0.3, ch1=800, ch3=1500)
    srv = recv(m, "SERVO_OUTPUT_RAW", 5, lambda s: s.servo1_raw < 1500)
    assert srv.servo1_raw == 1100
    m.mav.rc_channels_override_send(1, 1, 0, IGN, IGN, IGN, IGN, IGN, IGN, IGN)  # release ch1
    rc = recv(m, "RC_CHANNELS", 5, lambda r: r.chan1_raw == 1500)
    assert rc is not None
