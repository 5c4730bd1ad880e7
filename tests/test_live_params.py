"""RC calibration inverse (servo PWM -> RC override) and the parameter checks."""
import pytest

from gcs.live.params import (ChannelCal, RcCalibration, calibration_from_params, check_params,
                             norm_to_servo, rc_for_servo, rc_to_norm)

SITL = {"RC1_MIN": 1000, "RC1_TRIM": 1500, "RC1_MAX": 2000, "RC1_DZ": 30, "RC3_MIN": 1000,
        "RC3_TRIM": 1500, "RC3_MAX": 2000, "RC3_DZ": 30, "RC_OVERRIDE_TIME": 3.0, "FS_ACTION": 2,
        "FS_TIMEOUT": 1.5, "FS_THR_ENABLE": 1, "SYSID_MYGCS": 255}


@pytest.mark.parametrize("servo", [1100, 1300, 1480, 1500, 1520, 1575, 1700, 1900])
def test_round_trip_through_ardupilot_scaling(servo):
    cal = calibration_from_params(SITL)
    ch1, ch3 = rc_for_servo(servo, servo, cal)
    # forward chain as ArduPilot does it: rc -> angle (dead zone) -> servo
    out_thr = norm_to_servo(rc_to_norm(ch3, cal.throttle), cal.throttle)
    assert abs(out_thr - servo) <= 1.0
    sign = -1 if servo < 1500 else 1     # MANUAL negates steering while reversing
    out_st = norm_to_servo(sign * rc_to_norm(ch1, cal.steer), cal.steer)
    assert abs(out_st - servo) <= 1.0


def test_dead_zone_example_from_reference():
    # ardupilot_rover.md 3.3: rc 3 1600 -> 100*(1600-1530)/(1900-1530) = 18.9 %
    assert rc_to_norm(1600, ChannelCal()) == pytest.approx(70 / 370)
    assert rc_to_norm(1520, ChannelCal()) == 0.0


def test_neutral_is_trim():
    cal = RcCalibration()
    assert rc_for_servo(1500, 1500, cal) == (1500, 1500)


def test_checks_pass_on_sitl_defaults():
    rep = check_params(SITL)
    assert rep.ok, rep.errors
    assert rep.firmware_major == 4


def test_wrong_sysid_is_an_error():
    rep = check_params({**SITL, "SYSID_MYGCS": 1})
    assert not rep.ok and "SYSID_MYGCS" in rep.errors[0]


def test_overrides_disabled_is_an_error():
    assert not check_params({**SITL, "RC_OVERRIDE_TIME": 0}).ok


def test_rover3_without_override_time_warns():
    p = dict(SITL)
    del p["RC_OVERRIDE_TIME"]
    rep = check_params(p)
    assert rep.ok and rep.firmware_major == 3
    assert any("never time out" in w for w in rep.warnings)


def test_missing_and_bad_calibration():
    p = dict(SITL)
    del p["RC1_TRIM"]
    assert "RC1_TRIM" in check_params(p).errors[0]
    assert not check_params({**SITL, "RC3_MIN": 1600}).ok
    assert any("FS_THR_ENABLE" in w for w in check_params({**SITL, "FS_THR_ENABLE": 0}).warnings)


def test_sysid_enforcement_either_generation():
    assert any("SYSID_ENFORCE" in w for w in check_params({**SITL, "SYSID_ENFORCE": 0}).warnings)
    assert not any("SYSID_ENFORCE" in w for w in check_params({**SITL, "SYSID_ENFORCE": 1}).warnings)
    p47 = {k: v for k, v in SITL.items() if k != "SYSID_MYGCS"}
    p47.update({"MAV_GCS_SYSID": 255, "MAV_OPTIONS": 1})
    rep = check_params(p47)
    assert rep.ok and not any("SYSID_ENFORCE" in w for w in rep.warnings)
    assert any("MAV_OPTIONS" in w for w in check_params({**p47, "MAV_OPTIONS": 2}).warnings)
    assert not check_params({**p47, "MAV_GCS_SYSID": 7}).ok
