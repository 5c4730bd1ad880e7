"""Vehicle parameters the live GCS relies on, their checks, and ArduPilot's RC -> servo mapping.

The controllers' command map (`gcs.command_map`) produces the *actuator* PWM the vehicle model
was identified on (SERVO1/SERVO3 outputs, contracts section 5). On ArduPilot Rover in MANUAL the
RC input goes through `pwm_to_angle_dz_trim` (RCn MIN/TRIM/MAX/DZ, ardupilot_rover.md 3.3) to a
steering angle (+-4500) and a throttle (+-100), then `pwm_from_angle` (SERVOn MIN/TRIM/MAX) to
the outputs. `rc_for_servo` inverts that chain so the servo PWM the model expects is what the
vehicle outputs. Pure functions (no I/O).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

REQUIRED_PARAMS = ("RC1_MIN", "RC1_TRIM", "RC1_MAX", "RC1_DZ", "RC3_MIN", "RC3_TRIM", "RC3_MAX",
                   "RC3_DZ", "FS_ACTION", "FS_TIMEOUT", "FS_THR_ENABLE", "SYSID_MYGCS")
OPTIONAL_PARAMS = ("RC_OVERRIDE_TIME", "RC1_REVERSED", "RC3_REVERSED", "SERVO1_MIN", "SERVO1_TRIM",
                   "SERVO1_MAX", "SERVO3_MIN", "SERVO3_TRIM", "SERVO3_MAX", "SERVO1_FUNCTION",
                   "SERVO3_FUNCTION", "FS_GCS_ENABLE", "FS_THR_VALUE", "MAV_GCS_SYSID",
                   "SYSID_ENFORCE", "MAV_OPTIONS")
"""Rover 4.7 names the GCS sysid MAV_GCS_SYSID and keeps system-id enforcement in MAV_OPTIONS
bit 0; older 4.x firmware has SYSID_MYGCS and SYSID_ENFORCE. Either generation passes."""
FS_ACTIONS = {0: "Nothing", 1: "RTL", 2: "Hold", 3: "SmartRTL->RTL", 4: "SmartRTL->Hold",
              5: "Terminate/disarm", 6: "Loiter->Hold"}


@dataclass(frozen=True)
class ChannelCal:
    """One RC input channel (RCn_*) and its output (SERVOn_*), in us."""

    rc_min: float = 1100.0
    rc_trim: float = 1500.0
    rc_max: float = 1900.0
    rc_dz: float = 30.0
    rc_reversed: bool = False
    servo_min: float = 1100.0
    servo_trim: float = 1500.0
    servo_max: float = 1900.0


@dataclass(frozen=True)
class RcCalibration:
    steer: ChannelCal = ChannelCal()
    throttle: ChannelCal = ChannelCal()


def calibration_from_params(p: dict[str, float]) -> RcCalibration:
    def ch(n: int) -> ChannelCal:
        d = ChannelCal()
        return ChannelCal(p.get(f"RC{n}_MIN", d.rc_min), p.get(f"RC{n}_TRIM", d.rc_trim),
                          p.get(f"RC{n}_MAX", d.rc_max), p.get(f"RC{n}_DZ", d.rc_dz),
                          bool(p.get(f"RC{n}_REVERSED", 0)), p.get(f"SERVO{n}_MIN", d.servo_min),
                          p.get(f"SERVO{n}_TRIM", d.servo_trim), p.get(f"SERVO{n}_MAX", d.servo_max))
    return RcCalibration(ch(1), ch(3))


def rc_to_norm(pwm: float, c: ChannelCal) -> float:
    """ArduPilot `pwm_to_angle_dz_trim` normalised to -1..1 (RC_Channel.cpp l.340)."""
    r = min(max(pwm, c.rc_min), c.rc_max)
    hi, lo = c.rc_trim + c.rc_dz, c.rc_trim - c.rc_dz
    if r > hi:
        v = (r - hi) / (c.rc_max - hi) if c.rc_max > hi else 0.0
    elif r < lo:
        v = (r - lo) / (lo - c.rc_min) if lo > c.rc_min else 0.0
    else:
        v = 0.0
    return -v if c.rc_reversed else v


def norm_to_servo(v: float, c: ChannelCal) -> float:
    """`pwm_from_angle`: trim +- |v| * (max - trim | trim - min)."""
    return c.servo_trim + (v * (c.servo_max - c.servo_trim) if v >= 0 else v * (c.servo_trim - c.servo_min))


def servo_to_norm(pwm: float, c: ChannelCal) -> float:
    if pwm >= c.servo_trim:
        span = c.servo_max - c.servo_trim
        return min((pwm - c.servo_trim) / span, 1.0) if span > 0 else 0.0
    span = c.servo_trim - c.servo_min
    return max((pwm - c.servo_trim) / span, -1.0) if span > 0 else 0.0


def norm_to_rc(v: float, c: ChannelCal) -> int:
    """Inverse of `rc_to_norm` (the smallest |offset| beyond the dead zone), rounded to us."""
    if c.rc_reversed:
        v = -v
    hi, lo = c.rc_trim + c.rc_dz, c.rc_trim - c.rc_dz
    if v > 1e-9:
        pwm = hi + v * (c.rc_max - hi)
    elif v < -1e-9:
        pwm = lo + v * (lo - c.rc_min)
    else:
        pwm = c.rc_trim
    return int(round(min(max(pwm, c.rc_min), c.rc_max)))


def rc_for_servo(steer_servo_pwm: float, throttle_servo_pwm: float, cal: RcCalibration) -> tuple[int, int]:
    """RC override PWMs (ch1, ch3) that make MANUAL output the wanted SERVO1/SERVO3 PWMs.

    MANUAL negates the steering input while reversing (PILOT_STEER_TYPE 0), so the steering is
    pre-negated when the throttle is below trim to keep the actuator command what was asked.
    """
    thr = servo_to_norm(throttle_servo_pwm, cal.throttle)
    st = servo_to_norm(steer_servo_pwm, cal.steer)
    if thr < 0:
        st = -st
    return norm_to_rc(st, cal.steer), norm_to_rc(thr, cal.throttle)


def neutral_rc(cal: RcCalibration) -> tuple[int, int]:
    """Trim on both channels: zero steering, zero throttle."""
    return int(round(cal.steer.rc_trim)), int(round(cal.throttle.rc_trim))


@dataclass(frozen=True)
class ParamReport:
    values: dict[str, float]
    errors: tuple[str, ...]
    warnings: tuple[str, ...]
    firmware_major: int | None

    @property
    def ok(self) -> bool:
        return not self.errors


def check_params(values: dict[str, float], source_sysid: int = 255, override_hz: float = 10.0,
                 expect_rover_major: int | None = None) -> ParamReport:
    """Check what the live loop relies on; errors stop a run, warnings are printed.

    Rover 3.x has no RC_OVERRIDE_TIME (overrides never time out; 2 s + FS_TIMEOUT 5 s
    failsafe, ardupilot_rover.md 3.5); its absence marks the firmware as 3.x-like.
    """
    errs: list[str] = []
    warns: list[str] = []
    missing = [n for n in REQUIRED_PARAMS if n not in values]
    if "SYSID_MYGCS" in missing and "MAV_GCS_SYSID" in values:
        missing.remove("SYSID_MYGCS")
    if missing:
        errs.append(f"vehicle did not report parameter(s) {', '.join(missing)}")
    mygcs = values.get("SYSID_MYGCS", values.get("MAV_GCS_SYSID"))
    if mygcs is not None and int(mygcs) != source_sysid:
        errs.append(f"SYSID_MYGCS = {int(mygcs)} but this GCS sends as sysid {source_sysid}: the vehicle "
                    f"would ignore every RC override (set SYSID_MYGCS {source_sysid}, or --source-system)")
    major = expect_rover_major
    rot = values.get("RC_OVERRIDE_TIME")
    if rot is None:
        major = major or 3
        warns.append("no RC_OVERRIDE_TIME (Rover 3.x): overrides never time out; the GCS releases them "
                     "on exit, and only the throttle failsafe (2 s + FS_TIMEOUT) stops a rover whose GCS died")
    else:
        major = major or 4
        if rot == 0:
            errs.append("RC_OVERRIDE_TIME = 0 disables RC overrides")
        elif rot < 0:
            warns.append("RC_OVERRIDE_TIME < 0: overrides never time out")
        elif rot < 3.0 / override_hz:
            errs.append(f"RC_OVERRIDE_TIME = {rot:g} s is shorter than 3 override periods at {override_hz:g} Hz")
    for n in (1, 3):
        mn, tr, mx = values.get(f"RC{n}_MIN"), values.get(f"RC{n}_TRIM"), values.get(f"RC{n}_MAX")
        dz = values.get(f"RC{n}_DZ", 0.0)
        if None not in (mn, tr, mx):
            if not (mn < tr < mx):
                errs.append(f"RC{n}: need MIN < TRIM < MAX, got {mn:g} / {tr:g} / {mx:g}")
            elif not (800 <= mn and mx <= 2200):
                errs.append(f"RC{n}: MIN/MAX {mn:g}/{mx:g} outside 800-2200 us")
            elif dz < 0 or tr + dz >= mx or tr - dz <= mn:
                errs.append(f"RC{n}_DZ = {dz:g} leaves no range around TRIM {tr:g}")
    enforce = values.get("SYSID_ENFORCE")
    if enforce is None and values.get("MAV_OPTIONS") is not None:
        enforce = int(values["MAV_OPTIONS"]) & 1
    if enforce is not None and not int(enforce):
        warns.append("SYSID_ENFORCE / MAV_OPTIONS bit 0 off: any system on the network may "
                     "command the vehicle (set it, and sign the link: docs/SAFETY.md)")
    fs_thr = values.get("FS_THR_ENABLE")
    if fs_thr is not None and int(fs_thr) == 0:
        warns.append("FS_THR_ENABLE = 0: the vehicle has no failsafe if this GCS stops sending overrides")
    fs_act = values.get("FS_ACTION")
    if fs_act is not None and int(fs_act) not in (2, 4, 5, 6):
        warns.append(f"FS_ACTION = {int(fs_act)} ({FS_ACTIONS.get(int(fs_act), '?')}): "
                     f"indoors with mocap Hold (2) is the safe choice")
    fs_to = values.get("FS_TIMEOUT")
    if fs_to is not None and fs_to > 5.0:
        warns.append(f"FS_TIMEOUT = {fs_to:g} s: a lost GCS keeps the rover coasting that long")
    for n, fn in ((1, 26), (3, 70)):
        f = values.get(f"SERVO{n}_FUNCTION")
        if f is not None and int(f) != fn:
            warns.append(f"SERVO{n}_FUNCTION = {int(f)} (expected {fn}); the pose log's SERVO{n} column "
                         f"may not be the {'steering' if n == 1 else 'throttle'} output")
    return ParamReport(dict(values), tuple(errs), tuple(warns), major)


def fmt(v: float) -> str:
    return f"{int(v)}" if math.isfinite(v) and float(v).is_integer() else f"{v:g}"
