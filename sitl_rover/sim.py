"""The SITL process core loop: physics, autopilot, MAVLink protocol handling, truth publishing.

Imperative shell around the pure parts (`autopilot.Autopilot`, `physics.RoverBody`,
`params.ParamStore`). One thread: the loop runs every due fixed physics step, then waits on the
sockets until the next step is due at the requested speedup. Incoming messages are handled
between steps at the current boot-clock time, so the same command stream at the same boot times
gives the same trajectory.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.config import ConfigError
from rover_common.zenoh_session import encode

from . import autopilot as apm
from .clock import BootClock, Pacer
from rover_model.effects import NO_EFFECTS, Effects
from .params import LINK_OF, LINKED, ParamSaver, ParamStore, build_specs, vehicle_from_params
from .physics import RoverBody, check_integrator_work
from . import security
from .telemetry import (GROUPS, MSG_GROUP, MSG_NAMES, STREAM_ID_TO_GROUP, STREAMABLE,
                        StreamSchedule, TelemetryBuilder)
from rover_model.vehicle import STATE_NAMES, VehicleParams

AVAILABLE_MODES_ID = 435
MSGS_PER_POLL = 32
"""Incoming messages handled per link poll at most (every few physics steps, and repeatedly
while the loop waits for the next step); the rest waits in the channel queues."""
POLL_BUDGET_S = 0.002
"""Wall time one poll between physics steps may spend on incoming messages (ArduPilot gives its
GCS receive task a time slice too); behind schedule a poll handles one small batch only, and a
poll while the loop waits uses only the time it would wait."""
PARAMS_PER_STEP = 10
"""PARAM_VALUEs sent per physics step during a list download (per channel)."""
NEUTRAL_TOLERANCE_US = 5.0
"""Largest allowed gap between the throttle servo's TRIM and the motor's neutral (us); a few us
are a slow creep at most, as an ESC's own dead band absorbs."""
PARAM_DRIP_BUDGET_S = 0.0005
"""Wall time per physics step that parameter downloads may take over all channels (ArduPilot
sends queued parameters within a time and bandwidth slice too), so a PARAM_REQUEST_LIST flood
costs the loop a bounded share."""
FTP_OPCODE_NAK = 129
FTP_ERR_FILE_NOT_FOUND = 10


@dataclass
class SitlConfig:
    name: str = "rover1"
    instance: int = 0
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    effects: Effects = NO_EFFECTS
    home: tuple[float, float, float] = (-35.363261, 149.165230, 584.0)
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate_hz: float = 240.0
    truth_hz: float = 120.0
    speedup: float = 1.0
    seed: int = 0
    params_path: str | None = None
    script: tuple | None = None
    """(t_s, steer_pwm, throttle_pwm) sequences: a scripted GCS (see `load_script`)."""


SCRIPT_RESEND_S = 0.1
"""A scripted command is re-sent as an RC override every 0.1 s of sim time (a 10 Hz GCS)."""


class ScriptError(ValueError):
    """A command script file is malformed; the message names the file and line."""


def load_script(path: str) -> tuple:
    """Read a CSV with columns t,steer_pwm,throttle_pwm (extra columns ignored; t increasing)."""
    import csv
    try:
        fh = open(path, newline="", encoding="utf-8")
    except OSError as e:
        raise ScriptError(f"{path}: cannot read command script: {e}") from None
    with fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ScriptError(f"{path}:1: empty command script")
    head = [h.strip() for h in rows[0]]
    try:
        ci = [head.index(c) for c in ("t", "steer_pwm", "throttle_pwm")]
    except ValueError:
        raise ScriptError(f"{path}:1: header must contain t,steer_pwm,throttle_pwm, got "
                          f"{','.join(head)}") from None
    ts, st, th = [], [], []
    for ln, row in enumerate(rows[1:], 2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            vals = [float(row[i]) for i in ci]
        except (ValueError, IndexError):
            raise ScriptError(f"{path}:{ln}: expected numbers in t,steer_pwm,throttle_pwm") \
                from None
        if not all(math.isfinite(v) for v in vals):
            raise ScriptError(f"{path}:{ln}: non-finite value")
        if ts and vals[0] < ts[-1]:
            raise ScriptError(f"{path}:{ln}: t goes backwards")
        if not (0 <= vals[1] <= 65533 and 0 <= vals[2] <= 65533):
            raise ScriptError(f"{path}:{ln}: PWM out of 0..65533")
        ts.append(vals[0])
        st.append(int(round(vals[1])))
        th.append(int(round(vals[2])))
    return tuple(ts), tuple(st), tuple(th)


def _finite_int(v, lo=-2 ** 31, hi=2 ** 32):
    """int(v) if v is a finite number in [lo, hi], else None."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or f < lo or f > hi:
        return None
    return int(f)


class Sitl:
    def __init__(self, cfg: SitlConfig, hub=None, truth_pub=None, log=None):
        self.cfg = cfg
        self.name = cfg.name
        self.instance = cfg.instance
        self.home = cfg.home
        self.log = log or _log_stderr
        specs = build_specs(cfg.vehicle, cfg.rate_hz, cfg.home)
        self.params = ParamStore(specs, cfg.params_path)
        self.base_vehicle = cfg.vehicle
        self.counts: dict[str, int] = {}
        check_integrator_work(cfg.vehicle, 1.0 / cfg.rate_hz)  # a too-stiff profile is fatal
        # an unreadable file (ParamFileError) is fatal; a bad line is a counted rejection
        self.params.load(check=lambda name, old: self._check_sim_params(name)
                         or self._neutral_error(name))
        for n in self.params.unknown_in_file:
            self.log(f"rover-sitl: warning: {cfg.params_path}: unknown parameter {n} ignored")
        for r in self.params.rejected_in_file:
            self.log(f"rover-sitl: warning: {r}")
        if self.params.rejected_in_file:
            self.count("param_file_rejected", len(self.params.rejected_in_file))
        vp = vehicle_from_params(cfg.vehicle, self.params)
        self.saver = ParamSaver(self.params)
        self.security = security.LinkSecurity(self.params, cfg.params_path, self.log,
                                              self.count)
        self.clock = BootClock(cfg.rate_hz)
        self.pacer = Pacer(cfg.speedup)
        x0 = [0.0] * 8
        x0[0], x0[1], x0[2] = cfg.start_pose
        self.body = RoverBody(vp, cfg.effects, tuple(x0))
        self.ap = apm.Autopilot(self.params, 0.0)
        # ArduPilot runs its main loop (RC read, failsafes, mode update, servo output) at
        # SCHED_LOOP_RATE (Rover 50 Hz): every `ap_every` physics steps here (48 Hz at 240 Hz)
        loop_hz = max(float(self.params["SCHED_LOOP_RATE"]), 1.0)
        self.ap_every = max(1, int(round(cfg.rate_hz / loop_hz)))
        self.tm = TelemetryBuilder(self)
        self._hb_mode = self.ap.mode
        self.hub = hub
        if hub is not None:
            self.security.apply(hub)
        self.truth_pub = truth_pub
        self.truth_seq = 0
        self.truth_period = 1.0 / cfg.truth_hz if cfg.truth_hz > 0 else 0.0
        self.next_truth = 0.0
        self.unix_base_us = int(time.time() * 1e6)
        self.errors_seen: set = set()
        self.stop_requested = False
        self.truth_log = None  # a PoseLogWriter (set by the shell)
        self.script = cfg.script
        self._script_i = 0
        self._script_next = 0.0
        if self.script is not None and self.script[0]:
            self.ap.set_mode(apm.MANUAL, "script")
            self.ap.arm_disarm(1, 0, 0.0)

    # -- small helpers ---------------------------------------------------------------------
    @property
    def sysid(self) -> int:
        return int(self.params["SYSID_THISMAV"])

    @property
    def mav_type(self) -> int:
        return mavlink.MAV_TYPE_SURFACE_BOAT if int(self.params["FRAME_CLASS"]) == 2 \
            else mavlink.MAV_TYPE_GROUND_ROVER

    def unix_usec(self) -> int:
        return self.unix_base_us + self.clock.boot_us

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def channels(self):
        return self.hub.channels if self.hub is not None else []

    def group_rates(self, ch) -> dict[str, float]:
        sr = 0 if ch.kind == "tcp" else 1  # SERIAL0 is the TCP port, the telemetry link SR1
        return {g: float(self.params[f"SR{sr}_{g}"]) for g in GROUPS}

    def send_text(self, severity: int, text: str) -> None:
        msg = mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0)
        for ch in self.channels():
            ch.send(msg)

    def flush_texts(self) -> None:
        if self.ap.texts:
            texts, self.ap.texts = self.ap.texts, []
            for sev, t in texts:
                self.send_text(sev, t)

    # -- one physics step ------------------------------------------------------------------
    def _script_step(self, t: float) -> None:
        ts, st, th = self.script
        i = self._script_i
        while i < len(ts) and ts[i] <= t + 1e-9:
            i += 1
        if i != self._script_i:
            self._script_i = i
            self._script_next = t  # a new row: send it now
        if i > 0 and t + 1e-9 >= self._script_next:
            self._script_next = t + SCRIPT_RESEND_S
            self.ap.handle_rc_override(int(self.params["SYSID_MYGCS"]),
                                       [st[i - 1], 65535, th[i - 1]] + [65535] * 5 + [0] * 10, t)

    def step(self) -> None:
        t = self.clock.t_s
        ap = self.ap
        if self.script is not None:
            self._script_step(t)
        if self.clock.steps % self.ap_every == 0:
            ap.update(t)
        p = self.body.params
        steer = ap.output_pwm(apm.FN_STEERING, p.steer_trim)
        thr = ap.output_pwm(apm.FN_THROTTLE, p.throttle_trim)
        prev = self.body.state
        st = self.body.step(steer, thr, t, self.clock.dt_s)
        if not (math.isfinite(st[0]) and math.isfinite(st[1]) and math.isfinite(st[2])
                and math.isfinite(st[3])):
            # cannot happen with a valid profile; never let NaN reach the GCS or the bridge
            self.count("physics_nonfinite")
            self._report_error("physics", FloatingPointError("non-finite state; vehicle stopped"))
            self.body.state = prev[:3] + (0.0,) * 5
        t = self.clock.advance()
        if ap.texts:
            self.flush_texts()
        if ap.mode != self._hb_mode:
            # ArduPilot announces a mode change with an immediate HEARTBEAT
            self._hb_mode = ap.mode
            if self.hub is not None:
                hb = self.tm.m_HEARTBEAT()
                for ch in self.hub.channels:
                    ch.send(hb)
        if self.hub is not None:
            self._telemetry(t)
        if self.truth_period > 0 and t + 1e-9 >= self.next_truth:
            self.next_truth += self.truth_period
            if self.next_truth < t:
                self.next_truth = t + self.truth_period
            if self.truth_pub is not None:
                self.publish_truth(t)
            if self.truth_log is not None:
                self.log_truth(t)

    def log_truth(self, t: float) -> None:
        st = self.body.state
        try:
            self.truth_log.write(t, st[0], st[1], st[2], self.body.u[0], self.body.u[1],
                                 vx=st[3], vy=st[4], yaw_rate=st[5], wheel_speed=st[6],
                                 steer_rad=st[7])
        except Exception as e:  # a full disk must not stop the vehicle
            self.count("truth_log_errors")
            self._report_error("truth log", e)

    def truth_payload(self, t: float) -> dict:
        st = self.body.state
        d = {"schema": "rover.truth/1", "seq": self.truth_seq, "t": t}
        for i, n in enumerate(STATE_NAMES):
            d[n] = st[i]
        d["steer_pwm"], d["throttle_pwm"] = self.body.u
        e = self.body.effects
        if e.forward_m or e.left_m:
            d["marker_x"], d["marker_y"] = self.body.marker_xy()
        return d

    def truth_bytes(self, t: float) -> bytes:
        """The truth payload as JSON bytes (fast path; `zenoh_session.encode` if not finite)."""
        st = self.body.state
        u = self.body.u
        vals = (t,) + tuple(st) + tuple(u)
        if not all(map(math.isfinite, vals)):
            return encode(self.truth_payload(t))
        s = (_TRUTH_FMT % ((self.truth_seq,) + vals))
        e = self.body.effects
        if e.forward_m or e.left_m:
            mx, my = self.body.marker_xy()
            s = s[:-1] + ',"marker_x":%r,"marker_y":%r}' % (mx, my)
        return s.encode()

    def publish_truth(self, t: float) -> None:
        self.truth_seq += 1
        try:
            # `pose_time_offset`: the pose stream (what the mocap bridge stamps poses with) runs
            # pose_lag_s behind the vehicle's clock; the truth log keeps the vehicle's
            self.truth_pub(self.truth_bytes(t + self.body.effects.pose_lag_s))
        except Exception as e:  # zenoh trouble must not stop the vehicle
            self.count("truth_errors")
            self._report_error("truth", e)

    def _telemetry(self, t: float) -> None:
        hub = self.hub
        if hub.new_channels:
            self._init_new_channels(t)
        cache: dict = {}
        drip_end = None
        for ch in hub.channels:
            if ch.param_queue:
                if drip_end is None:
                    drip_end = time.perf_counter() + PARAM_DRIP_BUDGET_S
                if time.perf_counter() < drip_end:
                    self._drip_params(ch, drip_end)
            sched = ch.sched
            if sched is None or t + 1e-9 < sched.next_any:
                continue
            for name in sched.due(t):
                msg = cache.get(name)
                if msg is None:
                    try:
                        msg = cache[name] = self.tm.build(name)
                    except Exception as e:  # e.g. a non-finite state: count, keep going
                        self.count("telemetry_errors")
                        self._report_error(f"telemetry {name}", e)
                        continue
                ch.send(msg)

    # -- parameters ------------------------------------------------------------------------
    def param_value_msg(self, name: str, index: int, reply_name: str | None = None):
        spec = self.params.spec(name)
        return mavlink.MAVLink_param_value_message(
            (reply_name or name).encode(), self.params[name], spec.ptype, len(self.params),
            index & 0xFFFF)

    def _drip_params(self, ch, until: float = math.inf) -> None:
        q = ch.param_queue
        n = 0
        for idx in q[:PARAMS_PER_STEP]:
            ch.send(self.param_value_msg(self.params.specs[idx].name, idx))
            n += 1
            if time.perf_counter() > until:
                break
        del q[:n]

    def _check_sim_params(self, name: str, dt_s: float | None = None) -> str | None:
        """Why the current SIM_* values are refused (model ranges, integrator work), or None."""
        if not name.startswith("SIM_"):
            return None
        try:
            vp = vehicle_from_params(self.base_vehicle, self.params)
            check_integrator_work(vp, dt_s if dt_s is not None else 1.0 / self.cfg.rate_hz)
        except ConfigError as e:
            return str(e)
        return None

    def _neutral_error(self, name: str) -> str | None:
        """Why the throttle servo's neutral (its TRIM, what every stop and failsafe outputs)
        would not be the motor's neutral (the model's throttle_trim), or None.

        A trim away from the ESC's neutral makes "stop" drive, so it is refused wherever it
        enters (PARAM_SET, .parm): no parameter may switch the stop on lost link off."""
        if not name.startswith(("SERVO", "SIM_THR_TRIM")):
            return None
        try:
            vp = vehicle_from_params(self.base_vehicle, self.params)
        except ConfigError as e:
            return str(e)
        if vp.input_units != "pwm":
            return None
        for ch in range(1, 17):
            if int(self.params[f"SERVO{ch}_FUNCTION"]) == apm.FN_THROTTLE:
                trim = self.params[f"SERVO{ch}_TRIM"]
                if abs(trim - vp.throttle_trim) > NEUTRAL_TOLERANCE_US:
                    return (f"throttle servo SERVO{ch}_TRIM {trim:g} us is not the motor's "
                            f"neutral {vp.throttle_trim:g} us (SIM_THR_TRIM): the rover would "
                            f"drive when stopped")
                return None
        return None

    def _apply_param_side_effects(self, name: str, old: float) -> str | None:
        """React to a changed parameter; returns an error text if the value is refused."""
        err = self._neutral_error(name)
        if err is not None:
            self.params.set(name, old)
            return err
        if name.startswith("SIM_"):
            err = self._check_sim_params(name, self.clock.dt_s)
            if err is not None:
                self.params.set(name, old)
                return err
            self.body.params = vehicle_from_params(self.base_vehicle, self.params)
        elif name == "SYSID_THISMAV":
            if not 1 <= self.params[name] <= 255:
                self.params.set(name, old)
                return "SYSID_THISMAV must be 1..255"
            if self.hub is not None:
                self.hub.set_src_system(self.sysid)
        if name.startswith(("RC", "SERVO", "MODE_CH")):
            self.ap.reload()  # only the RC/servo tables are cached by the autopilot
        return None

    # -- incoming MAVLink ------------------------------------------------------------------
    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.sysid):
            return False
        return target_component is None or target_component in (0, 1)

    def handle(self, ch, msg) -> None:
        kind = msg.get_type()
        self.count("rx")
        if not self.security.accept_packet(msg, self.sysid):
            self.count("rx_sysid_rejected")  # SYSID_ENFORCE: dropped before any handler
            return
        fn = getattr(self, "h_" + kind, None)
        if fn is None:
            self.count("rx_ignored")
            return
        try:
            fn(ch, msg)
        except Exception as e:  # never crash on a message; count and report once per kind
            self.count("handler_errors")
            self._report_error(kind, e)
        if self.ap.texts:
            self.flush_texts()

    def _report_error(self, kind: str, e: Exception) -> None:
        key = (kind, type(e).__name__)
        if key not in self.errors_seen:
            self.errors_seen.add(key)
            self.log(f"rover-sitl: error handling {kind}: {type(e).__name__}: {e}")

    def h_SETUP_SIGNING(self, ch, m):
        if not self._for_me(m.target_system):
            return
        self.security.setup_signing(m, self.hub)

    def h_HEARTBEAT(self, ch, m):
        self.ap.handle_gcs_heartbeat(m.get_srcSystem(), self.clock.t_s)

    def h_RC_CHANNELS_OVERRIDE(self, ch, m):
        if not self._for_me(m.target_system):
            return
        chans = [m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw, m.chan5_raw, m.chan6_raw,
                 m.chan7_raw, m.chan8_raw, m.chan9_raw, m.chan10_raw, m.chan11_raw,
                 m.chan12_raw, m.chan13_raw, m.chan14_raw, m.chan15_raw, m.chan16_raw,
                 m.chan17_raw, m.chan18_raw]
        if not self.ap.handle_rc_override(m.get_srcSystem(), chans, self.clock.t_s):
            self.count("overrides_rejected_sysid")

    def h_MANUAL_CONTROL(self, ch, m):
        if m.target != self.sysid:
            return
        if not self.ap.handle_manual_control(m.get_srcSystem(), m.y, m.z, self.clock.t_s):
            self.count("overrides_rejected_sysid")

    def h_SET_MODE(self, ch, m):
        if m.target_system != self.sysid:
            return
        if m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.ap.set_mode(m.custom_mode, "gcs")

    def h_PARAM_REQUEST_LIST(self, ch, m):
        if not self._for_me(m.target_system):
            return
        self.send_banner(ch)
        ch.param_queue = list(range(len(self.params)))

    def send_banner(self, ch) -> None:
        """GCS_MAVLINK::send_banner: the firmware string first, then what this vehicle is."""
        from .telemetry import FIRMWARE_VERSION

        ma, mi, pa = FIRMWARE_VERSION
        self.send_text_to(ch, apm.SEV_INFO, f"ArduRover V{ma}.{mi}.{pa} (rover-sitl)")
        self.send_text_to(ch, apm.SEV_INFO, f"rover-sitl {self.name} I{self.instance} "
                                            f"{self.body.params.name}")

    def send_text_to(self, ch, severity: int, text: str) -> None:
        ch.send(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def h_PARAM_REQUEST_READ(self, ch, m):
        if not self._for_me(m.target_system):
            return
        idx = m.param_index
        if idx != -1:
            if 0 <= idx < len(self.params):
                ch.send(self.param_value_msg(self.params.specs[idx].name, idx))
            return
        req = _param_name(m.param_id)
        name = self.params.resolve(req)
        if name is None:
            return  # ArduPilot: no reply at all for an unknown name
        ch.send(self.param_value_msg(name, -1, req))

    def h_PARAM_SET(self, ch, m):
        if not self._for_me(m.target_system):
            return
        req = _param_name(m.param_id)
        name = self.params.resolve(req)
        value = m.param_value
        if name is None or not math.isfinite(value):
            return
        spec = self.params.spec(name)
        if spec.readonly:
            self.send_text_to(ch, apm.SEV_WARNING, f"Param write denied ({req})")
            ch.send(self.param_value_msg(name, -1, req))
            return
        old = self.params[name]
        err = self.params.out_of_range(name, value)
        if err is None:
            self.params.set(name, value)
            err = self._apply_param_side_effects(LINKED.get(name, name), old)
        if err is not None:
            # as ArduPilot refuses a write: STATUSTEXT, and PARAM_VALUE with the unchanged value
            self.count("param_set_refused")
            self.send_text_to(ch, apm.SEV_WARNING, f"Param write denied ({req})")
            if ("param_set", name) not in self.errors_seen:
                self.errors_seen.add(("param_set", name))
                self.log(f"rover-sitl: PARAM_SET {req}={value} refused: {err}")
            ch.send(self.param_value_msg(name, -1, req))
            return
        self.saver.request()  # written by the saver thread, never in this loop
        msgs = [self.param_value_msg(name, -1, req)]
        twin = LINK_OF.get(name)
        if twin is not None:  # the other name of the same value changed too
            msgs.append(self.param_value_msg(twin, -1))
        for c in self.channels():
            for msg in msgs:
                c.send(msg)

    def h_REQUEST_DATA_STREAM(self, ch, m):
        if not self._for_me(m.target_system) or ch.sched is None:
            return
        if m.start_stop == 0:
            rate = 0.0
        elif m.start_stop == 1:
            rate = float(min(m.req_message_rate, 50))
        else:
            return
        t = self.clock.t_s
        if m.req_stream_id == 0:
            for g in GROUPS:
                ch.sched.set_group_rate(g, rate, t)
        elif m.req_stream_id in STREAM_ID_TO_GROUP:
            ch.sched.set_group_rate(STREAM_ID_TO_GROUP[m.req_stream_id], rate, t)

    def h_TIMESYNC(self, ch, m):
        if m.tc1 != 0:
            return  # a response to someone's request: nothing to do
        tc1 = self.clock.boot_us * 1000
        # ArduPilot sends only tc1 and ts1 (this dialect has no target fields either)
        ch.send(mavlink.MAVLink_timesync_message(tc1, m.ts1))

    def h_SYSTEM_TIME(self, ch, m):
        if m.time_unix_usec > 0:
            self.unix_base_us = m.time_unix_usec - self.clock.boot_us

    def h_MISSION_REQUEST_LIST(self, ch, m):
        if not self._for_me(m.target_system):
            return
        ch.send(mavlink.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(),
                                                      0, m.mission_type))

    def h_MISSION_COUNT(self, ch, m):
        if not self._for_me(m.target_system):
            return
        res = mavlink.MAV_MISSION_ACCEPTED if m.count == 0 else mavlink.MAV_MISSION_NO_SPACE
        ch.send(mavlink.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(),
                                                    res, m.mission_type))

    def h_MISSION_CLEAR_ALL(self, ch, m):
        if not self._for_me(m.target_system):
            return
        ch.send(mavlink.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(),
                                                    mavlink.MAV_MISSION_ACCEPTED,
                                                    m.mission_type))

    def h_MISSION_REQUEST_INT(self, ch, m):
        if not self._for_me(m.target_system):
            return
        ch.send(mavlink.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(),
                                                    mavlink.MAV_MISSION_INVALID_SEQUENCE,
                                                    m.mission_type))

    h_MISSION_REQUEST = h_MISSION_REQUEST_INT

    def h_FILE_TRANSFER_PROTOCOL(self, ch, m):
        if m.target_system not in (0, self.sysid):
            return
        req = bytes(m.payload)
        seq = int.from_bytes(req[0:2], "little")
        session, opcode = req[2], req[3]
        payload = bytearray(251)
        payload[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        payload[2] = session
        payload[3] = FTP_OPCODE_NAK
        payload[4] = 1
        payload[5] = opcode
        payload[12] = FTP_ERR_FILE_NOT_FOUND
        ch.send(mavlink.MAVLink_file_transfer_protocol_message(
            0, m.get_srcSystem(), m.get_srcComponent(), list(payload)))

    # -- commands --------------------------------------------------------------------------
    def h_COMMAND_LONG(self, ch, m):
        if not self._for_me(m.target_system, m.target_component):
            return
        self._command(ch, m, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5,
                                         m.param6, m.param7))

    def h_COMMAND_INT(self, ch, m):
        if not self._for_me(m.target_system, m.target_component):
            return
        self._command(ch, m, m.command, (m.param1, m.param2, m.param3, m.param4, m.x, m.y,
                                         m.z))

    def _command(self, ch, m, command: int, prm: tuple) -> None:
        after = []
        try:
            result = self._run_command(ch, command, prm, after)
        except Exception as e:
            self.count("handler_errors")
            self._report_error(f"command {command}", e)
            result = apm.FAILED
        ch.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(),
                                                    m.get_srcComponent()))
        for msg in after:
            ch.send(msg)

    def _run_command(self, ch, cmd: int, prm: tuple, after: list) -> int:
        t = self.clock.t_s
        ap = self.ap
        C = mavlink
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            p1 = prm[0]
            p2 = _finite_int(prm[1]) or 0
            if p1 not in (0.0, 1.0):
                return apm.UNSUPPORTED
            return ap.arm_disarm(p1, p2, t)
        if cmd == C.MAV_CMD_DO_SET_MODE:
            base = _finite_int(prm[0])
            custom = _finite_int(prm[1])
            if base is None or custom is None or not base & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return apm.DENIED
            return apm.ACCEPTED if ap.set_mode(custom, "gcs") else apm.FAILED
        if cmd == C.MAV_CMD_MISSION_START:
            return apm.ACCEPTED if ap.set_mode(10, "gcs") else apm.FAILED
        if cmd == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return apm.ACCEPTED if ap.set_mode(apm.RTL, "gcs") else apm.FAILED
        if cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(ch, prm)
        if cmd == C.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _finite_int(prm[0])
            if mid is None or mid not in MSG_NAMES:
                return apm.DENIED
            after.append(self._message_interval_msg(ch, mid))
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_REQUEST_MESSAGE:
            mid = _finite_int(prm[0])
            if mid == C.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                inner = _finite_int(prm[1])
                if inner is None or inner not in MSG_NAMES:
                    return apm.DENIED
                after.append(self._message_interval_msg(ch, inner))
                return apm.ACCEPTED
            if mid == AVAILABLE_MODES_ID:
                return self._available_modes(prm, after)
            if mid is None or mid not in MSG_NAMES:
                return apm.FAILED
            after.append(self.tm.build(MSG_NAMES[mid]))
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_DO_SET_HOME:
            # param1 1: here (this vehicle always knows its position); else lat/lon in x/y.
            # The local frame stays at the start origin (HOME_POSITION keeps reporting it).
            if prm[0] == 1:
                return apm.ACCEPTED
            lat, lon = prm[4], prm[5]
            if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90
                    and abs(lon) <= 180) or (lat == 0 and lon == 0):
                return apm.FAILED
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_DO_SEND_BANNER:
            self.send_banner(ch)
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_DO_CHANGE_SPEED:
            # Rover: only modes with a speed controller take it; none of them is emulated
            return apm.FAILED
        if cmd == C.MAV_CMD_GET_HOME_POSITION:
            after.append(self.tm.m_HOME_POSITION())
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if prm[0] == 1:
                after.append(self.tm.m_AUTOPILOT_VERSION())
            return apm.ACCEPTED
        if cmd == C.MAV_CMD_RUN_PREARM_CHECKS:
            if ap.armed:
                return apm.TEMPORARILY_REJECTED
            for f in ap.prearm_failures(t):
                if f.startswith("PreArm"):
                    ap.text(apm.SEV_CRITICAL, f)
            return apm.ACCEPTED
        return apm.UNSUPPORTED

    def _available_modes(self, prm: tuple, after: list) -> int:
        """REQUEST_MESSAGE(AVAILABLE_MODES): param2 0 = every mode, else the 1-based index."""
        from pymavlink.dialects.v20 import all as mav_all

        modes = sorted(apm.MODE_NAMES.items())
        idx = _finite_int(prm[1]) or 0
        if idx < 0 or idx > len(modes):
            return apm.DENIED
        for i, (num, name) in enumerate(modes, start=1):
            if idx and i != idx:
                continue
            props = 2 if num == apm.INITIALISING else 0   # MAV_MODE_PROPERTY_NOT_USER_SELECTABLE
            after.append(mav_all.MAVLink_available_modes_message(len(modes), i, 0, num, props,
                                                                 name.encode()))
        return apm.ACCEPTED

    def _message_interval_msg(self, ch, mid: int):
        name = MSG_NAMES[mid]
        iv = ch.sched.interval.get(name, 0.0) if ch.sched is not None else 0.0
        us = int(iv * 1e6) if iv > 0 else -1
        return mavlink.MAVLink_message_interval_message(mid, us)

    def _set_message_interval(self, ch, prm: tuple) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL with ArduPilot's rules (reference 1.3)."""
        mid = _finite_int(prm[0])
        us = _finite_int(prm[1], lo=-2 ** 31, hi=2 ** 31)
        if not math.isfinite(prm[2]) or prm[2] != 0:
            return apm.DENIED
        if mid is None or us is None:
            return apm.DENIED
        name = MSG_NAMES.get(mid)
        if name is None or name not in STREAMABLE or ch.sched is None:
            self.send_text_to(ch, apm.SEV_INFO, f"No ap_message for mavlink id ({mid})")
            return apm.DENIED
        t = self.clock.t_s
        if us == -1:
            ch.sched.set_interval(name, 0.0, t)
            return apm.ACCEPTED
        if us < -1:
            return apm.DENIED
        if us == 0:
            if name == "HEARTBEAT":
                ch.sched.set_interval(name, 1.0, t)
            else:
                rate = self.group_rates(ch).get(MSG_GROUP.get(name, ""), 0.0)
                ch.sched.set_interval(name, 1.0 / rate if rate > 0 else 0.0, t)
            return apm.ACCEPTED
        interval_ms = min(max(us // 1000, 1), 60_000)
        interval_s = interval_ms / 1e3
        loop_hz = max(float(self.params["SCHED_LOOP_RATE"]), 1.0)
        # GCS_MAVLINK::cap_message_interval: at most 0.8 x the loop rate (40 Hz at 50 Hz)
        if interval_ms * 800 < 1e6 / loop_hz:
            self.send_text_to(ch, apm.SEV_WARNING,
                              f"Requested rate {1 / interval_s:.0f} too fast. "
                              "Increase SCHED_LOOP_RATE")
            return apm.DENIED
        ch.sched.set_interval(name, interval_s, t)
        return apm.ACCEPTED

    # -- the loop --------------------------------------------------------------------------
    def poll_links(self, timeout: float, budget_s: float = POLL_BUDGET_S) -> None:
        if self.hub is None:
            if timeout > 0:
                time.sleep(timeout)
            return
        deadline = time.perf_counter() + budget_s  # the wait on the sockets counts too
        self.hub.poll(timeout)
        if self.hub.new_channels:
            self._init_new_channels(self.clock.t_s)
        n = 0
        while n < MSGS_PER_POLL:
            batch = self.hub.take_pending(4)
            if not batch:
                break
            for ch, m in batch:
                if not ch.closed:
                    self.handle(ch, m)
            n += len(batch)
            if time.perf_counter() > deadline:
                break

    def _init_new_channels(self, t: float) -> None:
        for ch in self.hub.take_new_channels():
            ch.sched = StreamSchedule(self.group_rates(ch), t)

    def run(self, duration_s: float | None = None, on_ready=None) -> None:
        """Run until `stop_requested` or `duration_s` of simulated time."""
        end = math.inf if duration_s is None else self.clock.t_s + duration_s
        pacer = self.pacer
        pacer.start(self.clock.t_s)
        if on_ready is not None:
            on_ready()
        dt = self.clock.dt_s
        poll_every = 8 if pacer.unpaced else 1
        k = 0
        while not self.stop_requested and self.clock.t_s < end - 1e-9:
            if pacer.unpaced:
                self.step()
                k += 1
                if k % poll_every == 0:
                    self.poll_links(0.0)
                continue
            target = pacer.target_sim()
            n = 0
            while self.clock.t_s + dt <= target + 1e-9 and self.clock.t_s < end - 1e-9:
                self.step()
                n += 1
                if n % 4 == 0:
                    # physics first: behind schedule, a poll handles one small batch only
                    behind = target - self.clock.t_s > 4 * dt
                    self.poll_links(0.0, 0.0 if behind else POLL_BUDGET_S)
                if self.stop_requested:
                    break
            pacer.check_lag(self.clock.t_s)
            wait = pacer.wall_until(self.clock.t_s + dt)
            self.poll_links(min(max(wait, 0.0), 0.05), max(wait, 0.0))

    def summary(self) -> str:
        sim = self.clock.t_s
        rtf = self.pacer.real_time_factor(sim)
        chans = self.channels()
        closed_bad = self.hub.closed_rx_bad if self.hub is not None else 0
        udp_rej = getattr(getattr(self.hub, "udp_channel", None), "rejected_sources", 0)
        unsigned = sum(c.rx_unsigned_rejected for c in chans) + (
            self.hub.closed_unsigned if self.hub is not None else 0)
        rx_dropped = sum(c.rx_dropped for c in chans)
        c = self.counts
        return (f"rover-sitl exit name={self.name} sim_s={sim:.3f} steps={self.clock.steps} "
                f"rtf={rtf:.2f} overruns={self.pacer.overruns} rx={self.counts.get('rx', 0)} "
                f"rx_bad={sum(c.rx_bad for c in chans) + closed_bad} "
                f"udp_rejected={udp_rej} unsigned_rejected={unsigned} "
                f"sysid_rejected={c.get('rx_sysid_rejected', 0)} rx_dropped={rx_dropped} "
                f"param_set_refused={c.get('param_set_refused', 0)} "
                f"param_file_rejected={c.get('param_file_rejected', 0)} "
                f"param_writes={self.saver.writes} param_write_errors={self.saver.errors} "
                f"physics_refused={self.body.refused_steps} "
                f"overrides={self.ap.overrides_accepted} "
                f"overrides_rejected={self.ap.overrides_rejected} "
                f"truth={self.truth_seq} truth_errors={self.counts.get('truth_errors', 0)} "
                f"handler_errors={self.counts.get('handler_errors', 0)} "
                f"mode={self.ap.mode_name} armed={int(self.ap.armed)}")


_TRUTH_FMT = ('{"schema":"rover.truth/1","seq":%d,"t":%r,'
              + ",".join(f'"{n}":%r' for n in STATE_NAMES)
              + ',"steer_pwm":%r,"throttle_pwm":%r}')


def _log_stderr(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except (BrokenPipeError, OSError):
        pass


def _param_name(pid) -> str:
    if isinstance(pid, (bytes, bytearray)):
        pid = pid.decode("ascii", errors="replace")
    return str(pid).split("\x00", 1)[0].strip()
