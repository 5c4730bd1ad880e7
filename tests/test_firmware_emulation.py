"""The emulation's behaviour where the conformance run showed the real firmware's
(docs/ARDUPILOT_CONFORMANCE.md): MANUAL_CONTROL, disarm when disarmed, the modes the firmware
enters, the messages it streams. Pure and sub-second; the firmware itself is not needed."""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.live.vision import enu_to_ned, pose_covariance
from rover_model.vehicle import load_vehicle
from sitl_rover import autopilot as apm
from sitl_rover.autopilot import Autopilot
from sitl_rover.params import ParamStore, build_specs
from sitl_rover.sim import Sitl, SitlConfig
from sitl_rover.telemetry import GROUPS, STREAMABLE


def _ap():
    return Autopilot(ParamStore(build_specs(load_vehicle()), None))


def test_manual_control_y_steers_z_throttles_from_the_gcs_only():
    ap = _ap()
    assert ap.handle_manual_control(255, 500, 500, 0.0)
    ap.update(0.0)
    assert ap.radio_in[0] == 1700 and ap.radio_in[2] == 1700   # MIN + (MAX-MIN)*(v+1000)/2000
    assert not ap.handle_manual_control(42, -1000, 0, 0.1)     # not MAV_GCS_SYSID: ignored
    assert ap.handle_manual_control(255, 32767, 0, 0.2)        # INT16_MAX keeps, 0 releases
    ap.update(0.2)
    assert ap.radio_in[0] == 1700 and ap.radio_in[2] == 1500


def test_disarm_when_disarmed_is_accepted_and_firmware_modes_are_entered():
    ap = _ap()
    assert ap.arm_disarm(0, 0, 0.0) == apm.ACCEPTED
    for num, base in ((1, 65), (3, 65), (7, 1), (9, 9), (15, 9), (5, 9), (11, 9), (12, 9)):
        assert ap.set_mode(num), num
        assert ap.base_mode() == base, (num, ap.base_mode())
    for num in (6, 8, 10, 16):   # FOLLOW, DOCK, AUTO without a mission, INITIALISING
        assert not ap.set_mode(num), num


def test_navigation_modes_stop_the_vehicle_pilot_modes_drive():
    ap = _ap()
    ap.arm_disarm(1, 2989, 0.0)
    for mode, moving in ((1, True), (3, True), (15, False), (11, False)):
        ap.set_mode(mode)
        ap.handle_rc_override(255, [1500, 65535, 1700] + [65535] * 5 + [0] * 10, 0.0)
        ap.update(0.0)
        assert (ap.output_pwm(apm.FN_THROTTLE, 1500) > 1550) == moving, mode


def test_new_streams_build_and_pack():
    sitl = Sitl(SitlConfig())
    mav = mavlink.MAVLink(None)
    for name in ("BATTERY_STATUS", "AHRS", "AHRS2", "SIMSTATE", "VIBRATION",
                 "EXTENDED_SYS_STATE", "SCALED_IMU2", "AUTOPILOT_VERSION"):
        assert name in STREAMABLE or name == "AUTOPILOT_VERSION"
        assert sitl.tm.build(name).pack(mav)
    assert "BATTERY_STATUS" in GROUPS["EXTRA3"][1] and "SIMSTATE" in GROUPS["EXTRA1"][1]
    av = sitl.tm.build("AUTOPILOT_VERSION")
    assert not av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert sitl.tm.build("SYS_STATUS").battery_remaining == 100


def test_vision_frame_is_ned():
    p = enu_to_ned(1.0, 2.0, 0.0)                 # facing east
    assert (p.north_m, p.east_m) == (2.0, 1.0) and math.isclose(p.yaw_ned_rad, math.pi / 2)
    assert math.isclose(enu_to_ned(0, 0, math.pi / 2).yaw_ned_rad, 0.0, abs_tol=1e-12)
    cov = pose_covariance(0.01, 0.1)
    assert len(cov) == 21 and cov[0] == 1e-4 and cov[-1] == 0.1 ** 2 and cov[1] == 0.0


def test_conformance_compare_gives_every_difference_a_reason():
    from sitl_rover.conformance import UNEXPLAINED_MARK, compare

    fw = {"heartbeat.type": 10, "mode.5.ack": 4, "stream.default.ATTITUDE": 4.0,
          "weird.item": 1, "params": {"RC1_MIN": [1100.0, 4], "MAVX": [1.0, 2]}}
    emu = {"heartbeat.type": 10, "mode.5.ack": 0, "stream.default.ATTITUDE": 3.6,
           "weird.item": 2, "params": {"RC1_MIN": [1000.0, 4], "SR0_PARAMS": [10.0, 4]}}
    rows = {r[0]: r for r in compare(fw, emu, {"RC1_MIN": "indoor_mocap.parm"})}
    assert rows["heartbeat.type"][3] and rows["stream.default.ATTITUDE"][3]   # within 20 %
    assert not rows["mode.5.ack"][3] and "position" in rows["mode.5.ack"][4]
    assert rows["weird.item"][4] == UNEXPLAINED_MARK
    assert rows["param.value:RC1_MIN"][4] == "set at boot by indoor_mocap.parm"
    assert "MAVm_" in rows["param.exists:SR0_PARAMS"][4]
    assert rows["param.missing_in_emulation"][1] == 1


def test_committed_conformance_table_has_no_unexplained_difference():
    from tests.conftest import REPO

    text = (REPO / "docs" / "ARDUPILOT_CONFORMANCE.md").read_text()
    assert "unexplained: 0" in text and "| UNEXPLAINED |" not in text
