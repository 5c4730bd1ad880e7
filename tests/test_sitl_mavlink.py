"""rover-sitl over real TCP sockets with pymavlink: heartbeat, parameters, modes, arming,
override driving (turn direction), commands, streams, persistence, corrupt parameter file."""
from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil

from test_sitl_support import SitlProc, command, recv, set_interval, wait_boot_time

pytestmark = pytest.mark.integration
M = mavutil.mavlink
IGN = 65535


@pytest.fixture
def sitl(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "5"], tmp_path)
    yield s
    code, out, err = s.stop()
    assert code == 0, err
    assert "rover-sitl exit" in out and "handler_errors=0" in out, out + err


def fetch_all_params(m, timeout=20.0):
    m.mav.param_request_list_send(1, 1)
    got, count = {}, None
    end = time.time() + timeout
    while time.time() < end:
        p = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if p is None:
            continue
        count = p.param_count
        got[p.param_index] = p
        if len(got) == count:
            break
    return got, count


def test_heartbeat_and_full_parameter_download(sitl):
    m = sitl.connect()
    hb = recv(m, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (10, 3, 3)
    assert hb.get_srcComponent() == 1
    assert hb.base_mode == 65 and hb.custom_mode == 0 and hb.system_status == 4
    got, count = fetch_all_params(m)
    assert count and len(got) == count and set(got) == set(range(count))
    names = {p.param_id: p for p in got.values()}
    for n in ("SYSID_MYGCS", "RC_OVERRIDE_TIME", "FS_TIMEOUT", "FS_ACTION", "RC1_TRIM",
              "SERVO1_FUNCTION", "SR0_POSITION", "ARMING_CHECK", "MODE_CH", "SIM_C_ALPHA"):
        assert n in names, n
    assert names["SYSID_MYGCS"].param_value == 255 and names["SYSID_MYGCS"].param_type == 4
    assert names["RC_OVERRIDE_TIME"].param_value == pytest.approx(3.0)
    assert names["FS_TIMEOUT"].param_type == 9
    # read by name echoes index -1 (65535); unknown name gets no reply
    m.mav.param_request_read_send(1, 1, b"FS_ACTION", -1)
    r = recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "FS_ACTION")
    assert r.param_index == 65535 and r.param_value == 2 and r.param_count == count
    m.mav.param_request_read_send(1, 1, b"", 3)
    r = recv(m, "PARAM_VALUE", 5, lambda p: p.param_index == 3)
    assert r.param_id == got[3].param_id
    m.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    assert recv(m, "PARAM_VALUE", 1.0, lambda p: p.param_id == "NO_SUCH_PARAM") is None


def test_param_set_broadcast_and_persistence(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "5"], tmp_path)
    try:
        a, b = s.connect(), s.connect(sysid=254)
        a.mav.param_set_send(1, 1, b"FS_TIMEOUT", 2.25, M.MAV_PARAM_TYPE_REAL32)
        for c in (a, b):  # broadcast to every channel with index 65535
            r = recv(c, "PARAM_VALUE", 5, lambda p: p.param_id == "FS_TIMEOUT")
            assert r is not None and r.param_value == pytest.approx(2.25)
            assert r.param_index == 65535
        a.mav.param_set_send(1, 1, b"SIM_RATE_HZ", 100, M.MAV_PARAM_TYPE_REAL32)
        t = recv(a, "STATUSTEXT", 5, lambda x: "denied" in x.text)
        assert t.text == "Param write denied (SIM_RATE_HZ)"
        a.mav.param_set_send(1, 1, b"MAV_GCS_SYSID", 250, M.MAV_PARAM_TYPE_INT16)  # alias
        assert recv(a, "PARAM_VALUE", 5, lambda p: p.param_id == "MAV_GCS_SYSID").param_value \
            == 250
    finally:
        code, out, _ = s.stop()
    assert code == 0
    s2 = SitlProc(["--no-zenoh"], tmp_path, params=s.params, wipe=False)
    try:
        m = s2.connect()
        m.mav.param_request_read_send(1, 1, b"FS_TIMEOUT", -1)
        assert recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "FS_TIMEOUT").param_value \
            == pytest.approx(2.25)
        m.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        assert recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "SYSID_MYGCS").param_value \
            == 250
    finally:
        assert s2.stop()[0] == 0


def test_bad_parameter_file_lines_are_named_rejections(tmp_path):
    """A bad line (not a number, a stiff SIM_* value that would stall the loop) is named on
    stderr and counted; that parameter keeps its default and the vehicle starts."""
    bad = tmp_path / "bad.parm"
    bad.write_text("FS_TIMEOUT 2.5\nRC1_MIN elevenhundred\nSIM_C_SIGMA 1e30\nSIM_I_Z 1e-30\n"
                   "SERVO3_TRIM 1600\n")
    s = SitlProc(["--no-zenoh"], tmp_path, params=str(bad), wipe=False)
    try:
        m = s.connect()
        m.mav.param_request_read_send(1, 1, b"SIM_C_SIGMA", -1)
        pv = recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "SIM_C_SIGMA")
        assert pv is not None and pv.param_value == pytest.approx(2.3854, rel=1e-6)
        m.mav.param_request_read_send(1, 1, b"FS_TIMEOUT", -1)
        pv = recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "FS_TIMEOUT")
        assert pv is not None and pv.param_value == pytest.approx(2.5)
    finally:
        code, out, err = s.stop()
    assert code == 0
    assert f"{bad}:2: value of RC1_MIN is not a number" in err
    assert f"{bad}:3: SIM_C_SIGMA 1e30 refused" in err and f"{bad}:4: SIM_I_Z 1e-30 refused" in err
    assert f"{bad}:5: SERVO3_TRIM 1600 refused (throttle servo" in err
    assert "param_file_rejected=4" in out and "Traceback" not in err


def test_manual_arm_drive_turns_right(sitl):
    m = sitl.connect()
    set_interval(m, 32, 20)  # LOCAL_POSITION_NED
    set_interval(m, 30, 20)  # ATTITUDE
    m.set_mode("MANUAL")
    assert recv(m, "COMMAND_ACK", 5, lambda a: a.command == 176).result == 0
    ack = command(m, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == 0
    assert recv(m, "STATUSTEXT", 5, lambda t: t.text == "Throttle armed") is not None
    hb = recv(m, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1 and h.base_mode & 128)
    assert hb.base_mode == 193
    att0 = recv(m, "ATTITUDE", 5)
    lp0 = recv(m, "LOCAL_POSITION_NED", 5)
    end = time.time() + 2.0  # 10 s of sim time at speedup 5
    while time.time() < end:  # steering above trim: ArduPilot steers right
        m.mav.rc_channels_override_send(1, 1, 1700, IGN, 1650, IGN, IGN, IGN, IGN, IGN)
        time.sleep(0.02)
    m.recv_match(type="ATTITUDE")  # drain
    lp1 = recv(m, "LOCAL_POSITION_NED", 5, lambda p: p.time_boot_ms > lp0.time_boot_ms + 5000)
    att1 = recv(m, "ATTITUDE", 5, lambda a: a.time_boot_ms > att0.time_boot_ms + 5000)
    assert math.hypot(lp1.x - lp0.x, lp1.y - lp0.y) > 0.5
    assert att1.yawspeed > 0.05  # NED yaw rate positive: clockwise seen from above
    # started facing east (yaw_ned = pi/2); a right turn heads south: yaw_ned increases
    assert att0.yaw == pytest.approx(math.pi / 2, abs=0.05)
    vfr = recv(m, "VFR_HUD", 5)
    assert vfr.throttle > 0
    srv = recv(m, "SERVO_OUTPUT_RAW", 5)
    assert srv.servo1_raw > 1500 and srv.servo3_raw > 1500
    rc = recv(m, "RC_CHANNELS", 5)
    assert rc.chan1_raw == 1700 and rc.chan3_raw == 1650
    ack = command(m, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == 0


def test_commands_one_ack_each_and_answers(sitl):
    m = sitl.connect()
    # unknown command: exactly one UNSUPPORTED ack
    m.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    acks = []
    end = time.time() + 1.5
    while time.time() < end:
        a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if a is not None:
            acks.append(a)
    assert [(a.command, a.result) for a in acks] == [(31999, 3)]
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    # a mode the firmware refuses here (AUTO without a mission) is refused properly
    a = command(m, M.MAV_CMD_DO_SET_MODE, 1, 10)
    assert a.result == M.MAV_RESULT_FAILED
    assert recv(m, "STATUSTEXT", 5, lambda t: t.text == "Flight mode change failed")
    assert command(m, M.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
    assert recv(m, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1 and h.custom_mode == 4)
    # SET_MODE (no ack) back to MANUAL
    m.mav.set_mode_send(1, 1, 0)
    assert recv(m, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1 and h.custom_mode == 0)
    assert command(m, M.MAV_CMD_GET_HOME_POSITION).result == 0
    home = recv(m, "HOME_POSITION", 5)
    assert home.latitude == pytest.approx(-35.363261e7, abs=2)
    assert command(m, M.MAV_CMD_REQUEST_MESSAGE, 148).result == 0
    av = recv(m, "AUTOPILOT_VERSION", 5)
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert command(m, M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_FAILED
    assert command(m, M.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 1000).result == M.MAV_RESULT_DENIED
    assert command(m, M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 100000).result == \
        M.MAV_RESULT_DENIED
    m.mav.mission_request_list_send(1, 1, 0)
    mc = recv(m, "MISSION_COUNT", 5)
    assert mc.count == 0 and mc.target_system == 255
    # MAVFTP gets a NAK at once
    payload = [0] * 251
    payload[0], payload[3] = 7, 4  # seq 7, OpenFileRO
    m.mav.file_transfer_protocol_send(0, 1, 1, payload)
    ftp = recv(m, "FILE_TRANSFER_PROTOCOL", 5)
    assert ftp.payload[3] == 129 and ftp.payload[5] == 4 and ftp.payload[0] == 8
    # TIMESYNC: tc1 is the boot clock in ns, ts1 echoed
    t1 = wait_boot_time(m)
    t2 = wait_boot_time(m)
    assert 0 < t1 <= t2
    st = recv(m, "SYSTEM_TIME", 5)
    assert st.time_unix_usec > 1.6e15 and st.time_boot_ms > 0


def test_stream_rates_request_data_stream_and_interval(sitl):
    m = sitl.connect()

    def rate(msg_type, seconds=1.0):
        n, t0, t1 = 0, None, None
        end = time.time() + seconds
        while time.time() < end:
            x = m.recv_match(type=msg_type, blocking=True, timeout=0.1)
            if x is not None:
                tb = x.time_boot_ms
                t0 = tb if t0 is None else t0
                t1 = tb
                n += 1
        return (n - 1) / ((t1 - t0) / 1000.0) if n > 1 and t1 > t0 else 0.0
    assert rate("ATTITUDE") == pytest.approx(1.0, rel=0.25)  # Rover default 1 Hz
    m.mav.request_data_stream_send(1, 1, 0, 4, 1)  # MAVProxy: every group at 4 Hz
    wait_boot_time(m)   # answered after the request was handled: what follows is at the new rate
    assert rate("ATTITUDE") == pytest.approx(4.0, rel=0.15)
    set_interval(m, 30, 25)
    assert rate("ATTITUDE") == pytest.approx(25.0, rel=0.15)
    assert command(m, M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1).result == 0
    time.sleep(0.3)
    assert m.recv_match(type="ATTITUDE", blocking=True, timeout=1.0) is None
    for t in ("SYS_STATUS", "GLOBAL_POSITION_INT", "VFR_HUD", "RC_CHANNELS",
              "SERVO_OUTPUT_RAW", "SYSTEM_TIME", "GPS_RAW_INT", "LOCAL_POSITION_NED"):
        assert recv(m, t, 5) is not None, t
