"""Parameters can neither hang nor disarm the safety of rover-sitl: physical ranges and the
integrator-work bound wherever a value enters (profile YAML, .parm, PARAM_SET), refusals
answered as ArduPilot answers them, saving off the loop under a PARAM_SET flood, floods of
PARAM_REQUEST_LIST / COMMAND_LONG that leave the simulation at real time, SYSID_ENFORCE
(= MAV_OPTIONS bit 0) and the link-loss stop that FS_THR_ENABLE 0 cannot switch off."""
from __future__ import annotations

import subprocess
import time

import pytest
from pymavlink import mavutil

from rover_common.config import ConfigError, from_mapping
from rover_model.vehicle import VehicleParams, load_vehicle
from sitl_rover import autopilot as apm
from sitl_rover.params import ParamStore, build_specs
from sitl_rover.physics import MAX_SUBSTEPS_PER_STEP, RoverBody, worst_case_substeps
from test_sitl_support import SITL, SitlProc, command, recv, wait_boot_time

M = mavutil.mavlink
HANGERS = [("SIM_I_Z", 1e-30), ("SIM_M", 1e-30), ("SIM_C_ALPHA", 1e30), ("SIM_C_SIGMA", 1e30)]


@pytest.mark.parametrize("key,value", [("I_z", 1e-30), ("m", 1e-30), ("C_alpha", 1e30),
                                       ("C_sigma", 1e30), ("v_slip_min", 1e-30),
                                       ("steer_trim", 1e30)])
def test_profile_values_have_physical_ranges(key, value):
    d = {"name": "x", key: value}
    with pytest.raises(ConfigError, match=f"key '{key}'"):
        from_mapping(VehicleParams, d)


def test_integrator_work_is_bounded_for_any_in_range_parameters():
    v = load_vehicle()
    assert worst_case_substeps(v, 1 / 240) <= 2
    stiff = v.replace(C_sigma=1e5, m=0.01, v_slip_min=1e-3)
    assert worst_case_substeps(stiff, 1 / 240) > MAX_SUBSTEPS_PER_STEP
    body = RoverBody(stiff)
    t0 = time.perf_counter()
    for k in range(240):
        body.step(1500, 1900, k / 240, 1 / 240)
    assert time.perf_counter() - t0 < 1.0 and body.refused_steps == 240
    assert body.state[3:] == (0.0,) * 5


def test_link_loss_stop_survives_fs_thr_enable_0():
    p = ParamStore(build_specs(load_vehicle()))
    p.set("FS_THR_ENABLE", 0)
    p.set("RC_OVERRIDE_TIME", -1)  # overrides never time out: the radio timeout still stops
    ap = apm.Autopilot(p)
    ap.arm_disarm(1, apm.FORCE_ARM, 0.0)
    t = 0.0
    while t < 0.3:
        ap.handle_rc_override(255, [1700, 65535, 1800] + [65535] * 5 + [0] * 10, t)
        ap.update(t)
        t += 0.02
    assert ap.throttle > 0
    while t < 0.3 + 0.5 + 0.06:
        ap.update(t)
        t += 0.02
    assert ap.throttle == 0 and ap.steering == 0
    assert ap.output_pwm(apm.FN_THROTTLE, 0) == 1500


@pytest.mark.integration
def test_hanging_values_are_refused_over_param_set(tmp_path):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        m = s.connect()
        for name, value in HANGERS + [("SIM_C_SIGMA", 1e5), ("SYSID_MYGCS", 0),
                                      ("SERVO3_TRIM", 1600), ("SIM_THR_TRIM", 1400)]:
            m.mav.param_request_read_send(1, 1, name.encode(), -1)
            before = recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == name).param_value
            m.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
            t = recv(m, "STATUSTEXT", 5, lambda x: x.text == f"Param write denied ({name})")
            assert t is not None, name
            pv = recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == name)
            assert pv is not None and pv.param_value == before, name
        hb0 = recv(m, "HEARTBEAT", 3, lambda h: h.get_srcSystem() == 1)
        hb1 = recv(m, "HEARTBEAT", 3, lambda h: h.get_srcSystem() == 1)
        assert hb0 is not None and hb1 is not None
        m.close()
    finally:
        code, out, err = s.stop()
    assert code == 0 and "param_set_refused=8" in out and "Traceback" not in err
    # nothing refused reached the file: a restart comes up
    s2 = SitlProc(["--no-zenoh"], tmp_path, params=s.params, wipe=False)
    assert s2.stop()[0] == 0


@pytest.mark.integration
def test_too_stiff_profile_is_a_one_line_error(tmp_path):
    y = tmp_path / "stiff.yaml"
    y.write_text("vehicle:\n  name: stiff\n  m: 0.01\n  C_sigma: 100000\n  v_slip_min: 0.001\n")
    r = subprocess.run([SITL, "--vehicle", str(y), "--no-zenoh", "--tcp", "0", "--params",
                        str(tmp_path / "p.parm")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "too stiff" in r.stderr and "Traceback" not in r.stderr
    y.write_text("vehicle:\n  name: bad\n  I_z: 1.0e-30\n")
    r = subprocess.run([SITL, "--vehicle", str(y), "--no-zenoh", "--tcp", "0", "--params",
                        str(tmp_path / "p.parm")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "I_z" in r.stderr and "Traceback" not in r.stderr


def _heartbeat_gaps(m, seconds: float, send=None) -> float:
    """Largest wall gap between vehicle HEARTBEATs over `seconds`, flooding with `send()`."""
    last = time.monotonic()
    worst = 0.0
    end = last + seconds
    while time.monotonic() < end:
        if send is not None:
            send()
        while True:
            msg = m.recv_match(type="HEARTBEAT", blocking=False)
            if msg is None:
                break
            if msg.get_srcSystem() == 1:
                now = time.monotonic()
                worst = max(worst, now - last)
                last = now
    return max(worst, time.monotonic() - last)


class Flooder:
    """A raw non-blocking TCP client that keeps the SITL's input full: it sends a pre-packed
    burst whenever the socket takes it (what does not fit is not sent), throws away whatever
    comes back, and sleeps a millisecond between bursts, so that the flooder's own CPU does not
    decide the measurement on a loaded machine (the TCP window keeps the SITL's side full)."""

    def __init__(self, port: int, sysid: int = 255):
        import socket
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.sent = 0

    def pack(self, msgs) -> tuple[bytes, int]:
        return b"".join(m.pack(self.mav) for m in msgs), len(msgs)

    def send(self, packed: tuple[bytes, int]) -> None:
        data, n_msgs = packed
        try:
            n = self.sock.send(data)
            self.sent += n * n_msgs // max(len(data), 1)
        except (BlockingIOError, InterruptedError):
            pass
        try:
            while self.sock.recv(1 << 16):
                pass
        except (BlockingIOError, InterruptedError, ConnectionError):
            pass
        time.sleep(0.001)

    def close(self) -> None:
        self.sock.close()


@pytest.mark.integration
@pytest.mark.heavy
def test_param_set_flood_keeps_heartbeats_and_saves_last_value(tmp_path):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        watch = s.connect(sysid=250)
        fl = Flooder(s.tcp)
        batch = fl.pack([M.MAVLink_param_set_message(1, 1, b"FS_TIMEOUT", 1.0 + k / 100, 9)
                         for k in range(50)])
        gap = _heartbeat_gaps(watch, 4.0, lambda: fl.send(batch))
        assert fl.sent > 1000
        assert gap < 2.5, f"heartbeat gap {gap:.2f} s under a PARAM_SET flood of {fl.sent}"
        fl.close()
        # the flood's backlog drains (no echo for 1 s), then one more write must be the one kept
        quiet_end = time.monotonic() + 1.0
        deadline = time.monotonic() + 30
        while time.monotonic() < quiet_end and time.monotonic() < deadline:
            if watch.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1) is not None:
                quiet_end = time.monotonic() + 1.0
        watch.mav.param_set_send(1, 1, b"FS_TIMEOUT", 3.25, M.MAV_PARAM_TYPE_REAL32)
        # (sysid 250 is not SYSID_MYGCS, but without SYSID_ENFORCE ArduPilot takes its PARAM_SET)
        assert recv(watch, "PARAM_VALUE", 10, lambda p: p.param_id == "FS_TIMEOUT"
                    and p.param_value == 3.25) is not None
        watch.close()
    finally:
        code, out, err = s.stop()
    assert code == 0
    writes = int(out.split("param_writes=")[1].split()[0])
    assert 1 <= writes < fl.sent / 10, out  # coalesced
    assert "FS_TIMEOUT 3.25" in open(s.params).read()


@pytest.mark.integration
@pytest.mark.heavy
@pytest.mark.parametrize("kind", ["PARAM_REQUEST_LIST", "COMMAND_LONG"])
def test_request_floods_keep_real_time(tmp_path, kind):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        m = s.connect()
        fl = Flooder(s.tcp, sysid=200)
        if kind == "PARAM_REQUEST_LIST":
            batch = fl.pack([M.MAVLink_param_request_list_message(1, 1)] * 200)
        else:
            batch = fl.pack([M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                                            0, 0, 0, 0, 0, 0)] * 200)

        def flood():
            fl.send(batch)
        def rtf(send):
            b0, w0 = wait_boot_time(m), time.monotonic()
            gap = _heartbeat_gaps(m, 3.0, send)
            b1, w1 = wait_boot_time(m), time.monotonic()
            return (b1 - b0) / (w1 - w0), gap
        # side by side on this (shared, loaded) machine: the flood may cost a bounded slice
        calm, _ = rtf(None)
        flooded, gap = rtf(flood)
        assert flooded > 0.7 * min(calm, 1.0), f"real-time factor {flooded:.2f} under a {kind} " \
                                               f"flood, {calm:.2f} without"
        assert gap < 2.5 and fl.sent > 1000
        fl.close()
        m.close()
    finally:
        code, out, err = s.stop()
    assert code == 0 and "handler_errors=0" in out


@pytest.mark.integration
@pytest.mark.parametrize("how", ["SYSID_ENFORCE", "MAV_OPTIONS"])
def test_sysid_enforce_ignores_foreign_systems(tmp_path, how):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        gcs = s.connect()  # sysid 255 = SYSID_MYGCS
        gcs.mav.param_set_send(1, 1, how.encode(), 1, M.MAV_PARAM_TYPE_INT8)
        other = "MAV_OPTIONS" if how == "SYSID_ENFORCE" else "SYSID_ENFORCE"
        assert recv(gcs, "PARAM_VALUE", 5, lambda p: p.param_id == how) is not None
        gcs.mav.param_request_read_send(1, 1, other.encode(), -1)
        assert recv(gcs, "PARAM_VALUE", 5, lambda p: p.param_id == other).param_value == 1
        assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989).result == 0
        evil = s.connect(sysid=7)
        evil.mav.set_mode_send(1, 1, 4)
        assert command(evil, M.MAV_CMD_DO_SET_MODE, 1, 4, timeout=1.0) is None
        assert command(evil, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, timeout=1.0) is None
        for name, v in (("FS_THR_ENABLE", 0), ("SYSID_MYGCS", 7), ("MAV_GCS_SYSID", 7),
                        ("SYSID_ENFORCE", 0), ("MAV_OPTIONS", 0)):
            evil.mav.param_set_send(1, 1, name.encode(), v, M.MAV_PARAM_TYPE_REAL32)
        evil.mav.rc_channels_override_send(1, 1, 1900, 65535, 1900, *[65535] * 5)
        evil.mav.param_request_list_send(1, 1)
        assert recv(evil, "PARAM_VALUE", 1.5) is None  # its requests are dropped too
        for name, v in (("FS_THR_ENABLE", 1), ("SYSID_MYGCS", 255), ("SYSID_ENFORCE", 1)):
            gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
            assert recv(gcs, "PARAM_VALUE", 5, lambda p: p.param_id == name).param_value == v
        hb = recv(gcs, "HEARTBEAT", 3, lambda h: h.get_srcSystem() == 1)
        assert hb.custom_mode == 0 and hb.base_mode & 128  # still MANUAL and armed
        evil.close()
        gcs.close()
    finally:
        code, out, err = s.stop()
    assert code == 0
    assert int(out.split("sysid_rejected=")[1].split()[0]) >= 9, out
    assert "overrides=0" in out
