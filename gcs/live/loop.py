"""The live ground-control loop: mocap frame -> filter -> controller -> RC override.

One `VehicleLoop` per vehicle; `run_loops` multiplexes any number of them in one thread (the
fleet benchmark drives 10+ rovers from one process). Zenoh callbacks only enqueue raw payloads;
everything else (decoding, filtering, control, MAVLink, logging) runs on the loop's thread, so
a frame is turned into an override without a thread hop beyond the queue.

Timing: the filter's dt comes from the mocap stamps; the controller runs at `control_rate_hz`
on the stamps' clock (SITL sim time at any speedup); between control ticks, and whenever the
mocap stalls, the last command (or neutral while holding) is re-sent on wall time scaled by the
expected speedup, so the vehicle always sees >= `override_hz` overrides in its own clock.
"""
from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rover_common.config import field_range
from rover_common.zenoh_session import (ESTIMATE_SCHEMA, MAX_PAYLOAD_BYTES, TRUTH_SCHEMA,
                                        decode, encode, estimate_key, pose_key, truth_key)

from . import supervisor as sup
from . import vision
from .mocap_input import PoseIntake, SizeGate
from .mavlink_client import ROVER_MODES, MavlinkClient, MavlinkError, mavlink
from .params import (OPTIONAL_PARAMS, REQUIRED_PARAMS, RcCalibration, calibration_from_params,
                     check_params, neutral_rc, rc_for_servo)
from .runlog import (EVENTS_NAME, POSE_LOG_NAME, RUN_LOG_NAME, TLOG_NAME, EventLog, RunLog,
                     open_pose_log, write_summary)
from .stalls import StallMeter


@dataclass(frozen=True)
class LiveConfig:
    """`gcs:` section of config/gcs/*.yaml (times in the vehicle's clock unless `_wall`)."""

    path: str = "sine:amplitude=1,wavelength=8,length=32"
    filter: str = "ekf_b_adp"
    controller: str = "stanley"
    vehicle_profile: str = "dcsc_rover"
    v_ref_mps: float = field_range(0.0, 5.0, default=0.4)
    control_rate_hz: float = field_range(0.5, 200.0, default=10.0)
    override_hz: float = field_range(2.0, 200.0, default=10.0)
    heartbeat_hz: float = field_range(0.2, 10.0, default=1.0)
    servo_rate_hz: float = field_range(0.0, 100.0, default=20.0)
    duration_s: float = field_range(0.0, None, default=0.0)
    """Stop after this much mocap time (0 = at the path's end only)."""
    max_duration_s: float = field_range(0.0, None, default=600.0)
    init_frames: int = field_range(1, 50, default=5)
    """Valid frames (vehicle at rest) whose median initialises the filter."""
    first_frame_timeout_wall_s: float = field_range(0.1, 120.0, default=15.0)
    p0_diag: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    filter_params: dict = field(default_factory=dict)
    controller_params: dict = field(default_factory=dict)
    safety: sup.SafetyLimits = sup.SafetyLimits()
    arm_force: bool = False
    end_neutral_s: float = field_range(0.0, 10.0, default=0.3)
    max_hold_s: float = field_range(0.0, None, default=10.0)
    """A safety hold lasting longer than this (vehicle time) ends the run (exit 4); 0 = never."""
    source_system: int = field_range(1, 255, default=255)
    vision: Literal["off", "vision_position_estimate", "odometry"] = "off"
    """Mocap poses to the vehicle's EKF: off, vision_position_estimate or odometry (gcs.live.vision)."""
    vision_rate_hz: float = field_range(0.0, 100.0, default=30.0)
    vehicle_params: dict = field(default_factory=dict)
    """Vehicle parameters set at start-up when they differ (the profile's lab settings)."""
    arm_wait_s: float = field_range(0.0, 600.0, default=0.0)
    """Retry a refused arming for this long (wall s): pre-arm checks that pass only later."""
    progress_every_s: float = field_range(0.0, None, default=2.0)


def load_live_config(path: str | Path | None) -> LiveConfig:
    from rover_common.config import ConfigError, from_mapping, load_yaml

    if path is None:
        return LiveConfig()
    data = load_yaml(path)
    if not isinstance(data, dict) or "gcs" not in data:
        raise ConfigError(f"{path}: missing top-level key 'gcs'")
    try:
        return from_mapping(LiveConfig, data["gcs"])
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


class _Truth:
    """Recent SITL truth samples (t, x, y, yaw) for matching to mocap stamps."""

    def __init__(self, n: int = 400):
        self.buf: collections.deque = collections.deque(maxlen=n)

    def add(self, t, x, y, yaw):
        self.buf.append((t, x, y, yaw))

    def at(self, t: float):
        # a snapshot: `add` runs on the Zenoh callback thread (list() copies the deque in one
        # C call under the GIL; iterating the deque itself raised "deque mutated during iteration")
        buf = list(self.buf)
        if not buf:
            return None
        best = min(buf, key=lambda r: abs(r[0] - t))
        return best if abs(best[0] - t) < 0.2 else None


class VehicleLoop:
    """State machine of one vehicle's live run (set-up, drive, hold, finish)."""

    def __init__(self, name: str, cfg: LiveConfig, client: MavlinkClient | None, run_dir: Path,
                 zsession=None, dry_run: bool = False, echo: bool = True, t_wall0: float | None = None,
                 plots: bool = True):
        from gcs import controllers as ctl
        from gcs.command_map import make_command_map, to_pwm
        from gcs.paths import make_path
        from rover_model.vehicle import load_vehicle

        self.name, self.cfg, self.client, self.run_dir = name, cfg, client, Path(run_dir)
        self.dry_run, self.make_plots = dry_run, plots
        self.log = EventLog(self.run_dir / EVENTS_NAME, echo=echo, prefix=f"{name}: ")
        self.path = make_path(cfg.path)
        self.vehicle = load_vehicle(cfg.vehicle_profile)
        self.cmap = make_command_map(self.vehicle)
        self._to_pwm = to_pwm
        # config/controllers/<name>.yaml holds the tuned defaults (pure pursuit: l_d 0.5 m, since
        # Table 6.2's 0.1 m is shorter than l_r and loses the path on noisy estimates)
        spec0 = ctl.get(cfg.controller) if cfg.controller in ctl.CONTROLLERS else None
        self.ctl_spec, self.ctl_params = ctl.load_controller(
            cfg.controller, self.vehicle,
            {**(_ctl_defaults(spec0.params_cls, cfg) if spec0 else {}), **cfg.controller_params})
        self._is_done = ctl.is_done
        self.filter = _FilterRunner(cfg.filter, cfg.filter_params, cfg.vehicle_profile, 1.0 / cfg.control_rate_hz)
        self.cal = RcCalibration()
        self.q: queue.SimpleQueue | None = None
        self.zs = zsession
        self._pub = None
        self._subs: list = []
        self.truth = _Truth()
        self.limits = cfg.safety
        self.sv = sup.start(time.monotonic())
        # the Zenoh boundary (gcs.live.mocap_input) and the supervisor's own deadline
        self.intake = PoseIntake(speedup=cfg.safety.expected_speedup)
        self.gate = SizeGate()
        self.watchdog: sup.Watchdog | None = None
        self.rc_lock = threading.Lock()
        self.last_tick_wall = time.monotonic()
        self.filter_reinits = 0
        self.internal_errors = 0
        self.phase = "setup"
        self.exit_reason = ""
        self.exit_code = 0
        # run state
        self.init_buf: list[tuple[float, float, float]] = []
        self.belief = None
        self.t_prev: float | None = None
        self.t_start: float | None = None
        self.ctrl_state = None
        self.ctrl_k = -(10 ** 12)
        self.cmd_servo = (float(self.vehicle.steer_trim), float(self.vehicle.throttle_trim))
        self.cmd_rc: tuple[int, int] = neutral_rc(self.cal)
        self.cmd_delta_v = (0.0, 0.0)
        self.last_override_wall = -math.inf
        self.last_hb_sent_wall = -math.inf
        self.last_progress_wall = time.monotonic()
        self.want_mode: int | None = None
        self.mode_req_wall = -math.inf
        self.n_frames = 0
        self.n_valid = 0
        self.n_rejected = 0
        self.n_overrides = 0
        self.n_ctrl = 0
        self.n_estimates = 0
        self.latency_s: list[float] = []
        self.latency_from_wall = -math.inf   # frames received earlier are not timed
        self.latency_split: list[tuple[float, float]] = []   # (queue wait, processing) s
        self._t_deq = 0.0
        self.sent_at_seq: dict[int, float] = {}
        self.hold_events = 0
        self.hold_since_wall: float | None = None
        self.drive_wall = math.inf
        self.est_last: np.ndarray | None = None
        self.var_last: np.ndarray | None = None
        self.runlog = RunLog(self.run_dir / RUN_LOG_NAME)
        self.poselog = open_pose_log(self.run_dir)
        self.stats: dict[str, Any] = {}
        self.param_report = None
        self.rover3 = False
        self.vision = None
        self.pose_last: tuple[float, float, float, float] | None = None   # (t, x, y, yaw), live page
        self.n_inliers = 0
        self.n_inlier_known = 0
        self.stalls = StallMeter(cfg.control_rate_hz, cfg.safety.expected_speedup)
        self.mcap = None   # gcs.live.mcap_log.RunMcap: run.mcap written from the logs in `finish`
        self.label = ""   # the trial's description in plot titles (e.g. the mocap disturbance)

    # --- set-up ----------------------------------------------------------------------------
    def setup_vehicle(self, hb_timeout_s: float = 15.0) -> None:
        """Heartbeat, parameters and their checks, telemetry rates; raises MavlinkError."""
        c = self.client
        if c is None:
            self.log("no vehicle link (--master none): dry run with default RC calibration")
            return
        st = c.wait_heartbeat(hb_timeout_s)
        self.log(f"heartbeat from sysid {st.target_system}/{st.target_component} type {st.vehicle_type} "
                 f"autopilot {st.autopilot} mode {st.mode_name} {'armed' if st.armed else 'disarmed'}")
        vals = c.read_params(REQUIRED_PARAMS + OPTIONAL_PARAMS, timeout_s=5.0)
        rep = check_params(vals, self.cfg.source_system, self.cfg.override_hz)
        self.param_report = rep
        self.log("parameters: " + ", ".join(f"{k}={v:g}" for k, v in sorted(vals.items())))
        for w in rep.warnings:
            self.log(f"WARNING: {w}")
        if not rep.ok:
            raise MavlinkError("parameter check failed: " + "; ".join(rep.errors))
        self.cal = calibration_from_params(vals)
        self.rover3 = rep.firmware_major == 3
        self.cmd_rc = neutral_rc(self.cal)
        self.vision = vision.setup(self)
        if self.cfg.servo_rate_hz > 0:
            res = c.set_message_interval(mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, self.cfg.servo_rate_hz)
            if res != mavlink.MAV_RESULT_ACCEPTED:   # Rover 3.x: stream groups only
                c.request_data_stream(mavlink.MAV_DATA_STREAM_RC_CHANNELS, int(self.cfg.servo_rate_hz))

    def attach_zenoh(self, q: queue.SimpleQueue, idx: int) -> None:
        self.q = q
        if self.zs is None:
            return
        self._pub = self.zs.declare_publisher(estimate_key(self.name))

        on_pose = self.gate.pose_callback(q, idx)   # size check before any copy; bounded queue

        def on_truth(sample):
            try:
                if len(sample.payload) > MAX_PAYLOAD_BYTES:
                    return
                m = decode(bytes(sample.payload.to_bytes()), TRUTH_SCHEMA, ("t", "x", "y", "yaw"))
            except Exception:   # PayloadError, or a sample that cannot be read: ignored
                return
            self.truth.add(m["t"], m["x"], m["y"], m["yaw"])
        self._subs.append(self.zs.declare_subscriber(pose_key(self.name), on_pose))
        self._subs.append(self.zs.declare_subscriber(truth_key(self.name), on_truth))

    def start_driving(self) -> None:
        """MANUAL, neutral overrides, arm (skipped in a dry run)."""
        self.phase = "drive"
        self.drive_wall = time.monotonic()
        self._start_watchdog()
        if self.dry_run or self.client is None:
            self.log("dry run: not arming, no overrides will be sent")
            return
        c = self.client
        self._send_rc(*neutral_rc(self.cal))
        c.set_mode("MANUAL")
        self.want_mode = ROVER_MODES["MANUAL"]
        self._send_rc(*neutral_rc(self.cal))
        vision.arm_when_ready(c, self.cfg.arm_force, self.cfg.arm_wait_s,
                              lambda: vision.pump_poses(self), self.log)
        self.drive_wall = time.monotonic()
        self.log("MANUAL, armed: driving")

    def _start_watchdog(self) -> None:
        def send_neutral():
            if not self.dry_run and self.client is not None:
                with self.rc_lock:
                    self.client.send_rc_override(*neutral_rc(self.cal))

        def request_hold():
            if not self.dry_run and self.client is not None:
                with self.rc_lock:
                    self._request_mode(ROVER_MODES["HOLD"])

        self.last_tick_wall = time.monotonic()
        self.watchdog = sup.Watchdog(self.limits, override_hz=self.cfg.override_hz,
                                     last_valid_wall=lambda: self.intake.last_valid_wall,
                                     last_tick_wall=lambda: self.last_tick_wall,
                                     send_neutral=send_neutral, request_hold=request_hold,
                                     log=self.log).start()

    # --- per frame ------------------------------------------------------------------------
    def handle_pose(self, payload: bytes, wall_rx: float, control: bool = True) -> None:
        """One mocap frame: filter step (dt from the stamps), and, if `control` and the stamp
        crossed a control tick, the controller and an override. A burst of queued frames is
        filtered frame by frame but controlled once, on its newest frame. Never raises: a bug
        on one frame is counted (`internal_error`) and the loop goes on."""
        try:
            self._handle_pose(payload, wall_rx, control)
        except Exception as e:
            self.internal_errors += 1
            self.intake.reject("internal_error")
            self.n_rejected = self.intake.n_rejected
            if self.internal_errors <= 3:
                self.log(f"WARNING: internal error on a mocap frame (counted): {e!r}")

    def _handle_pose(self, payload: bytes, wall_rx: float, control: bool) -> None:
        self._t_deq = time.monotonic()
        fr, why = self.intake.accept(payload, wall_rx, initialising=self.belief is None)
        self.n_rejected = self.intake.n_rejected + sum(self.gate.too_large.values())
        if fr is None:
            if self.n_rejected <= 5:
                self.log(f"rejected mocap payload: {why}")
            return
        if fr.restarted:
            self.init_buf.clear()   # the stamps restarted during initialisation: start over
        m, t, valid, xyz = fr.msg, fr.t, fr.valid, [fr.x, fr.y, fr.yaw]
        if self.vision is not None:
            self.vision.on_pose(t, *xyz, valid)
        self.n_frames += 1
        self.n_valid += valid
        now = time.monotonic()
        self.sv = sup.on_frame(self.sv, t, now, valid)
        y = np.array(xyz, float) if valid else np.full(3, np.nan)
        self.pose_last = (t, float(y[0]), float(y[1]), float(y[2]))
        if self.belief is None:
            if valid:
                self.init_buf.append(tuple(y))
            if len(self.init_buf) >= self.cfg.init_frames:
                x0 = np.median(np.array(self.init_buf), axis=0)
                x0[2] = _circ_median(np.array(self.init_buf)[:, 2])
                self.belief = self.filter.init(x0, np.array(self.cfg.p0_diag))
                self.t_prev = t
                self.est_last, self.var_last = x0, np.array(self.cfg.p0_diag)
                self.log(f"filter {self.cfg.filter} initialised at ({x0[0]:.3f}, {x0[1]:.3f}, {x0[2]:.3f})")
            self._log_row(m, t, valid, y, None, {})
            return
        dt = max(t - self.t_prev, 0.0)
        self.t_prev = t
        if self.t_start is None and self.phase == "drive" and wall_rx >= self.drive_wall:
            self.t_start = t   # the run's clock starts with the first frame after arming
        info: dict = {}
        if dt > 0 or valid:
            self.belief, est, var, info = self.filter.step(self.belief, y, self.cmd_servo, max(dt, 1e-4))
            if info.get("reinit", 0.0) > 0:
                self.filter_reinits += 1
                if self.filter_reinits <= 5:
                    self.log(f"WARNING: filter {self.cfg.filter} not finite at t={t:.3f}: re-initialised")
            self.est_last, self.var_last = est, var
            self.n_estimates += 1
            ip = info.get("inlier_prob", math.nan)
            if math.isfinite(ip):
                self.n_inlier_known += 1
                self.n_inliers += ip >= 0.5
            self._publish(t, est, var, info, m.get("seq"))
        ctrl = False
        if self.phase == "drive" and control:
            k = math.floor(t * self.cfg.control_rate_hz + 0.25)
            if k > self.ctrl_k:
                self.ctrl_k = k
                ctrl = True
                self._control(t)
                if self.sv.action == "drive" and not self.dry_run and self.client is not None:
                    self._send_rc(*self.cmd_rc)
                    if wall_rx >= self.latency_from_wall:
                        now_s = time.monotonic()
                        self.latency_s.append(now_s - wall_rx)
                        self.latency_split.append((self._t_deq - wall_rx, now_s - self._t_deq))
                    if len(self.latency_s) > 100000:
                        del self.latency_s[:50000]
                    if fr.seq is not None:
                        self.sent_at_seq[fr.seq] = time.monotonic()
                        if len(self.sent_at_seq) > 100000:
                            self.sent_at_seq.clear()
        self._log_row(m, t, valid, y, info, {"ctrl": ctrl})
        if self.phase == "drive" and self.t_start is not None:
            el = t - self.t_start
            if self.cfg.duration_s > 0 and el >= self.cfg.duration_s:
                self.finish_request("duration reached")
            elif self.ctrl_state is not None and bool(np.all(self._is_done(self.ctrl_state, self.path))):
                self.finish_request("end of path")
            elif el >= self.cfg.max_duration_s:
                self.finish_request("max_duration_s reached")

    def _control(self, t: float) -> None:
        est = self.est_last
        (delta, v), self.ctrl_state = self.ctl_spec.step(self.ctrl_state, est[None, :], self.path,
                                                         self.ctl_params)
        delta, v = float(np.asarray(delta)[0]), float(np.asarray(v)[0])
        self.n_ctrl += 1
        if self.sv.action != "drive":
            # what a held vehicle does (ArduPilot's HOLD zeroes the throttle and centres the
            # steering; the overrides sent are neutral): the filter's input and the logged command
            # are that, not the controller's saturated steering, so the estimate does not drift and
            # a resume does not start at full lock
            delta, v = 0.0, 0.0
            sp, tp = float(self.vehicle.steer_trim), float(self.vehicle.throttle_trim)
        else:
            sp, tp = self._to_pwm(self.cmap, delta, v)
        self.cmd_delta_v = (delta, v)
        self.cmd_servo = (float(sp), float(tp))
        self.cmd_rc = rc_for_servo(float(sp), float(tp), self.cal)

    def _publish(self, t, est, var, info, seq) -> None:
        if self._pub is None:
            return
        self._pub.put(encode({"schema": ESTIMATE_SCHEMA, "name": self.name, "seq": seq, "t": t,
                              "x": float(est[0]), "y": float(est[1]), "yaw": float(est[2]),
                              "cov_diag": [float(v) for v in var],
                              "inlier_prob": _f(info.get("inlier_prob")),
                              "q_norm": _f(info.get("q_norm")), "filter": self.cfg.filter}))

    def _log_row(self, m, t, valid, y, info, extra) -> None:
        st = self.client.state if self.client is not None else None
        s1 = st.servo_pwm.get(1) if st and st.servo_pwm else None
        s3 = st.servo_pwm.get(3) if st and st.servo_pwm else None
        tr = self.truth.at(t)
        est, var = self.est_last, self.var_last
        cs = self.ctrl_state
        err = tlat = math.nan
        if tr is not None and est is not None:
            err = math.hypot(est[0] - tr[1], est[1] - tr[2])
        row = dict(wall_s=time.monotonic(), t=t, seq=m.get("seq"), mocap_x=y[0], mocap_y=y[1],
                   mocap_yaw=y[2], mocap_valid=valid, action=(self.sv.action if self.t_start is not None else "arming") if self.phase == "drive" else self.phase,
                   steer_pwm=self.cmd_servo[0], throttle_pwm=self.cmd_servo[1], rc1=self.cmd_rc[0],
                   rc3=self.cmd_rc[1], servo1=s1, servo3=s3, delta_rad=self.cmd_delta_v[0],
                   v_mps=self.cmd_delta_v[1], est_err_xy=err, truth_lateral_m=tlat, **extra)
        if est is not None:
            row.update(est_x=est[0], est_y=est[1], est_yaw=est[2], var_x=var[0], var_y=var[1], var_yaw=var[2])
        if info:
            row.update(inlier_prob=_f(info.get("inlier_prob")), q_norm=_f(info.get("q_norm")))
        if cs is not None and cs.lateral_m is not None:
            row.update(lateral_m=float(np.asarray(cs.lateral_m)[0]),
                       heading_err_rad=float(np.asarray(cs.heading_err_rad)[0]))
        if tr is not None:
            row.update(truth_t=tr[0], truth_x=tr[1], truth_y=tr[2], truth_yaw=tr[3])
        self.runlog.write(**row)
        # contract pose log (contracts 5): mocap pose + the actuator command in effect at the
        # stamp t, i.e. the zero-order hold of the last command SENT, as the SERVO1/SERVO3 PWM it
        # asks for through the autopilot's RC mapping (`rc_for_servo`). Not the last reported
        # SERVO_OUTPUT_RAW (servo1/servo3 of the run log): that report arrives at its own rate
        # (20 Hz) after the command, so sampling it at the mocap stamp lags the command by up to
        # a report period, which a diagnosis then reads as an effect
        # (`tests/test_diagnose_live_control.py` checks that the logged command never lags).
        if self.phase == "drive" and self.sv.action != "drive":
            sp, tp = float(self.vehicle.steer_trim), float(self.vehicle.throttle_trim)  # neutral sent on hold
        else:
            sp, tp = self.cmd_servo
        self.poselog.write(t, y[0], y[1], y[2], sp, tp, valid=float(valid),
                           seq=float(m["seq"]) if isinstance(m.get("seq"), (int, float)) else math.nan)

    # --- periodic --------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Safety, keep-alive overrides, GCS heartbeat, mode re-requests, progress."""
        self.last_tick_wall = now
        c = self.client
        if c is not None:
            if c.state.heartbeats:
                self.sv = sup.on_heartbeat(self.sv, c.state.last_heartbeat_wall)
            if now - self.last_hb_sent_wall >= 1.0 / self.cfg.heartbeat_hz:
                self.last_hb_sent_wall = now
                c.send_heartbeat()
        else:
            self.sv = sup.on_heartbeat(self.sv, now)   # no vehicle link (--master none): none to lose
        if self.phase not in ("drive",):
            return
        pos = (float(self.est_last[0]), float(self.est_last[1])) if self.est_last is not None else None
        var = (float(self.var_last[0]), float(self.var_last[1])) if self.var_last is not None else None
        vt = c.state.vehicle_time_s if c is not None else None
        self.sv, v = sup.check(self.sv, now, pos, var, self.limits, vt)
        wd = self.watchdog
        trips = wd.take_trips() if wd is not None else 0
        if not v.changed and wd is not None and wd.tripped and self.sv.action == "drive":
            self.sv, v = sup.force_hold(self.sv, now, wd.tripped)
            trips -= 1
        if trips > 0 and self.sv.action == "drive":   # a watchdog hold that cleared before this tick
            self.hold_events += trips
            self.log(f"SAFETY HOLD (watchdog, {trips}x, already cleared): the loop was late")
        if (self.phase == "drive" and self.sv.action == "drive" and not self.dry_run and self.client is not None
                and self.want_mode == ROVER_MODES["HOLD"]):
            # The watchdog's own HOLD request outlived its trip (it cleared before this tick, e.g.
            # while a fleet was arming): the loop decides, it drives, so the vehicle goes back to
            # MANUAL instead of sitting in HOLD under driving overrides (bench fleet: progress).
            self._request_mode(ROVER_MODES["MANUAL"])
        if not v.changed and self.intake.conflict and not (self.sv.latched and self.sv.action == "hold"):
            self.sv, v = sup.force_hold(self.sv, now, self.intake.conflict, latch=True)
        if v.changed:
            self._on_verdict(v)
            self.hold_since_wall = now if v.action == "hold" else None
        if (self.sv.action == "hold" and self.cfg.max_hold_s > 0 and self.hold_since_wall is not None
                and now - self.hold_since_wall > self.limits.wall_limit(self.cfg.max_hold_s)):
            self.finish_request(f"safety hold for more than {self.cfg.max_hold_s:g} s: {self.sv.reason}", code=4)
        if self.phase != "drive":
            return
        if not self.dry_run and c is not None:
            period = self.limits.wall_limit(1.0 / self.cfg.override_hz)
            if now - self.last_override_wall >= 1.1 * period:
                rc = self.cmd_rc if self.sv.action == "drive" else neutral_rc(self.cal)
                self._send_rc(*rc)
            if self.want_mode is not None and c.state.custom_mode != self.want_mode \
                    and now - self.mode_req_wall > self.limits.wall_limit(0.5):
                self._request_mode(self.want_mode)
        if self.cfg.progress_every_s and now - self.last_progress_wall >= self.cfg.progress_every_s:
            self.last_progress_wall = now
            self.log(self.progress_line())

    def progress_line(self) -> str:
        el = (self.t_prev - self.t_start) if (self.t_start is not None and self.t_prev is not None) else 0.0
        s = float(np.asarray(self.ctrl_state.s_m)[0]) if self.ctrl_state is not None else 0.0
        lat = float(np.asarray(self.ctrl_state.lateral_m)[0]) if (self.ctrl_state is not None and
                                                                   self.ctrl_state.lateral_m is not None) else math.nan
        return (f"t={el:6.1f} s  progress {s:5.1f}/{self.path.length:.1f} m  lateral {lat:+.3f} m  "
                f"frames {self.n_frames}  overrides {self.n_overrides}  {self.sv.action}")

    def _on_verdict(self, v: sup.Verdict, end_if_latched: bool = True) -> None:
        """Act on a supervisor verdict; a latched hold ends the run unless `end_if_latched` is
        False (the operator's hold from the live page: latched, and the run goes on)."""
        if v.action == "hold":
            self.hold_events += 1
            self.log(f"SAFETY HOLD: {v.reason}")
            self.cmd_delta_v = (0.0, 0.0)
            self.cmd_servo = (float(self.vehicle.steer_trim), float(self.vehicle.throttle_trim))
            if not self.dry_run and self.client is not None:
                self._send_rc(*neutral_rc(self.cal))
                self._request_mode(ROVER_MODES["HOLD"])
            if self.sv.latched and end_if_latched:
                self.finish_request(v.reason, code=4)
        elif v.action == "drive":
            self.log(f"SAFETY OK: {v.reason}; back to MANUAL")
            if not self.dry_run and self.client is not None:
                self._request_mode(ROVER_MODES["MANUAL"])
        elif v.action == "stop":
            self.log(f"STOP: {v.reason}")
            self.finish_request(v.reason, code=3)

    def _request_mode(self, num: int) -> None:
        """Non-blocking mode request (COMMAND_LONG + SET_MODE); re-sent from `tick` until seen."""
        c = self.client
        self.want_mode = num
        self.mode_req_wall = time.monotonic()
        c.conn.mav.command_long_send(c.state.target_system, c.state.target_component,
                                     mavlink.MAV_CMD_DO_SET_MODE, 0,
                                     mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, num, 0, 0, 0, 0, 0)
        if self.rover3:   # APMrover2 3.x: SET_MODE (no ACK; the heartbeat confirms)
            c.conn.mav.set_mode_send(c.state.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, num)

    def _send_rc(self, ch1: int, ch3: int) -> None:
        wd = self.watchdog
        if wd is not None and wd.tripped and self.phase == "drive":
            ch1, ch3 = neutral_rc(self.cal)   # the watchdog holds: nothing but neutral
        with self.rc_lock:
            self.client.send_rc_override(ch1, ch3)
        self.n_overrides += 1
        self.last_override_wall = time.monotonic()

    # --- finish ----------------------------------------------------------------------------
    def finish_request(self, reason: str, code: int = 0) -> None:
        if self.phase in ("finishing", "done"):
            return
        self.phase = "finishing"
        self.exit_reason = reason
        self.exit_code = code
        self.log(f"finishing: {reason}")

    def finish(self) -> dict:
        """Neutral, release overrides, disarm, close logs, summary and plots. Safe to call twice."""
        if self.phase == "done":
            return self.stats
        if self.phase != "finishing":
            # only an exit path that forgot to say why gets here: never report it as a success
            self.finish_request(self.exit_reason or "ended without a reason (internal error)", code=1)
        if self.watchdog is not None:
            self.watchdog.stop()
            self.hold_events += self.watchdog.take_trips()   # trips the loop never saw
        c = self.client
        link_ok = c is not None and c.heartbeat_age_s() < max(self.limits.wall_limit(self.limits.heartbeat_timeout_s), 0.5)
        if c is not None and not self.dry_run and self.n_overrides == 0:
            self.log("never drove: nothing to release")
        elif c is not None and not self.dry_run:
            try:
                n_neutral = max(2, int(self.cfg.end_neutral_s * self.cfg.override_hz))
                for _ in range(n_neutral):
                    self._send_rc(*neutral_rc(self.cal))
                    c.poll()
                    time.sleep(self.limits.wall_limit(1.0 / self.cfg.override_hz))
                for _ in range(3):
                    c.release_rc_override()
                    self.n_overrides += 1
                    time.sleep(0.01)
                self.log("overrides released (0 on ch1/ch3)")
                if link_ok and c.state.armed:
                    ok = c.disarm(timeout_s=2.0)
                    if not ok:
                        ok = c.disarm(timeout_s=2.0, force=True)
                    self.log("disarmed" if ok else "WARNING: vehicle did not confirm disarm")
                elif not link_ok:
                    self.log("link lost: could not disarm; the vehicle's failsafe must stop it")
            except Exception as e:   # shutting down: report, never raise over the logs
                self.log(f"WARNING: shutdown step failed: {e}")
        self.phase = "done"
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.runlog.close()
        self.poselog.close()
        if self.mcap is not None:
            self.mcap.close()
        self.stats = self.summary()
        write_summary(self.run_dir, self.stats)
        if self.make_plots:
            try:
                from .plots import plot_run

                plot_run(self.run_dir, self.path, label=self.label)
            except Exception as e:
                self.log(f"WARNING: plots failed: {e}")
        self.log.close()
        return self.stats

    def summary(self) -> dict:
        from .runlog import read_run_log
        from gcs.metrics import rmse, tracking_errors

        d = read_run_log(self.run_dir / RUN_LOG_NAME)
        act = np.asarray(d["action"]).astype(str) if len(d["t"]) else np.array([])
        drive = np.isin(act, ["drive", "hold"]) if act.size else np.zeros(0, bool)
        t = d["t"][drive] if drive.size else np.zeros(0)
        res: dict[str, Any] = {"name": self.name, "filter": self.cfg.filter, "controller": self.cfg.controller,
                               "path": self.cfg.path, "path_length_m": self.path.length,
                               "exit_reason": self.exit_reason, "exit_code": self.exit_code,
                               "dry_run": self.dry_run, "speedup": self.limits.expected_speedup,
                               "mocap_frames": self.n_frames, "mocap_valid": self.n_valid,
                               "mocap_rejected": self.n_rejected, "control_steps": self.n_ctrl,
                               "rc_overrides_sent": self.n_overrides, "hold_events": self.hold_events,
                               "duration_s": float(t[-1] - t[0]) if t.size > 1 else 0.0,
                               "hold_share": float(np.mean(act[drive] == "hold")) if drive.any() else 0.0,
                               "v_ref_mps": self.cfg.v_ref_mps, "progress_m": 0.0,
                               "run_dir": str(self.run_dir), "tlog": str(self.run_dir / TLOG_NAME),
                               "run_log": str(self.run_dir / RUN_LOG_NAME),
                               "pose_log": str(self.run_dir / POSE_LOG_NAME),
                               "safety_events": [list(e) for e in self.sv.events],
                               "stalls": self.stalls.summary(), "ok": self.exit_code == 0,
                               "mocap_rejected_by_reason": {**self.intake.rejected,
                                                            **({"too_large": sum(self.gate.too_large.values())}
                                                               if sum(self.gate.too_large.values()) else {})},
                               "mocap_source": self.intake.src, "mocap_conflict": self.intake.conflict or None,
                               "mocap_init_restarts": self.intake.restarts,
                               "filter_reinits": self.filter_reinits, "internal_errors": self.internal_errors,
                               "watchdog": self.watchdog.stats() if self.watchdog is not None else None}
        if self.q is not None and hasattr(self.q, "dropped"):
            res["mocap_rejected_by_reason"]["queue_overflow"] = int(self.q.dropped)
            res["mocap_rejected"] = int(self.n_rejected + self.q.dropped)
        if self.client is not None:
            res["mavlink"] = {"sent": dict(self.client.sent_counts),
                              "received": dict(self.client.state.msg_counts),
                              "bad_data": self.client.state.bad_data}
        if self.latency_s:
            lat = np.array(self.latency_s) * 1e3
            res["frame_to_override_ms"] = {"p50": float(np.percentile(lat, 50)),
                                           "p99": float(np.percentile(lat, 99)), "n": int(lat.size)}
        res.update(rmse_lateral=None, rmse_orientation=None, rmse_estimate_xy=None,
                   rmse_lateral_estimate=None)
        if t.size > 2:
            est = np.stack([d["est_x"], d["est_y"], d["est_yaw"]], 1)[drive]
            e = tracking_errors(self.path, est)
            res["rmse_lateral_estimate"] = float(rmse(e.lateral_m))
            truth = np.stack([d["truth_x"], d["truth_y"], d["truth_yaw"]], 1)[drive]
            if np.isfinite(truth).all(axis=1).sum() > 2:
                te = tracking_errors(self.path, truth)
                res["rmse_lateral"] = float(rmse(te.lateral_m))
                res["rmse_orientation"] = float(rmse(te.heading_rad))
                res["rmse_estimate_xy"] = float(np.sqrt(np.nanmean(d["est_err_xy"][drive] ** 2)))
                res["truth_source"] = "sitl"
                fin = te.s_m[np.isfinite(te.s_m)]
                res["progress_m"] = float(fin[-1]) if fin.size else 0.0
            else:   # a real vehicle: no truth, the estimate's errors are all we have
                res["rmse_lateral"] = res["rmse_lateral_estimate"]
                res["rmse_orientation"] = float(rmse(e.heading_rad))
                res["truth_source"] = "none (errors of the estimate)"
                fin = e.s_m[np.isfinite(e.s_m)]
                res["progress_m"] = float(fin[-1]) if fin.size else 0.0
        return res


def _ctl_defaults(params_cls, cfg: LiveConfig) -> dict:
    import dataclasses

    names = {f.name for f in dataclasses.fields(params_cls)}
    out = {}
    if "v_ref_mps" in names:
        out["v_ref_mps"] = cfg.v_ref_mps
    if "dt_s" in names:
        out["dt_s"] = 1.0 / cfg.control_rate_hz
    return out


def _f(v) -> float:
    if v is None:
        return math.nan
    a = np.asarray(v, float).reshape(-1)
    return float(a[0]) if a.size else math.nan


def _circ_median(a: np.ndarray) -> float:
    return float(math.atan2(np.median(np.sin(a)), np.median(np.cos(a))))


class _FilterRunner:
    """The registered filter (filters.registry) for one vehicle (B = 1)."""

    def __init__(self, name: str, overrides: dict, vehicle, dt_nominal: float):
        from filters import registry

        self.name = name
        self.spec = registry.get(name)
        self.params = _default_filter_params(registry, name, vehicle, dt_nominal, overrides)

    def init(self, x0: np.ndarray, p0_diag: np.ndarray):
        return self.spec.init(np.asarray(x0, float)[None, :], np.diag(p0_diag)[None], self.params)

    def step(self, belief, y: np.ndarray, u_servo: tuple[float, float], dt: float):
        belief, info = self.spec.step(belief, np.asarray(y, float)[None, :],
                                      np.asarray(u_servo, float)[None, :], dt, self.params)
        x = np.asarray(belief.x)[0]
        P = np.asarray(belief.P)[0]
        d = info._asdict() if hasattr(info, "_asdict") else dict(info or {})
        return belief, x.copy(), np.diag(P).copy(), {k: _f(d.get(k)) for k in ("inlier_prob", "q_norm", "reinit")}


def _default_filter_params(registry, name, vehicle_name, dt, overrides):
    """Closed-loop defaults (thesis Table 6.2, eq. 3.9 on the PWM commands, Q = R = 1e-3 I, per
    0.1 s step as tuned), the same set `gcs.bench.tracking` uses, plus the config's overrides."""
    p = registry.default_params(name, vehicle=vehicle_name)
    if overrides:
        p = p.replace(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in overrides.items()})
    return p


def run_loops(loops: list[VehicleLoop], q: queue.SimpleQueue, stop: threading.Event,
              poll_s: float = 0.002, ui=None) -> None:
    """Drive every loop until all are done or `stop` is set (Ctrl-C / SIGTERM). `ui`: a
    `gcs.ui.hub.UiHub` serviced once per pass (never blocks)."""
    while not stop.is_set():
        active = [lp for lp in loops if lp.phase == "drive"]
        if not active:
            break
        try:
            items = [q.get(timeout=poll_s)]
        except queue.Empty:
            items = []
        # a pass has a budget: frames arriving faster than they are handled wait for the next
        # pass, so the safety checks and keep-alives of `tick` run whatever the input rate
        pass_end = time.monotonic() + max(poll_s, 0.02)
        while items and time.monotonic() < pass_end:
            try:
                while True:
                    items.append(q.get_nowait())
            except queue.Empty:
                pass
            # newest pose per vehicle: the only one that may trigger control
            last: dict[int, int] = {}
            for j, (i, kind, _, _) in enumerate(items):
                if kind == "pose":
                    last[i] = j
            for j, (i, kind, payload, wall) in enumerate(items):
                lp = loops[i]
                if kind == "pose" and lp.phase == "drive":
                    lp.handle_pose(payload, wall, control=last[i] == j)
            items = []
            try:
                items = [q.get_nowait()]   # frames that arrived meanwhile
            except queue.Empty:
                pass
        now = time.monotonic()
        for lp in loops:
            lp.stalls.observe(now, lp.phase == "drive")
            if lp.client is not None:
                lp.client.poll()
            lp.tick(now)
        if ui is not None:
            ui.service(loops, now)


def wait_for_init(loops: list[VehicleLoop], q: queue.SimpleQueue, stop: threading.Event,
                  timeout_wall_s: float, ui=None) -> None:
    """Feed frames until every filter is initialised (vehicles at rest, not armed yet)."""
    deadline = time.monotonic() + timeout_wall_s
    while not stop.is_set() and any(lp.belief is None for lp in loops):
        if time.monotonic() > deadline:
            missing = [lp.name for lp in loops if lp.belief is None]
            raise MavlinkError(f"no mocap poses for {', '.join(missing)} within {timeout_wall_s:g} s "
                               f"(is mocap-bridge publishing {pose_key(missing[0])}?)")
        try:
            i, kind, payload, wall = q.get(timeout=0.01)
            if kind == "pose":
                loops[i].handle_pose(payload, wall)
        except queue.Empty:
            pass
        now = time.monotonic()
        for lp in loops:
            if lp.client is not None:
                lp.client.poll()
            lp.tick(now)
        if ui is not None:
            ui.service(loops, now)
