"""`python -m sitl_rover.conformance`: the same pymavlink session against `rover-sitl` (the
emulation) and the real ArduPilot Rover firmware (`rover-sitl --firmware`), side by side.

    python -m sitl_rover.conformance [--firmware ../shared/ardupilot/ardurover]
        [--out docs/ARDUPILOT_CONFORMANCE.md] [--json OUT.json] [--quick]

The session, run identically against both (a GCS with sysid 255 on TCP SERIAL0, sending the mocap
pose as VISION_POSITION_ESTIMATE at 20 Hz as a lab's GCS does, so the firmware's vision pre-arm
check can pass): HEARTBEAT fields; the parameter list (every parameter the emulation lists:
does the firmware have it, with the same type and value at boot?); default stream rates; mode
changes to every Rover mode number while disarmed; COMMAND_ACK results for arm, disarm, arm
when armed, disarm when disarmed, unsupported commands, DO_SET_HOME, DO_CHANGE_SPEED,
REQUEST_MESSAGE, SET_MESSAGE_INTERVAL at several rates; stream rates after
REQUEST_DATA_STREAM; SYS_STATUS, RC_CHANNELS and SERVO_OUTPUT_RAW while driving by override in
MANUAL; MANUAL_CONTROL; and the failsafe timings after the GCS stops sending. Times are the
vehicles' own (`time_boot_ms`), so the result does not depend on the machine's load.

It writes the Markdown table (nothing in it is edited by hand): one row per item with both
answers, whether they match, and for a difference the reason from `KNOWN_DIFFERENCES`
(a difference without a listed reason is marked UNEXPLAINED and makes the exit code 1).
The firmware runs with the project's parameter overlays (`sitl_rover.firmware`), as every
firmware run in this project does.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_FIRMWARE = REPO.parent / "shared" / "ardupilot" / "ardurover"

STREAM_MSGS = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
               "VFR_HUD", "RC_CHANNELS", "SERVO_OUTPUT_RAW", "RC_CHANNELS_SCALED", "RAW_IMU",
               "SCALED_PRESSURE", "GPS_RAW_INT", "SYSTEM_TIME", "EKF_STATUS_REPORT",
               "BATTERY_STATUS", "AHRS", "AHRS2", "SIMSTATE", "VIBRATION", "EXTENDED_SYS_STATE",
               "POWER_STATUS", "MEMINFO", "MISSION_CURRENT", "NAV_CONTROLLER_OUTPUT",
               "POSITION_TARGET_GLOBAL_INT", "SCALED_IMU2", "WIND", "TIMESYNC")
MODES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 15, 16, 99)

KNOWN_DIFFERENCES: dict[str, str] = {
    # key prefix -> reason. The longest matching prefix gives the reason of a row.
    "param.exists:": "the emulation lists it for scripts written against Rover 4.0-4.6 (the "
                     "firmware generation of the lab's vehicles) or for its own model (SIM_*)",
    "param.value:": "the emulation's default is ArduPilot's own default; the firmware boots with "
                    "rover.parm and the project's overlays (config/firmware/*.parm)",
    "param.type:": "parameter storage type (owned by the parameter-table work, not by this "
                   "conformance work)",
    "param.missing_in_emulation": "the emulation lists only the parameters a GCS, MAVProxy or "
                                  "this project reads; the firmware has every library's",
    "param.count": "the emulation lists only the parameters a GCS, MAVProxy or this project "
                   "reads; the firmware has every library's",
    "heartbeat.system_status": "the firmware reports CRITICAL/STANDBY while its EKF or vision "
                               "is not yet healthy; the emulation has no EKF",
    "stream.default.": "the emulation sends only the messages it has data for; the firmware's "
                       "sensors, EKF and GPS driver add their own",
    "stream.requested.": "the emulation sends only the messages it has data for; the firmware's "
                         "sensors, EKF and GPS driver add their own",
    "stream.default.GPS_RAW_INT": "the lab overlay sets GPS1_TYPE 0 (no GPS indoors); the "
                                  "emulation reports a simulated fix",
    "stream.requested.GPS_RAW_INT": "the lab overlay sets GPS1_TYPE 0 (no GPS indoors); the "
                                    "emulation reports a simulated fix",
    "stream.default.LOCAL_POSITION_NED": "the firmware sends it only once its EKF has an origin "
                                         "and a position (vision fused); timing differs",
    "stream.requested.LOCAL_POSITION_NED": "the firmware sends it only once its EKF has an "
                                           "origin and a position (vision fused); timing differs",
    "stream.default.TIMESYNC": "the firmware sends its own TIMESYNC requests; the emulation "
                               "only answers",
    "stream.requested.TIMESYNC": "the firmware sends its own TIMESYNC requests; the emulation "
                                 "only answers",
    "sys_status.sensors": "the emulation has no real sensors (gyro, baro, compass...) to report",
    "sys_status.battery": "the firmware's simulated battery (BATT_MONITOR 4 in rover.parm) "
                          "drains; the emulation's stays full",
    "failsafe.": "the firmware slews the throttle back to trim at MOT_SLEWRATE (100 %/s) after "
                 "the 0.5 s radio timeout; the emulation steps it to trim",
    "cmd.arm_first": "the firmware refuses to arm until its pre-arm checks pass (accelerometers "
                     "and gyros consistent for 10 s after boot, vision healthy); the emulation "
                     "has no sensors to wait for",
    "heartbeat.base_mode": "without an RC receiver the firmware is in radio failsafe from boot "
                           "and FS_ACTION puts it in HOLD until the GCS sets a mode; the emulation "
                           "arms that failsafe with the first RC frame (autopilot.py), so it "
                           "boots in MANUAL",
    "heartbeat.custom_mode": "without an RC receiver the firmware is in radio failsafe from boot "
                             "and FS_ACTION puts it in HOLD until the GCS sets a mode; the "
                             "emulation arms that failsafe with the first RC frame "
                             "(autopilot.py), so it boots in MANUAL",
    "rc_channels.": "without an RC receiver the firmware reports 0 channels and 0 us where no "
                    "override is active; the emulation reports ArduPilot SITL's receiver "
                    "(8 channels, neutral values) there",
    "autopilot_version.version": "the emulation presents Rover 4.6 (the 4.0-4.6 parameter "
                                 "names SYSID_MYGCS and SRn_* of the lab's vehicles)",
    "autopilot_version.capabilities": "the emulation advertises only what it implements (no "
                                      "position or attitude targets, fence, rally, MAVFTP, "
                                      "compass calibration or float missions)",
    "cmd.DO_SET_HOME.current": "the firmware refuses 'home here' until its EKF has a "
                               "position; the emulation always knows its position",
    "mode.5.": "LOITER needs a position: the firmware refuses it until its EKF has one; the "
               "emulation always knows its position (a firmware with a healthy EKF accepts it)",
    "mode.11.": "RTL needs a position: the firmware refuses it until its EKF has one; the "
                "emulation always knows its position (a firmware with a healthy EKF accepts it)",
    "mode.12.": "SMART_RTL needs a position: the firmware refuses it until its EKF has one; the "
                "emulation always knows its position (a firmware with a healthy EKF accepts it)",
}


FAILSAFE_TOLERANCE_S = 0.6
"""Failsafe times count as the same within this (one SERVO_OUTPUT_RAW/HEARTBEAT period at the
4 Hz the session requests, plus the firmware's 50 Hz loop)."""


UNEXPLAINED_MARK = "UNEXPLAINED"


def reason_for(key: str) -> str | None:
    best = None
    for k, v in KNOWN_DIFFERENCES.items():
        if key.startswith(k) and (best is None or len(k) > len(best[0])):
            best = (k, v)
    return best[1] if best else None


# ------------------------------------------------------------------------------------------
# vehicles

class Vehicle:
    """A started vehicle process and its TCP port; `stop()` ends it."""

    def __init__(self, label: str, argv: list[str], port: int, cwd: str):
        self.label, self.argv, self.port, self.cwd = label, argv, port, cwd
        self.log = open(Path(cwd) / f"{label}.log", "wb")
        self.p = subprocess.Popen(argv, cwd=cwd, stdout=self.log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True)

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        path = Path(self.cwd) / f"{self.label}.log"
        while time.monotonic() < deadline:
            if b" ready " in path.read_bytes():
                return True
            if self.p.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
            except OSError:
                pass
            try:
                self.p.wait(10.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(5.0)
        self.log.close()


def start_emulation(workdir: str, speedup: float = 1.0) -> Vehicle:
    from rover_common.zenoh_session import free_tcp_port

    port = free_tcp_port()
    exe = [sys.executable, "-m", "sitl_rover.main"]
    return Vehicle("rover-sitl", exe + ["--tcp", str(port), "--no-zenoh", "--wipe", "--params",
                                        str(Path(workdir) / "sitl.parm"), "--speedup",
                                        f"{speedup:g}"], port, workdir)


def start_firmware(firmware: str, workdir: str, speedup: float = 1.0) -> Vehicle:
    from .firmware import free_instance

    n = free_instance()
    exe = [sys.executable, "-m", "sitl_rover.main"]
    return Vehicle("firmware", exe + ["--firmware", str(firmware), "-I", str(n), "--no-zenoh",
                                      "--speedup", f"{speedup:g}"], 5760 + 10 * n, workdir)


# ------------------------------------------------------------------------------------------
# the session

class Session:
    """One GCS link (sysid 255, compid 190) with a message store keyed by type."""

    def __init__(self, port: int):
        os.environ.setdefault("MAVLINK20", "1")   # MAVLink 2, as MAVProxy and the GCS speak
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                            source_component=190, autoreconnect=False)
        self.rx: list = []     # (wall, vehicle boot s or None, msg)
        self.boot_s = None
        self.next_vision = 0.0
        self.origin_sent = False
        self.overrides: tuple | None = None
        self.next_override = 0.0
        self.acks: list = []
        self.texts: list = []
        self.params: dict = {}
        self.param_count = None

    def close(self):
        self.m.close()

    @property
    def ts(self):
        return self.m.target_system or 1

    def _periodic(self, now: float) -> None:
        mav = self.m.mav
        if now >= self.next_vision:
            self.next_vision = now + 0.05
            if not self.origin_sent:
                mav.set_gps_global_origin_send(self.ts, -353632610, 1491652300, 584000, 0)
                self.origin_sent = True
            mav.vision_position_estimate_send(int(time.time() * 1e6), 0.0, 0.0, 0.0, 0.0, 0.0,
                                              math.pi / 2, [0.0001] * 21, 0)
        if self.overrides is not None and now >= self.next_override:
            self.next_override = now + 0.1
            mav.rc_channels_override_send(self.ts, 1, *self.overrides)
        if now >= getattr(self, "_next_hb", 0.0):
            self._next_hb = now + 1.0
            mav.heartbeat_send(6, 8, 0, 0, 0)

    def pump(self, seconds: float, until=None):
        """Receive for `seconds` (wall) or until `until(msg)` is true; returns that msg."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now >= end:
                return None
            self._periodic(now)
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "BAD_DATA":
                continue
            tb = getattr(msg, "time_boot_ms", None)
            if tb is not None and t != "SYSTEM_TIME" or t == "SYSTEM_TIME":
                if tb is not None:
                    self.boot_s = tb / 1000.0
            self.rx.append((now, self.boot_s, msg))
            if t == "COMMAND_ACK":
                self.acks.append(msg)
            elif t == "STATUSTEXT":
                self.texts.append((self.boot_s, msg.text))
            elif t == "PARAM_VALUE":
                self.params[msg.param_id] = (msg.param_value, msg.param_type)
                self.param_count = msg.param_count
            if until is not None and until(msg):
                return msg

    def command(self, cmd: int, p=(), timeout_s: float = 3.0):
        p = list(p) + [0.0] * (7 - len(p))
        self.m.mav.command_long_send(self.ts, 1, cmd, 0, *p)
        a = self.pump(timeout_s, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        return None if a is None else int(a.result)

    def heartbeat(self, timeout_s: float = 5.0):
        return self.pump(timeout_s, lambda m: m.get_type() == "HEARTBEAT"
                         and m.get_srcComponent() == 1)

    def rates(self, seconds: float) -> dict[str, float]:
        """Message rates (per second of vehicle time) over the next `seconds` wall."""
        i0 = len(self.rx)
        b0 = self.boot_s
        self.pump(seconds)
        span = (self.boot_s - b0) if (b0 is not None and self.boot_s is not None
                                      and self.boot_s > b0) else seconds
        counts: dict[str, int] = {}
        for _, _, m in self.rx[i0:]:
            if m.get_srcComponent() != 1:
                continue
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        return {k: v / span for k, v in counts.items()}

    def last(self, mtype: str):
        for _, _, m in reversed(self.rx):
            if m.get_type() == mtype:
                return m
        return None


def _round_rate(r: float) -> float:
    if r <= 0:
        return 0.0
    return round(r * 2) / 2 if r >= 1 else round(r, 2)


def run_session(port: int, quick: bool = False) -> dict:
    """The conformance session against the vehicle on TCP `port`; returns {item: value}."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    s = Session(port)
    out: dict = {}
    try:
        hb = s.heartbeat(30.0)
        if hb is None:
            raise RuntimeError("no HEARTBEAT")
        deadline = time.monotonic() + 30.0
        while hb is not None and hb.custom_mode == 16 and time.monotonic() < deadline:
            hb = s.heartbeat(2.0) or hb   # the firmware is INITIALISING for its first seconds
        for f in ("type", "autopilot", "base_mode", "custom_mode", "system_status",
                  "mavlink_version"):
            out[f"heartbeat.{f}"] = int(getattr(hb, f))
        out["heartbeat.srcComponent"] = hb.get_srcComponent()
        # default streams (no request yet)
        r = s.rates(4.0 if quick else 6.0)
        for name in STREAM_MSGS:
            out[f"stream.default.{name}"] = _round_rate(r.get(name, 0.0))
        # parameters
        s.m.mav.param_request_list_send(s.ts, 1)
        last_n = -1
        t_end = time.monotonic() + 90.0
        while time.monotonic() < t_end:
            s.pump(1.0)
            if s.param_count is not None and len(s.params) >= s.param_count:
                break
            if len(s.params) == last_n and last_n > 0:
                break
            last_n = len(s.params)
        out["params"] = {k: [v[0], v[1]] for k, v in s.params.items()}
        out["param.count"] = s.param_count
        # AUTOPILOT_VERSION
        res = s.command(mav.MAV_CMD_REQUEST_MESSAGE, [mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION])
        out["cmd.request_message.AUTOPILOT_VERSION"] = res
        av = s.pump(2.0, lambda m: m.get_type() == "AUTOPILOT_VERSION")
        if av is not None:
            caps = int(av.capabilities)
            out["autopilot_version.capabilities"] = sorted(
                n[len("MAV_PROTOCOL_CAPABILITY_"):] for v, n in
                ((e, mav.enums["MAV_PROTOCOL_CAPABILITY"][e].name)
                 for e in mav.enums["MAV_PROTOCOL_CAPABILITY"]) if v & caps and v < 1 << 31)
            fv = int(av.flight_sw_version)
            out["autopilot_version.version"] = f"{fv >> 24 & 255}.{fv >> 16 & 255}.{fv >> 8 & 255}"
        res = s.command(mav.MAV_CMD_REQUEST_MESSAGE, [435])   # AVAILABLE_MODES
        out["cmd.request_message.AVAILABLE_MODES"] = res
        am = s.pump(1.0, lambda m: m.get_type() == "AVAILABLE_MODES")
        out["available_modes.received"] = am is not None
        if am is not None:
            out["available_modes.number_modes"] = int(am.number_modes)
        out["cmd.request_message.unknown_id"] = s.command(mav.MAV_CMD_REQUEST_MESSAGE, [60000])
        out["cmd.unsupported.31000"] = s.command(31000, [0])
        out["cmd.unsupported.MAV_CMD_NAV_TAKEOFF"] = s.command(mav.MAV_CMD_NAV_TAKEOFF)
        out["cmd.DO_SET_HOME.location"] = s.command(mav.MAV_CMD_DO_SET_HOME,
                                                    [0, 0, 0, 0, -35.3632, 149.1652, 584.0])
        out["cmd.DO_CHANGE_SPEED"] = s.command(mav.MAV_CMD_DO_CHANGE_SPEED, [1, 1.0, -1])
        out["cmd.GET_HOME_POSITION"] = s.command(mav.MAV_CMD_GET_HOME_POSITION)
        n0 = len(s.texts)
        out["cmd.DO_SEND_BANNER"] = s.command(mav.MAV_CMD_DO_SEND_BANNER)
        s.pump(0.5)
        out["banner.firmware_string"] = any(t.startswith("ArduRover V") for _, t in s.texts[n0:])
        # modes, disarmed, once the vehicle has a position (the firmware's EKF fuses the vision
        # it has been sent since the start; it refuses LOITER/RTL/SMART_RTL and "home here"
        # without one)
        out["ekf.position_known"] = False
        # Rover's ekf_position_ok: EKF_STATUS_REPORT POS_HORIZ_ABS (16), not CONST_POS_MODE (128)
        if s.pump(90.0, lambda m: m.get_type() == "EKF_STATUS_REPORT"
                  and m.flags & 16 and not m.flags & 128) is not None:
            out["ekf.position_known"] = True
        # ... and the AHRS must have switched from DCM to the EKF (have_inertial_nav); the
        # emulation has no such switch and sends no such text
        if not any("EKF3 active" in t for _, t in s.texts):
            s.pump(20.0, lambda m: m.get_type() == "STATUSTEXT" and "EKF3 active" in m.text)
        out["cmd.DO_SET_HOME.current"] = s.command(mav.MAV_CMD_DO_SET_HOME, [1])
        for num in MODES:
            res = s.command(mav.MAV_CMD_DO_SET_MODE, [1, num])
            hb = s.heartbeat(2.5)
            out[f"mode.{num}.ack"] = res
            out[f"mode.{num}.heartbeat_custom_mode"] = None if hb is None else int(hb.custom_mode)
            if hb is not None:
                out[f"mode.{num}.base_mode"] = int(hb.base_mode)
            s.command(mav.MAV_CMD_DO_SET_MODE, [1, 0])
        s.heartbeat(2.0)
        # message intervals
        for hz in (50, 41, 40, 25, 10):
            out[f"cmd.SET_MESSAGE_INTERVAL.ATTITUDE.{hz}Hz"] = s.command(
                mav.MAV_CMD_SET_MESSAGE_INTERVAL, [mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 / hz])
        for name in ("EXTENDED_SYS_STATE", "BATTERY_STATUS", "SIMSTATE", "AHRS2", "VIBRATION"):
            mid = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            out[f"cmd.SET_MESSAGE_INTERVAL.{name}.2Hz"] = s.command(
                mav.MAV_CMD_SET_MESSAGE_INTERVAL, [mid, 5e5])
        out["cmd.SET_MESSAGE_INTERVAL.unknown"] = s.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                            [60000, 1e6])
        r = s.rates(3.0)
        out["stream.interval.ATTITUDE_10Hz"] = _round_rate(r.get("ATTITUDE", 0.0))
        for name in ("EXTENDED_SYS_STATE", "BATTERY_STATUS", "SIMSTATE"):
            out[f"stream.interval.{name}_2Hz"] = _round_rate(r.get(name, 0.0))
        # REQUEST_DATA_STREAM(ALL, 4 Hz), as MAVProxy does
        s.m.mav.request_data_stream_send(s.ts, 1, 0, 4, 1)
        s.pump(1.0)
        r = s.rates(4.0 if quick else 6.0)
        for name in STREAM_MSGS:
            out[f"stream.requested.{name}"] = _round_rate(r.get(name, 0.0))
        # arming
        out["cmd.disarm_when_disarmed"] = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0])
        s.overrides = (1500, 65535, 1500, 65535, 65535, 65535, 65535, 65535)
        s.pump(1.0)
        first = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1])
        out["cmd.arm_first"] = first
        res = first
        deadline = time.monotonic() + 40.0
        while res != 0 and time.monotonic() < deadline:
            s.pump(1.0)
            res = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1])
        out["cmd.arm_eventually"] = res
        out["cmd.arm_when_armed"] = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1])
        out["cmd.arm_param1_2"] = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [2])
        hb = s.heartbeat(2.0)
        out["heartbeat.armed.base_mode"] = None if hb is None else int(hb.base_mode)
        # drive by override
        s.overrides = (1700, 65535, 1650, 65535, 65535, 65535, 65535, 65535)
        s.pump(2.0)
        so = s.pump(2.0, lambda m: m.get_type() == "SERVO_OUTPUT_RAW")
        rc = s.last("RC_CHANNELS")
        out["servo_output_raw.override_1700_1650"] = None if so is None else [so.servo1_raw,
                                                                              so.servo3_raw]
        out["rc_channels.override_1700_1650"] = None if rc is None else [rc.chan1_raw,
                                                                         rc.chan3_raw,
                                                                         rc.chancount]
        out["rc_channels.ch5_ch8"] = None if rc is None else [rc.chan5_raw, rc.chan6_raw,
                                                              rc.chan7_raw, rc.chan8_raw]
        st = s.last("SYS_STATUS")
        if st is not None:
            out["sys_status.sensors_present"] = hex(st.onboard_control_sensors_present)
            out["sys_status.sensors_health"] = hex(st.onboard_control_sensors_health)
            out["sys_status.battery_remaining"] = int(st.battery_remaining)
            out["sys_status.battery_voltage_mv"] = int(st.voltage_battery)
        # MANUAL_CONTROL (y steering, z throttle), overrides stopped
        s.overrides = None
        s.pump(0.3)
        for _ in range(15):
            s.m.mav.manual_control_send(s.ts, 0, 500, 500, 0, 0)
            s.pump(0.1)
        so = s.pump(2.0, lambda m: m.get_type() == "SERVO_OUTPUT_RAW")
        rc = s.last("RC_CHANNELS")
        out["manual_control.y500_z500.servo"] = None if so is None else [so.servo1_raw,
                                                                         so.servo3_raw]
        out["manual_control.y500_z500.rc"] = None if rc is None else [rc.chan1_raw, rc.chan3_raw]
        # failsafe: drive, then the GCS goes silent
        s.overrides = (1500, 65535, 1650, 65535, 65535, 65535, 65535, 65535)
        s.pump(2.0)
        s.overrides = None
        t_stop = s.boot_s
        n0 = len(s.texts)
        t_trim = t_hold = None
        end = time.monotonic() + 12.0
        while time.monotonic() < end and (t_trim is None or t_hold is None):
            m = s.pump(0.5, lambda m: m.get_type() in ("SERVO_OUTPUT_RAW", "HEARTBEAT"))
            if m is None or s.boot_s is None:
                continue
            if m.get_type() == "SERVO_OUTPUT_RAW" and t_trim is None and m.servo3_raw == 1500:
                t_trim = s.boot_s - t_stop
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and t_hold is None \
                    and m.custom_mode == 4:
                t_hold = s.boot_s - t_stop
        s.pump(1.5)   # the STATUSTEXTs of the failsafe
        out["failsafe.throttle_to_trim_s"] = None if t_trim is None else round(t_trim, 1)
        out["failsafe.mode_hold_s"] = None if t_hold is None else round(t_hold, 1)
        out["failsafe.texts"] = sorted({t for _, t in s.texts[n0:] if "ailsafe" in t})
        s.command(mav.MAV_CMD_DO_SET_MODE, [1, 0])
        out["cmd.disarm"] = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0])
        out["cmd.disarm_again"] = s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0])
    finally:
        s.close()
    return out


# ------------------------------------------------------------------------------------------
# the table

PARAM_REASONS = {
    "SR": "4.0-4.6 name of the stream rates; Rover 4.7 calls them MAVm_* (m = n+1), which the "
          "emulation accepts by name",
    "SIM_": "the emulation's own vehicle model parameters (the firmware's SIM_* describe its "
            "simulator)",
    "SYSID_": "4.0-4.6 name; Rover 4.7 has MAV_SYSID / MAV_GCS_SYSID (both listed by the "
              "emulation)",
    "FORMAT_VERSION": "storage format marker of the emulation's parameter file",
}


def _param_reason(name: str, provenance: dict[str, str]) -> str | None:
    if name in provenance:
        return f"set at boot by {provenance[name]}"
    for k, v in PARAM_REASONS.items():
        if name.startswith(k):
            return v
    return reason_for(f"param.value:{name}")


def compare(fw: dict, emu: dict, provenance: dict[str, str] | None = None
            ) -> list[tuple[str, object, object, bool, str]]:
    provenance = provenance or {}
    rows = []
    skip = {"params"}
    keys = [k for k in fw if k not in skip] + [k for k in emu if k not in fw and k not in skip]
    for k in keys:
        a, b = fw.get(k), emu.get(k)
        same = a == b
        if k.startswith("stream.") and isinstance(a, (int, float)) and isinstance(b, (int, float)):
            same = (a == 0) == (b == 0) and (a == 0 or abs(a - b) <= max(0.5, 0.2 * a))
        if k.startswith("failsafe.") and k.endswith("_s") and isinstance(a, (int, float)) \
                and isinstance(b, (int, float)):
            same = abs(a - b) <= FAILSAFE_TOLERANCE_S
        rows.append((k, a, b, same, "" if same else (reason_for(k) or "UNEXPLAINED")))
    pf, pe = fw.get("params", {}), emu.get("params", {})
    for name in sorted(pe):
        if name not in pf:
            why = next((v for k, v in PARAM_REASONS.items() if name.startswith(k)), None)
            rows.append((f"param.exists:{name}", "absent", "listed", False,
                         why or reason_for(f"param.exists:{name}") or "UNEXPLAINED"))
            continue
        (vf, tf), (ve, te) = pf[name], pe[name]
        if tf != te:
            rows.append((f"param.type:{name}", tf, te, False, reason_for("param.type:")))
        if not math.isclose(vf, ve, rel_tol=1e-5, abs_tol=1e-6):
            rows.append((f"param.value:{name}", _fmt(vf), _fmt(ve), False,
                         _param_reason(name, provenance) or "UNEXPLAINED"))
    n_missing = len([n for n in pf if n not in pe])
    rows.append(("param.missing_in_emulation", n_missing, 0, n_missing == 0,
                 "" if n_missing == 0 else reason_for("param.missing_in_emulation")))
    return rows


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def write_markdown(path: Path, rows, fw_label: str, meta: dict) -> None:
    same = sum(1 for r in rows if r[3])
    unexpl = [r for r in rows if not r[3] and r[4] == "UNEXPLAINED"]
    lines = ["# ArduPilot conformance: rover-sitl against the real Rover firmware", "",
             "Generated by `python -m sitl_rover.conformance` (do not edit by hand). The same "
             "pymavlink session (sysid 255 over TCP SERIAL0, mocap pose sent as "
             "VISION_POSITION_ESTIMATE) ran against the firmware (`rover-sitl --firmware`, "
             "with the project's parameter overlays) and against the emulation (`rover-sitl`). "
             "Stream rates are per second of vehicle time; rates within 20 % (or 0.5 Hz) count "
             "as the same; failsafe times within 0.6 s. Parameter ranges are not compared: "
             "PARAM_VALUE carries only the value and the type. The firmware is the reference: "
             "every difference has its reason (`KNOWN_DIFFERENCES` and `PARAM_REASONS` in "
             "`sitl_rover/conformance.py`).", "",
             f"- firmware: {fw_label}",
             f"- rows: {len(rows)}, same: {same}, different: {len(rows) - same}, "
             f"unexplained: {len(unexpl)}",
             f"- generated: {meta.get('date')} from commit {meta.get('commit')}", "",
             "| item | firmware | rover-sitl | same | reason of the difference |",
             "|---|---|---|---|---|"]
    for k, a, b, ok, why in rows:
        lines.append(f"| `{k}` | {_fmt(a)} | {_fmt(b)} | {'yes' if ok else 'no'} | {why} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def main(argv: list[str] | None = None) -> int:
    from rover_common.cli import ArgumentParser

    ap = ArgumentParser(prog="python -m sitl_rover.conformance", description=__doc__.split("\n")[0])
    ap.add_argument("--firmware", default=str(DEFAULT_FIRMWARE), metavar="PATH",
                    help="ArduPilot Rover SITL binary")
    ap.add_argument("--out", default=str(REPO / "docs" / "ARDUPILOT_CONFORMANCE.md"),
                    metavar="MD", help="the generated table")
    ap.add_argument("--json", default=None, metavar="PATH", help="raw results of both sessions")
    ap.add_argument("--quick", action="store_true", help="shorter rate measurements")
    args = ap.parse_args(argv)
    if not Path(args.firmware).is_file():
        print(f"conformance: error: firmware {args.firmware} not found", file=sys.stderr)
        return 2
    results = {}
    with tempfile.TemporaryDirectory(prefix="conformance-") as d:
        for label, start in (("firmware", lambda: start_firmware(args.firmware, d)),
                             ("rover-sitl", lambda: start_emulation(d))):
            v = start()
            try:
                if not v.wait_ready(120.0):
                    print(f"conformance: error: {label} did not start:\n"
                          + (Path(d) / f"{v.label}.log").read_text(errors="replace")[-2000:],
                          file=sys.stderr)
                    return 1
                print(f"conformance: session against {label} (TCP {v.port})", flush=True)
                results[label] = run_session(v.port, args.quick)
            finally:
                v.stop()
    from .firmware import defaults_files, read_parm

    prov: dict[str, str] = {}
    for f in defaults_files(Path(args.firmware), []):
        for name in read_parm(f):
            prov[name] = f.name
    rows = compare(results["firmware"], results["rover-sitl"], prov)
    label = results["firmware"].get("autopilot_version.version", "?")
    write_markdown(Path(args.out), rows, f"{args.firmware} (flight_sw_version {label})",
                   {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                    "commit": _git_commit()})
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str) + "\n")
    unexpl = [r for r in rows if not r[3] and r[4] == "UNEXPLAINED"]
    print(f"conformance: {len(rows)} rows, {sum(1 for r in rows if r[3])} same, "
          f"{len(unexpl)} unexplained; wrote {args.out}", flush=True)
    for r in unexpl:
        print(f"  UNEXPLAINED {r[0]}: firmware {_fmt(r[1])}, rover-sitl {_fmt(r[2])}")
    return 1 if unexpl else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
