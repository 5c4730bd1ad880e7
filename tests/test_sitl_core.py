"""Unit tests of the SITL's pure parts: ArduPilot RC mapping, overrides, failsafes, arming,
modes, the parameter table and file, the physics wrapper (latency) and determinism."""
from __future__ import annotations

import math

import pytest

from sitl_rover import autopilot as apm
from sitl_rover.autopilot import Autopilot, pwm_from_angle, pwm_to_angle_dz_trim
from rover_model.effects import Effects
from sitl_rover.params import ParamFileError, ParamStore, build_specs, vehicle_from_params
from sitl_rover.physics import RoverBody
from sitl_rover.sim import Sitl, SitlConfig
from rover_model.vehicle import load_vehicle

IGN = 65535
DT = 1 / 240


def store(tmp_path=None):
    return ParamStore(build_specs(load_vehicle()), None if tmp_path is None
                      else tmp_path / "p.parm")


def ovr(ap, now, ch1=IGN, ch3=IGN, sysid=255, rest=None):
    chans = [ch1, IGN, ch3, IGN, IGN, IGN, IGN, IGN] + (rest or [0] * 10)
    return ap.handle_rc_override(sysid, chans, now)


def run(ap, t0, t1, feed=None):
    """Step the autopilot from t0 to t1; feed(t) is called before each update."""
    t = t0
    while t < t1 - 1e-9:
        if feed:
            feed(t)
        ap.update(t)
        t += DT
    return t


def test_pwm_to_angle_matches_ardupilot_examples():
    # reference 3.3: rc 3 1600 -> 18.9 %, rc 1 1600 -> 851 with MIN 1100 TRIM 1500 MAX 1900 DZ 30
    assert pwm_to_angle_dz_trim(1600, 1100, 1500, 1900, 30, False, 100) == 18
    assert pwm_to_angle_dz_trim(1600, 1100, 1500, 1900, 30, False, 4500) == 851
    assert pwm_to_angle_dz_trim(1520, 1100, 1500, 1900, 30, False, 4500) == 0  # dead zone
    assert pwm_to_angle_dz_trim(3000, 1100, 1500, 1900, 30, False, 4500) == 4500  # clamped
    assert pwm_to_angle_dz_trim(200, 1100, 1500, 1900, 30, False, 4500) == -4500
    # values >= 32768 wrap to a negative int16 in ArduPilot and clamp to MIN
    assert pwm_to_angle_dz_trim(60000, 1100, 1500, 1900, 30, False, 4500) == -4500
    assert pwm_to_angle_dz_trim(1600, 1100, 1500, 1900, 30, True, 4500) == -851
    assert pwm_from_angle(4500, 1100, 1500, 1900, False, 4500) == 1900
    assert pwm_from_angle(-4500, 1100, 1500, 1900, False, 4500) == 1100
    assert pwm_from_angle(-100, 1100, 1500, 1900, False, 100) == 1100


def test_manual_mapping_trim_when_disarmed_and_clamped():
    ap = Autopilot(store())
    ovr(ap, 0.0, ch1=1700, ch3=1700)
    ap.update(0.0)
    assert ap.servo[2] == 1500 and ap.servo[0] == 1500  # disarmed: trim outputs
    assert ap.arm_disarm(1, 0, 0.0) == apm.FAILED  # throttle not neutral
    assert any("not neutral" in t for _, t in ap.texts)
    ovr(ap, 0.01, ch1=1500, ch3=1500)
    ap.update(0.01)
    assert ap.arm_disarm(1, 0, 0.01) == apm.ACCEPTED
    assert (apm.SEV_INFO, "Throttle armed") in ap.texts
    ovr(ap, 0.02, ch1=1700, ch3=1700)
    ap.update(0.02)
    assert ap.servo[0] == 1500 + int(int(4500 * 170 / 370) * 400 / 4500)
    assert ap.servo[2] == 1500 + int(int(100 * 170 / 370) * 400 / 100)
    ovr(ap, 0.03, ch1=2500, ch3=900 + 50)  # out of range: clamped to RC MIN/MAX
    ap.update(0.03)
    assert ap.servo[0] == 1900 and ap.servo[2] == 1100
    assert ap.radio_in[0] == 2500  # RC_CHANNELS reports the raw override


def test_override_ignore_release_and_channels_9_16():
    ap = Autopilot(store())
    ovr(ap, 0.0, ch1=1600, rest=[0, 1234, 0, 0, 0, 0, 0, 0, 7, 7])
    ap.update(0.0)
    assert ap.radio_in[0] == 1600 and ap.radio_in[9] == 1234
    ovr(ap, 0.1)  # 65535 on 1-8, 0 on 9-16: ignore -> values kept
    ap.update(0.1)
    assert ap.radio_in[0] == 1600 and ap.radio_in[9] == 1234
    ovr(ap, 0.2, ch1=0, rest=[0, 65534, 0, 0, 0, 0, 0, 0, 0, 0])  # release
    ap.update(0.2)
    assert ap.radio_in[0] == 1500 and ap.radio_in[9] == 1500
    assert ap.override[16 - 1] == 0  # ch17/18 ignored entirely


def test_override_from_other_sysid_ignored():
    ap = Autopilot(store())
    assert not ovr(ap, 0.0, ch1=1800, sysid=1)
    ap.update(0.0)
    assert ap.radio_in[0] == 1500 and ap.overrides_rejected == 1


def test_override_timeout_per_channel():
    p = store()
    p.set("FS_THR_ENABLE", 0)
    ap = Autopilot(p)
    ovr(ap, 0.0, ch1=1700, ch3=1600)

    def feed(t):  # keep refreshing ch3 only
        ovr(ap, t, ch3=1600)
    t = run(ap, 0.0, 2.99, feed)
    assert ap.radio_in[0] == 1700
    run(ap, t, 3.01, feed)
    assert ap.radio_in[0] == 1500 and ap.radio_in[2] == 1600
    p.set("RC_OVERRIDE_TIME", -1)
    ovr(ap, 10.0, ch1=1700)
    ap.update(100.0)
    assert ap.radio_in[0] == 1700
    p.set("RC_OVERRIDE_TIME", 0)
    ap.update(100.0)
    assert ap.radio_in[0] == 1500


def test_radio_failsafe_timing_and_hold():
    ap = Autopilot(store())
    ovr(ap, 0.0, ch1=1500, ch3=1500)
    ap.update(0.0)
    assert ap.arm_disarm(1, 0, 0.0) == apm.ACCEPTED
    t = run(ap, 0.0, 1.0, lambda t: ovr(ap, t, ch1=1700, ch3=1700))
    last = t - DT
    assert ap.servo[2] > 1500
    texts0 = len(ap.texts)
    zero_t = hold_t = None
    while t < last + 3.0:
        ap.update(t)
        if zero_t is None and ap.servo[2] == 1500:
            zero_t = t
        if hold_t is None and ap.mode == apm.HOLD:
            hold_t = t
        t += DT
    assert zero_t - last == pytest.approx(0.5, abs=2 * DT)
    assert hold_t - last == pytest.approx(0.5 + 1.5, abs=2 * DT)
    assert (apm.SEV_WARNING, "Radio Failsafe") in ap.texts[texts0:]
    assert ap.override == [0] * 16  # cleared
    assert ap.system_status() == apm.STATE_CRITICAL
    ovr(ap, t, ch3=1500)
    ap.update(t)
    assert (apm.SEV_INFO, "Radio Failsafe Cleared") in ap.texts
    assert ap.mode == apm.HOLD  # not restored


def test_no_failsafe_before_first_rc_frame_and_fs_disabled():
    ap = Autopilot(store())
    run(ap, 0.0, 5.0)
    assert ap.mode == apm.MANUAL and ap.fs_bits == 0


def test_modes_and_heartbeat_fields():
    ap = Autopilot(store())
    assert ap.base_mode() == 65 and ap.system_status() == apm.STATE_ACTIVE
    assert ap.set_mode(apm.HOLD)
    assert ap.base_mode() == 1 and ap.system_status() == apm.STATE_STANDBY
    assert ap.set_mode(15) and ap.base_mode() == 9  # GUIDED: accepted (stops), guided flag
    assert ap.set_mode(7) and ap.base_mode() == 1    # SIMPLE: no manual-input flag
    assert not ap.set_mode(10)  # AUTO without a mission: refused, as the firmware does
    assert (apm.SEV_WARNING, "Flight mode change failed") in ap.texts
    assert ap.set_mode(apm.HOLD)
    assert not ap.set_mode(2)  # LEARNING: no longer a Rover mode
    assert (apm.SEV_WARNING, "No such mode 2") in ap.texts
    assert ap.set_mode(apm.MANUAL)
    ovr(ap, 0.0, ch1=1500, ch3=1500)
    ap.update(0.0)
    assert ap.arm_disarm(1, 0, 0.0) == apm.ACCEPTED and ap.base_mode() == 193
    assert ap.arm_disarm(1, 0, 0.0) == apm.ACCEPTED  # already armed
    assert ap.arm_disarm(0, 0, 0.0) == apm.ACCEPTED
    assert ap.arm_disarm(0, 0, 0.0) == apm.ACCEPTED  # already disarmed: ACCEPTED, as ArduPilot
    assert ap.arm_disarm(3, 0, 0.0) == apm.UNSUPPORTED


def test_prearm_rc_calibration_and_force():
    p = store()
    p.set("RC3_MIN", 1400)
    ap = Autopilot(p)
    assert ap.arm_disarm(1, 0, 0.0) == apm.FAILED
    assert (apm.SEV_CRITICAL, "PreArm: Throttle radio min too high") in ap.texts
    assert ap.arm_disarm(1, 2989, 0.0) == apm.ACCEPTED


def test_mode_switch_with_debounce():
    p = store()
    p.set("MODE4", 4)  # 1491..1620 -> HOLD
    ap = Autopilot(p)
    feed = lambda t: ap.handle_rc_override(255, [IGN] * 7 + [1550] + [0] * 10, t)  # noqa
    t = run(ap, 0.0, 0.15, feed)
    assert ap.mode == apm.MANUAL
    run(ap, t, 0.3, feed)
    assert ap.mode == apm.HOLD


def test_param_file_roundtrip_and_corrupt(tmp_path):
    s = store(tmp_path)
    s.set("FS_TIMEOUT", 2.5)
    s.set("SYSID_MYGCS", 254)
    s.save()
    s2 = store(tmp_path)
    assert s2.load() == 2
    assert s2["FS_TIMEOUT"] == pytest.approx(2.5) and s2["SYSID_MYGCS"] == 254
    # a bad line is a named, counted rejection; the parameter keeps its default, the rest load
    (tmp_path / "p.parm").write_text("FS_TIMEOUT 2.5\nSYSID_MYGCS banana\nJUSTONEWORD\n"
                                     "SYSID_MYGCS 0\nRC1_MIN inf\n")
    s3 = store(tmp_path)
    assert s3.load() == 1 and s3["FS_TIMEOUT"] == pytest.approx(2.5)
    assert s3["SYSID_MYGCS"] == 255 and s3["RC1_MIN"] == 1100
    rej = s3.rejected_in_file
    assert len(rej) == 4
    assert "p.parm:2: value of SYSID_MYGCS is not a number" in rej[0]
    assert ":3: expected 'NAME VALUE'" in rej[1]
    assert ":4: SYSID_MYGCS 0 refused (SYSID_MYGCS must be 1..255" in rej[2]
    assert ":5: value of RC1_MIN is not finite" in rej[3]
    (tmp_path / "p.parm").write_bytes(b"\xff\xfe\x00garbage\nFS_TIMEOUT 2\n")
    s4 = store(tmp_path)
    assert s4.load() == 1 and len(s4.rejected_in_file) == 1
    (tmp_path / "d.parm").mkdir()
    with pytest.raises(ParamFileError):
        ParamStore(build_specs(load_vehicle()), tmp_path / "d.parm").load()


def test_param_types_and_aliases():
    s = store()
    s.set("MAV_GCS_SYSID", 200)  # the 4.7 name is the same value
    assert s["SYSID_MYGCS"] == 200 and s["MAV_GCS_SYSID"] == 200
    s.set("SYSID_MYGCS", 255)
    assert s["MAV_GCS_SYSID"] == 255
    assert s.resolve("MAV1_EXTRA1") == "SR0_EXTRA1"
    assert s.set("RC1_MIN", 1000.6) == 1001.0
    assert s.set("MODE1", 1000) == 127.0  # INT8 saturates
    names = [p.name for p in s.specs]
    assert names == sorted(names) and len(set(names)) == len(names)
    for n in ("ARMING_CHECK", "MODE_CH", "SYSID_MYGCS", "RC1_MIN", "SERVO3_FUNCTION",
              "FS_ACTION", "FS_TIMEOUT", "RC_OVERRIDE_TIME", "SR0_EXTRA1", "FRAME_CLASS",
              "INITIAL_MODE", "SIM_C_ALPHA", "SIM_TAU_OMEGA"):
        assert n in s.index
    assert all(len(n) <= 16 for n in names)


def test_sim_params_change_the_model():
    v = load_vehicle()
    s = ParamStore(build_specs(v))
    assert vehicle_from_params(v, s) == v  # unchanged: the profile's exact values
    s.set("SIM_MU", 5.0)
    assert vehicle_from_params(v, s).mu == 5.0


def test_latency_effect_delays_commands_exactly():
    v = load_vehicle()
    a = RoverBody(v)
    b = RoverBody(v, Effects(delay_s=0.1))
    xa, xb = [], []
    for k in range(480):
        t = k * DT
        u = 1650.0 if t >= 0.5 else 1500.0
        xa.append(a.step(1500, u, t, DT))
        xb.append(b.step(1500, u, t, DT))
    # b is a shifted by 0.1 s = 24 steps
    for k in range(200, 470):
        assert xb[k][3] == pytest.approx(xa[k - 24][3], abs=1e-9)


def test_real_car_effects_in_the_body_match_simulate_log():
    import numpy as np

    from rover_model.dynamics import simulate_log

    v = load_vehicle()
    eff = Effects(delta_left_max_rad=0.2, delta_right_max_rad=0.3, trim_offset_rad=0.01,
                  mu_front=0.02, mu_rear=0.03, shape_c=1.3, lag_s=0.1, v_free_mps=0.4,
                  delay_s=0.05)
    body = RoverBody(v, eff)
    t = np.arange(720) * DT
    u = np.stack([np.where(t < 1.0, 1500.0, 1250.0), np.where(t < 0.3, 1500.0, 1750.0)], 1)
    xs = [body.state] + [body.step(u[k, 0], u[k, 1], t[k], DT) for k in range(719)]
    # the body starts from trim commands; simulate_log starts settled on its first row (trim)
    ref = simulate_log(t, u, v, eff)
    np.testing.assert_allclose(np.array(xs), ref, atol=1e-9)
    assert xs[-1][3] > 0.1


def test_pose_time_offset_shifts_the_truth_stamps_only():
    s = Sitl(SitlConfig(vehicle=load_vehicle(), effects=Effects(pose_lag_s=0.04)))
    sent = []
    s.truth_pub = sent.append
    s.publish_truth(1.0)
    import json
    assert json.loads(sent[0])["t"] == pytest.approx(1.04)


def _drive(cfg, steps=720):
    s = Sitl(cfg)
    traj = []
    for k in range(steps):
        t = s.clock.t_s
        if k % 24 == 0:  # 10 Hz command stream
            s.ap.handle_rc_override(255, [1500 + (k % 300), IGN, 1650, IGN, IGN, IGN, IGN, IGN]
                                    + [0] * 10, t)
        if k == 1:
            s.ap.arm_disarm(1, 2989, t)
        s.step()
        traj.append(s.body.state)
    return traj


def test_same_command_stream_same_trajectory():
    cfg = SitlConfig(vehicle=load_vehicle(), seed=3)
    t1, t2 = _drive(cfg), _drive(cfg)
    assert t1 == t2
    assert math.hypot(t1[-1][0], t1[-1][1]) > 0.3


def test_truth_payload_and_marker_offset():
    s = Sitl(SitlConfig(vehicle=load_vehicle(), effects=Effects(forward_m=0.1)))
    d = s.truth_payload(0.0)
    for k in ("schema", "seq", "t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "steer",
              "wheel_speed"):
        assert k in d
    assert d["schema"] == "rover.truth/1"
    assert d["marker_x"] == pytest.approx(0.1) and d["x"] == 0.0


def test_ned_conversion_of_telemetry():
    s = Sitl(SitlConfig(vehicle=load_vehicle()))
    psi = 0.3
    s.body.state = (1.0, 2.0, psi, 0.5, 0.0, 0.2, 0.0, 0.0)  # 1 m east, 2 m north
    lp = s.tm.build("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, 0.0))
    assert lp.vx == pytest.approx(0.5 * math.sin(psi))
    assert lp.vy == pytest.approx(0.5 * math.cos(psi))
    att = s.tm.build("ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2 - psi) and att.yawspeed == pytest.approx(-0.2)
    g = s.tm.build("GLOBAL_POSITION_INT")
    lat0, lon0, _ = s.home
    assert g.lat > lat0 * 1e7 and g.lon > lon0 * 1e7
    assert (g.lat - lat0 * 1e7) * 1e-7 * 6378137 * math.pi / 180 == pytest.approx(2.0, abs=0.02)
    assert g.hdg == round(math.degrees(math.pi / 2 - psi) * 100)
    s.body.state = (0.0, 0.0, math.pi, 0.0, 0.0, 0.0, 0.0, 0.0)  # facing west
    assert s.tm.build("GLOBAL_POSITION_INT").hdg == 27000
    assert s.tm.build("VFR_HUD").heading == 270


def _armed_driving(p):
    ap = Autopilot(p)
    ovr(ap, 0.0, ch1=1500, ch3=1500)
    ap.update(0.0)
    assert ap.arm_disarm(1, 0, 0.0) == apm.ACCEPTED
    return ap


def test_fs_thr_value_and_fs_actions():
    p = store()
    ap = _armed_driving(p)
    t = run(ap, 0.0, 0.3, lambda t: ovr(ap, t, ch3=800))  # below FS_THR_VALUE 910
    assert ap.fs_bits & apm.FS_THROTTLE and ap.servo[2] == 1500
    run(ap, t, 2.0, lambda t: ovr(ap, t, ch3=800))
    assert ap.mode == apm.HOLD
    p.set("FS_ACTION", 5)  # terminate: disarm
    ap = _armed_driving(p)
    run(ap, 0.0, 2.2)
    assert not ap.armed and ap.mode == apm.MANUAL
    p.set("FS_ACTION", 0)  # nothing (pilot input still zeroed)
    ap = _armed_driving(p)
    run(ap, 0.0, 2.2)
    assert ap.armed and ap.mode == apm.MANUAL and ap.fs_triggered


def test_gcs_failsafe():
    p = store()
    p.set("FS_GCS_ENABLE", 1)
    p.set("FS_THR_ENABLE", 0)
    ap = Autopilot(p)
    run(ap, 0.0, 10.0)
    assert ap.mode == apm.MANUAL  # GCS never seen: no failsafe
    ap.handle_gcs_heartbeat(255, 10.0)
    ap.handle_gcs_heartbeat(7, 14.0)  # not SYSID_MYGCS: does not count
    run(ap, 10.0, 10.0 + 5.0 + 1.5 - 0.05)
    assert ap.mode == apm.MANUAL
    run(ap, 16.45, 16.6)
    assert ap.mode == apm.HOLD and (apm.SEV_WARNING, "GCS Failsafe") in ap.texts


def test_every_requestable_message_builds_with_its_id():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl_rover.telemetry import GROUPS, MSG_IDS
    s = Sitl(SitlConfig(vehicle=load_vehicle()))
    mav = mavlink.MAVLink(None, 1, 1)
    for name, mid in MSG_IDS.items():
        msg = s.tm.build(name)
        assert msg.get_msgId() == mid, name
        assert mav.decode(bytearray(msg.pack(mav))).get_type() == name
    assert all(m in MSG_IDS for _, ms in GROUPS.values() for m in ms)
