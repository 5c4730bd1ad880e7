"""Mocap poses to the vehicle's EKF, as a motion-capture lab sends them, and the vehicle's
parameter settings from its connection profile.

A real ArduPilot Rover in a lab has no GPS: its EKF3 runs on the mocap through `VISO_TYPE 1`
(MAVLink) and `EK3_SRC1_POSXY 6` / `EK3_SRC1_YAW 6` (ExternalNav), docs/REAL_ROVER.md. The GCS
sends each valid mocap pose as `VISION_POSITION_ESTIMATE` (or `ODOMETRY`), in the vehicle's NED
frame: north = ENU y, east = ENU x, down = 0 (a ground vehicle), yaw_ned = pi/2 - yaw. Before the
first pose it sets the EKF origin (`SET_GPS_GLOBAL_ORIGIN`): without GPS the EKF has no origin and
therefore no position (ardupilot_rover.md 8). Invalid poses are not sent: the vehicle's own
vision-health timeout then takes over, as when a lab loses the markers. `reset_counter` counts
the jumps of the pose larger than `RESET_JUMP_M`, so the EKF steps instead of drifting there.

Rate: every pose up to `rate_hz` (vehicle time of the stamps); ArduPilot accepts up to about
50 Hz of external navigation.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

RESET_JUMP_M = 0.5
POS_STD_M = 0.005
YAW_STD_RAD = 0.01
MODES = ("off", "vision_position_estimate", "odometry")


@dataclass(frozen=True)
class NedPose:
    north_m: float
    east_m: float
    yaw_ned_rad: float


def enu_to_ned(x_m: float, y_m: float, yaw_rad: float) -> NedPose:
    """Contracts section 2: north = y, east = x, yaw_ned = pi/2 - yaw (wrapped to +-pi)."""
    a = math.pi / 2 - yaw_rad
    return NedPose(y_m, x_m, math.atan2(math.sin(a), math.cos(a)))


def pose_covariance(pos_std_m: float = POS_STD_M, yaw_std_rad: float = YAW_STD_RAD) -> list[float]:
    """Upper triangle (21) of the 6x6 pose covariance (x y z roll pitch yaw), row-major."""
    diag = [pos_std_m ** 2] * 3 + [yaw_std_rad ** 2] * 3
    out = []
    for i in range(6):
        for j in range(i, 6):
            out.append(diag[i] if i == j else 0.0)
    return out


class VisionForwarder:
    """Sends mocap poses to a `MavlinkClient`'s vehicle (`mode` one of `MODES`)."""

    def __init__(self, client, mode: str = "vision_position_estimate", rate_hz: float = 30.0,
                 origin: tuple[float, float, float] = (-35.363261, 149.165230, 584.0)):
        if mode not in MODES:
            raise ValueError(f"vision mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.client, self.mode, self.origin = client, mode, origin
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.last_t = -math.inf
        self.last = None
        self.reset_counter = 0
        self.sent = 0
        self.origin_sent = False
        self.cov = pose_covariance()

    def send_origin(self) -> None:
        c = self.client
        lat, lon, alt = self.origin
        c.conn.mav.set_gps_global_origin_send(c.state.target_system, int(round(lat * 1e7)),
                                              int(round(lon * 1e7)), int(round(alt * 1000)),
                                              int(time.time() * 1e6))
        self.origin_sent = True

    def on_pose(self, t_s: float, x_m, y_m, yaw_rad, valid: bool) -> bool:
        """Forward one mocap frame (stamp `t_s` in s); True if a message was sent."""
        if self.mode == "off" or not valid or self.client is None:
            return False
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (x_m, y_m, yaw_rad)):
            return False
        if t_s - self.last_t < self.period - 1e-9:
            return False
        if not self.origin_sent:
            self.send_origin()
        p = enu_to_ned(float(x_m), float(y_m), float(yaw_rad))
        if self.last is not None and math.hypot(p.north_m - self.last.north_m,
                                                p.east_m - self.last.east_m) > RESET_JUMP_M:
            self.reset_counter = (self.reset_counter + 1) % 256
        self.last, self.last_t = p, t_s
        usec = int(time.time() * 1e6)
        mav = self.client.conn.mav
        if self.mode == "vision_position_estimate":
            mav.vision_position_estimate_send(usec, p.north_m, p.east_m, 0.0, 0.0, 0.0,
                                              p.yaw_ned_rad, self.cov, self.reset_counter)
        else:
            h = p.yaw_ned_rad / 2
            nan = float("nan")
            mav.odometry_send(usec, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
                              p.north_m, p.east_m, 0.0, [math.cos(h), 0.0, 0.0, math.sin(h)],
                              nan, nan, nan, nan, nan, nan, self.cov, [nan] * 21,
                              self.reset_counter, mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)
        self.sent += 1
        return True


def apply_params(client, wanted: dict[str, float], log, timeout_s: float = 3.0) -> dict[str, float]:
    """Set the profile's vehicle parameters that differ; return the values read back. A name the
    vehicle lacks is logged and skipped (another firmware generation)."""
    if not wanted:
        return {}
    names = [n.upper() for n in wanted]
    have = client.read_params(names, timeout_s=timeout_s)
    for n in names:
        if n not in have:
            log(f"profile parameter {n}: the vehicle has no such parameter (skipped)")
            continue
        v = float(wanted[n] if n in wanted else wanted[n.lower()])
        if abs(have[n] - v) > 1e-6 * max(1.0, abs(v)):
            client.conn.mav.param_set_send(client.state.target_system, client.state.target_component,
                                           n.encode(), v, mavlink.MAV_PARAM_TYPE_REAL32)
            log(f"profile parameter {n}: {have[n]:g} -> {v:g}")
    got = client.read_params([n for n in names if n in have], timeout_s=timeout_s)
    for n, v in got.items():
        w = float(wanted.get(n, wanted.get(n.lower(), v)))
        if abs(v - w) > 1e-6 * max(1.0, abs(w)):
            log(f"WARNING: profile parameter {n} reads {v:g}, wanted {w:g}")
    return got


def arm_when_ready(client, force: bool, timeout_s: float, pump, log) -> None:
    """Arm, retrying every second until `timeout_s` (wall): a real Rover refuses to arm until
    its pre-arm checks pass (accelerometers consistent for 10 s after boot, vision healthy).
    `pump()` keeps mocap frames flowing (and forwarded) between the attempts."""
    from .mavlink_client import MavlinkError

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client.arm(force=force)
            return
        except MavlinkError as e:
            if time.monotonic() >= deadline:
                raise
            log(f"arming refused, retrying: {e}")
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            pump()


def setup(loop) -> VisionForwarder | None:
    """At a live loop's vehicle set-up: apply the config's `vehicle_params`, and return the pose
    forwarder its `vision` setting asks for (None when off)."""
    cfg, c = loop.cfg, loop.client
    if c is None:
        return None
    if cfg.vehicle_params:
        apply_params(c, {str(k).upper(): float(v) for k, v in cfg.vehicle_params.items()}, loop.log)
    if cfg.vision == "off":
        return None
    fwd = VisionForwarder(c, cfg.vision, cfg.vision_rate_hz)
    loop.log(f"mocap poses to the vehicle as {cfg.vision.upper()} at up to {cfg.vision_rate_hz:g} Hz")
    return fwd


def pump_poses(loop, wait_s: float = 0.01) -> None:
    """Process queued mocap frames without control (filter and forwarding only)."""
    import queue

    if loop.q is not None:
        try:
            _, kind, payload, wall = loop.q.get(timeout=wait_s)
            if kind == "pose":
                loop.handle_pose(payload, wall, control=False)
        except queue.Empty:
            pass
    else:
        time.sleep(wait_s)
    if loop.client is not None:
        loop.client.poll()
