"""Telemetry streams (reference section 1): groups, per-channel schedules, message builders.

Rover defaults: every group at `SRn_<group>` Hz (1 Hz, PARAMS 10), HEARTBEAT always 1 Hz (not
streamed). REQUEST_DATA_STREAM sets a group's rate on the channel it arrived on; the
SET_MESSAGE_INTERVAL command sets one message. All times are boot-clock (simulated) seconds.

NED conversion (contracts section 2): north = y, east = x, down = -z, yaw_ned = pi/2 - psi,
NED yaw rate = -ENU yaw rate. Geodetic position: a flat-earth offset around the home origin.
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.angles import wrap_2pi, wrap_pi
from rover_model.vehicle import IPSI, IR, IVX, IVY, IX, IY

# group -> (MAV_DATA_STREAM id, messages of the Rover build that this SITL can produce)
GROUPS: dict[str, tuple[int, tuple[str, ...]]] = {
    "RAW_SENS": (1, ("RAW_IMU", "SCALED_IMU2", "SCALED_PRESSURE")),
    "EXT_STAT": (2, ("SYS_STATUS", "POWER_STATUS", "MEMINFO", "MISSION_CURRENT", "GPS_RAW_INT")),
    "RC_CHAN": (3, ("SERVO_OUTPUT_RAW", "RC_CHANNELS")),
    "RAW_CTRL": (4, ("RC_CHANNELS_SCALED",)),
    "POSITION": (6, ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")),
    "EXTRA1": (10, ("ATTITUDE", "SIMSTATE", "AHRS2")),
    "EXTRA2": (11, ("VFR_HUD",)),
    "EXTRA3": (12, ("AHRS", "SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT", "VIBRATION")),
}
STREAM_ID_TO_GROUP = {sid: g for g, (sid, _) in GROUPS.items()}

MSG_IDS = {
    "HEARTBEAT": 0, "SYS_STATUS": 1, "SYSTEM_TIME": 2, "GPS_RAW_INT": 24, "RAW_IMU": 27,
    "SCALED_PRESSURE": 29, "ATTITUDE": 30, "MISSION_CURRENT": 42, "POWER_STATUS": 125,
    "MEMINFO": 152, "LOCAL_POSITION_NED": 32, "GLOBAL_POSITION_INT": 33,
    "RC_CHANNELS_SCALED": 34, "SERVO_OUTPUT_RAW": 36, "RC_CHANNELS": 65, "VFR_HUD": 74,
    "AUTOPILOT_VERSION": 148, "EKF_STATUS_REPORT": 193, "HOME_POSITION": 242,
    "SCALED_IMU2": 116, "BATTERY_STATUS": 147, "AHRS": 163, "SIMSTATE": 164, "AHRS2": 178,
    "VIBRATION": 241, "EXTENDED_SYS_STATE": 245,
}
"""Messages this SITL can send on request (REQUEST_MESSAGE / SET_MESSAGE_INTERVAL)."""
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}
STREAMABLE = frozenset(MSG_IDS) - {"AUTOPILOT_VERSION", "HOME_POSITION"}
MSG_GROUP = {m: g for g, (_, ms) in GROUPS.items() for m in ms}

EARTH_RADIUS_M = 6378137.0
FIRMWARE_VERSION = (4, 6, 0)
_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
"""Only what this vehicle implements (no position targets, fence, rally, FTP or compass
calibration, which the firmware also advertises)."""
BATTERY_MV = 12600
BATTERY_REMAINING_PCT = 100
"""A full, healthy battery (BATT_MONITOR 4: voltage and current; the model has no drain)."""


class StreamSchedule:
    """Per-channel message intervals (s, 0 = off) and next due times."""

    def __init__(self, group_rates_hz: dict[str, float], now_s: float = 0.0):
        self.interval: dict[str, float] = {"HEARTBEAT": 1.0}
        for g, (_, msgs) in GROUPS.items():
            r = group_rates_hz.get(g, 0.0)
            for m in msgs:
                self.interval[m] = 1.0 / r if r > 0 else 0.0
        self.next_due: dict[str, float] = {m: now_s for m in self.interval}
        self.next_any = now_s

    def set_interval(self, name: str, interval_s: float, now_s: float) -> None:
        self.interval[name] = max(interval_s, 0.0)
        self.next_due[name] = now_s
        self.next_any = min(self.next_any, now_s)

    def set_group_rate(self, group: str, rate_hz: float, now_s: float) -> None:
        for m in GROUPS[group][1]:
            self.set_interval(m, 1.0 / rate_hz if rate_hz > 0 else 0.0, now_s)

    def due(self, now_s: float) -> list[str]:
        """Messages due at `now_s`, advancing their schedule (no burst catch-up)."""
        if now_s + 1e-9 < self.next_any:
            return []
        out = []
        nxt = math.inf
        for m, iv in self.interval.items():
            if iv <= 0:
                continue
            t = self.next_due[m]
            if now_s + 1e-9 >= t:
                out.append(m)
                t += iv
                if t < now_s:
                    t = now_s + iv
                self.next_due[m] = t
            if t < nxt:
                nxt = t
        self.next_any = nxt
        return out




class TelemetryBuilder:
    """Builds pymavlink message objects from the SITL's state (`sitl` duck type)."""

    def __init__(self, sitl):
        self.s = sitl
        lat0 = sitl.home[0]
        self._m_per_deg_lat = EARTH_RADIUS_M * math.pi / 180.0
        self._m_per_deg_lon = self._m_per_deg_lat * math.cos(math.radians(lat0))

    # -- kinematics in MAVLink frames ------------------------------------------------------
    def latlon(self, x_e: float, y_n: float) -> tuple[float, float]:
        lat0, lon0, _ = self.s.home
        return lat0 + y_n / self._m_per_deg_lat, lon0 + x_e / self._m_per_deg_lon

    def ned(self):
        """(north, east, vn, ve, yaw_ned, yawspeed_ned, speed_body_x)."""
        st = self.s.body.state
        psi = st[IPSI]
        c, sn = math.cos(psi), math.sin(psi)
        ve = st[IVX] * c - st[IVY] * sn
        vn = st[IVX] * sn + st[IVY] * c
        return st[IY], st[IX], vn, ve, wrap_pi(math.pi / 2 - psi), -st[IR], st[IVX]

    def build(self, name: str):
        return getattr(self, "m_" + name)()

    # -- messages --------------------------------------------------------------------------
    def m_HEARTBEAT(self):
        ap = self.s.ap
        return mavlink.MAVLink_heartbeat_message(
            self.s.mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ap.base_mode(), ap.mode,
            ap.system_status(), 3)

    def m_SYS_STATUS(self):
        ap = self.s.ap
        present = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                   | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
                   | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        # ArduPilot sets the GEOFENCE health bit whenever the fence has not failed
        health = present | mavlink.MAV_SYS_STATUS_GEOFENCE
        if ap.fs_bits & 1 or ap.last_rc_s is None:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        if ap.prearm_failures(self.s.clock.t_s):
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        enabled = present
        return mavlink.MAVLink_sys_status_message(present, enabled, health, 100, BATTERY_MV, 0,
                                                  BATTERY_REMAINING_PCT, 0, 0, 0, 0, 0, 0)

    def m_BATTERY_STATUS(self):
        cells = [BATTERY_MV] + [65535] * 9
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_UNKNOWN, mavlink.MAV_BATTERY_TYPE_UNKNOWN, 32767,
            cells, 0, 0, 0, BATTERY_REMAINING_PCT)

    def m_EXTENDED_SYS_STATE(self):
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, mavlink.MAV_LANDED_STATE_UNDEFINED)

    def m_AHRS(self):
        return mavlink.MAVLink_ahrs_message(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def m_AHRS2(self):
        n, e, _, _, yaw, _, _ = self.ned()
        lat, lon = self.latlon(e, n)
        return mavlink.MAVLink_ahrs2_message(0.0, 0.0, yaw, self.s.home[2], int(round(lat * 1e7)),
                                             int(round(lon * 1e7)))

    def m_SIMSTATE(self):
        n, e, _, _, yaw, yawspeed, _ = self.ned()
        lat, lon = self.latlon(e, n)
        return mavlink.MAVLink_simstate_message(0.0, 0.0, yaw, 0.0, 0.0, -9.80665, 0.0, 0.0,
                                                yawspeed, int(round(lat * 1e7)),
                                                int(round(lon * 1e7)))

    def m_VIBRATION(self):
        return mavlink.MAVLink_vibration_message(self.s.clock.boot_us, 0.0, 0.0, 0.0, 0, 0, 0)

    def m_SCALED_IMU2(self):
        st = self.s.body.state
        return mavlink.MAVLink_scaled_imu2_message(self.s.clock.boot_ms, 0, 0, -1000, 0, 0,
                                                   int(-st[IR] * 1000), 200, 0, -400, 2500)

    def m_POWER_STATUS(self):
        return mavlink.MAVLink_power_status_message(5000, 0, 0)

    def m_MEMINFO(self):
        return mavlink.MAVLink_meminfo_message(0, 65535, 131072)

    def m_MISSION_CURRENT(self):
        # no mission (MISSION_COUNT is 0): seq 0, total 0, MISSION_STATE_NO_MISSION
        return mavlink.MAVLink_mission_current_message(0, 0, 1, 0)

    def m_SYSTEM_TIME(self):
        return mavlink.MAVLink_system_time_message(self.s.unix_usec(), self.s.clock.boot_ms)

    def m_GPS_RAW_INT(self):
        n, e, vn, ve, yaw, _, _ = self.ned()
        lat, lon = self.latlon(e, n)
        spd = math.hypot(vn, ve)
        cog = int(math.degrees(wrap_2pi(math.atan2(ve, vn))) * 100) % 36000 if spd > 0.05 else 0
        return mavlink.MAVLink_gps_raw_int_message(
            self.s.clock.boot_us, 3, int(lat * 1e7), int(lon * 1e7), int(self.s.home[2] * 1000),
            121, 200, int(spd * 100), cog, 10)

    def m_RAW_IMU(self):
        st = self.s.body.state
        return mavlink.MAVLink_raw_imu_message(self.s.clock.boot_us, 0, 0, -1000, 0, 0,
                                               int(-st[IR] * 1000), 200, 0, -400)

    def m_SCALED_PRESSURE(self):
        return mavlink.MAVLink_scaled_pressure_message(self.s.clock.boot_ms, 1013.25, 0.0, 2500)

    def m_ATTITUDE(self):
        _, _, _, _, yaw, yawspeed, _ = self.ned()
        return mavlink.MAVLink_attitude_message(self.s.clock.boot_ms, 0.0, 0.0, yaw, 0.0, 0.0,
                                                yawspeed)

    def m_GLOBAL_POSITION_INT(self):
        n, e, vn, ve, yaw, _, _ = self.ned()
        lat, lon = self.latlon(e, n)
        hdg = int(round(math.degrees(wrap_2pi(yaw)) * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.s.clock.boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(self.s.home[2] * 1000), 0, int(round(vn * 100)), int(round(ve * 100)), 0, hdg)

    def m_LOCAL_POSITION_NED(self):
        n, e, vn, ve, _, _, _ = self.ned()
        return mavlink.MAVLink_local_position_ned_message(self.s.clock.boot_ms, n, e, 0.0, vn,
                                                          ve, 0.0)

    def m_VFR_HUD(self):
        _, _, vn, ve, yaw, _, vx = self.ned()
        spd = math.hypot(vn, ve)
        heading = int(math.degrees(wrap_2pi(yaw))) % 360
        return mavlink.MAVLink_vfr_hud_message(spd, spd, heading, self.s.ap.vfr_throttle,
                                               self.s.home[2], 0.0)

    def m_RC_CHANNELS(self):
        r = self.s.ap.radio_in
        vals = [min(max(int(v), 0), 65535) for v in r] + [0, 0]
        # chancount: the channels of ArduPilot SITL's simulated receiver (8)
        return mavlink.MAVLink_rc_channels_message(self.s.clock.boot_ms, 8, *vals, 255)

    def m_SERVO_OUTPUT_RAW(self):
        sv = [min(max(int(v), 0), 65535) for v in self.s.ap.servo]
        return mavlink.MAVLink_servo_output_raw_message(self.s.clock.boot_us & 0xFFFFFFFF, 0,
                                                        *sv)

    def m_RC_CHANNELS_SCALED(self):
        ap = self.s.ap
        st = int(ap.steering / 4500 * 10000)
        th = int(ap.throttle / 100 * 10000)
        return mavlink.MAVLink_rc_channels_scaled_message(self.s.clock.boot_ms, 0, st, 0, th, 0,
                                                          0, 0, 0, 0, 255)

    def m_EKF_STATUS_REPORT(self):
        return mavlink.MAVLink_ekf_status_report_message(831, 0.01, 0.01, 0.01, 0.0, 0.0)

    def m_HOME_POSITION(self):
        lat, lon, alt = self.s.home
        return mavlink.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000), 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.s.clock.boot_us)

    def m_AUTOPILOT_VERSION(self):
        ma, mi, pa = FIRMWARE_VERSION
        sw = (ma << 24) | (mi << 16) | (pa << 8) | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES, sw, 0, 0, 0, list(b"rsitl\0\0\0"), [0] * 8, [0] * 8, 0, 0,
            0x5349544C0000 + self.s.instance, [0] * 18)
