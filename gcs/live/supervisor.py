"""Safety supervisor of the live loop: pure rules, and a watchdog thread with its own deadline.

The rules (`start`, `on_frame`, `check`, `force_hold`) are pure functions of (state, observation,
limits): each loop pass they decide whether the GCS may drive, must hold (neutral throttle, HOLD
mode) or must stop (end the run). No I/O and no clock reads: the caller passes wall time
(`time.monotonic()` seconds) and the mocap stamps (the bridge's clock: SITL sim seconds, or the
mocap's monotonic clock), so the rules are unit-testable with any timeline.

`Watchdog` is the imperative backstop: a thread of its own that wakes every `period_s` whatever
the data path does (a flood, a slow filter, a stuck callback). When no valid frame has been
processed for the mocap limit, or the loop has not ticked for `stall_s`, it trips: it sends
neutral overrides itself at the override rate and asks for HOLD, and the loop, once it runs
again, turns the trip into a counted hold (`force_hold`) that resumes only after a fresh run of
good frames.

Rules (DEVELOPERS.md "Safety"; `tests/test_live_supervisor.py`):
- mocap silent: no valid frame for more than `mocap_timeout_s`, measured both on the stamps'
  clock (frames keep arriving but are invalid/NaN) and on wall time scaled by the expected
  speedup (nothing arrives at all) -> HOLD; resumes after `resume_after_s` of good frames when
  `auto_resume`.
- estimate covariance too large: position standard deviation above `max_pos_std_m` -> HOLD
  (resumable like the mocap loss, once it is below half the limit).
- geofence: estimate outside [x_min, x_max] x [y_min, y_max] (m) -> HOLD, latched, run ends.
- heartbeat lost for `heartbeat_timeout_s` (vehicle clock, i.e. wall x speedup) -> STOP.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

from rover_common.config import field_range

Action = Literal["drive", "hold", "stop"]


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds; times in the vehicle's clock (s), distances in m."""

    mocap_timeout_s: float = field_range(0.01, 60.0, default=1.0)
    max_pos_std_m: float = field_range(0.0, 100.0, lo_open=True, default=0.5)
    geofence: tuple[float, float, float, float] | None = None   # x_min, x_max, y_min, y_max (m)
    heartbeat_timeout_s: float = field_range(0.1, 60.0, default=3.0)
    expected_speedup: float = field_range(0.01, 1000.0, default=1.0)
    min_wall_timeout_s: float = field_range(0.0, 10.0, default=0.05)
    min_heartbeat_wall_s: float = field_range(0.0, 60.0, default=1.0)
    """Wall-time floor of the heartbeat limit: a loaded machine stalling a fast SITL for a few
    hundred ms must not end the run (the vehicle's own failsafe covers a real loss)."""
    mocap_clock: Literal["independent", "vehicle"] = "independent"
    """`vehicle`: the mocap stamps are on the vehicle's boot clock (SITL: both are sim time), so
    silence is measured exactly as vehicle time (telemetry `time_boot_ms`) minus the last valid
    stamp, and wall time is only a backstop (`wall_backstop_s`); `independent` (a real mocap):
    wall time scaled by the expected speedup."""
    wall_backstop_s: float = field_range(0.0, 60.0, default=0.5)
    confirm_wall_s: float = field_range(0.0, 10.0, default=0.03)
    """Silence must persist this long (wall) before it counts: a GCS descheduled by a loaded
    machine wakes with fresh telemetry but its mocap still in the socket; this gives the
    receiver thread a moment to deliver it."""
    auto_resume: bool = True
    resume_after_s: float = field_range(0.0, 60.0, default=0.3)

    def __post_init__(self) -> None:
        if self.geofence is not None:
            x0, x1, y0, y1 = self.geofence
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"geofence must be [x_min, x_max, y_min, y_max] with min < max, "
                                 f"got {list(self.geofence)}")

    def wall_limit(self, vehicle_s: float) -> float:
        """A vehicle-clock duration as wall seconds at the expected speedup."""
        return max(vehicle_s / self.expected_speedup, self.min_wall_timeout_s)


@dataclass(frozen=True)
class SupervisorState:
    action: Action = "drive"
    reason: str = ""
    latched: bool = False
    last_valid_stamp: float = math.nan     # stamp of the last valid mocap frame
    last_valid_wall: float = math.nan
    last_stamp: float = math.nan           # stamp of the last frame of any kind
    good_since_stamp: float = math.nan     # start of the current run of good frames
    last_heartbeat_wall: float = math.nan
    silent_since_wall: float = math.nan
    events: tuple[tuple[float, str, str], ...] = ()   # (wall, action, reason) transitions


@dataclass(frozen=True)
class Verdict:
    action: Action
    reason: str
    changed: bool


def start(now_wall: float) -> SupervisorState:
    """Fresh state; the clocks start now (a first frame must arrive within the limit)."""
    return SupervisorState(last_valid_wall=now_wall, last_heartbeat_wall=now_wall)


def on_frame(s: SupervisorState, stamp: float, now_wall: float, valid: bool) -> SupervisorState:
    """A mocap frame arrived (stamp on the mocap clock); `valid` = finite pose and valid flag."""
    if valid:
        good = s.good_since_stamp if math.isfinite(s.good_since_stamp) else stamp
        return replace(s, last_valid_stamp=stamp, last_valid_wall=now_wall, last_stamp=stamp,
                       good_since_stamp=good)
    return replace(s, last_stamp=stamp if not math.isfinite(s.last_stamp) else max(stamp, s.last_stamp),
                   good_since_stamp=math.nan)


def on_heartbeat(s: SupervisorState, now_wall: float) -> SupervisorState:
    return replace(s, last_heartbeat_wall=now_wall)


def mocap_silence(s: SupervisorState, now_wall: float, lim: SafetyLimits,
                  vehicle_time_s: float | None = None) -> tuple[bool, str]:
    """Is the mocap silent beyond the limit, on the stamps' clock or on scaled wall time?"""
    wall_gap = now_wall - s.last_valid_wall
    wall_lim = lim.wall_limit(lim.mocap_timeout_s)
    if lim.mocap_clock == "vehicle" and vehicle_time_s is not None and math.isfinite(vehicle_time_s):
        ref = s.last_valid_stamp
        if math.isfinite(ref) and vehicle_time_s - ref > lim.mocap_timeout_s:
            return True, (f"mocap silent: no valid frame for {vehicle_time_s - ref:.2f} s of vehicle time "
                          f"(> {lim.mocap_timeout_s:g} s)")
        wall_lim = max(wall_lim, lim.wall_backstop_s)
    if wall_gap > wall_lim:
        return True, (f"mocap silent: no valid frame for {wall_gap:.3f} s wall "
                      f"(~{wall_gap * lim.expected_speedup:.2f} s vehicle time > {lim.mocap_timeout_s:g} s)")
    if math.isfinite(s.last_stamp):
        ref = s.last_valid_stamp if math.isfinite(s.last_valid_stamp) else -math.inf
        gap = s.last_stamp - ref
        if gap > lim.mocap_timeout_s:
            return True, f"mocap invalid: no valid pose for {gap:.2f} s on the mocap clock"
    return False, ""


def check(s: SupervisorState, now_wall: float, pos_xy: tuple[float, float] | None,
          pos_var_xy: tuple[float, float] | None, lim: SafetyLimits,
          vehicle_time_s: float | None = None) -> tuple[SupervisorState, Verdict]:
    """Evaluate every rule; returns the new state and what the loop must do now."""
    prev = s.action
    action: Action = "drive"
    reason = ""
    silent_now = False
    hb_gap = now_wall - s.last_heartbeat_wall
    if hb_gap > max(lim.wall_limit(lim.heartbeat_timeout_s), lim.min_heartbeat_wall_s):
        action, reason = "stop", (f"vehicle heartbeat lost: none for {hb_gap:.2f} s wall "
                                  f"(limit {lim.heartbeat_timeout_s:g} s vehicle time)")
    elif s.latched:
        action, reason = s.action, s.reason
    else:
        fence = _outside_fence(pos_xy, lim)
        silent, why = mocap_silence(s, now_wall, lim, vehicle_time_s)
        if silent and prev != "hold":
            if not math.isfinite(s.silent_since_wall):
                s = replace(s, silent_since_wall=now_wall)
            if now_wall - s.silent_since_wall < lim.confirm_wall_s:
                silent = False          # pending confirmation
        elif not silent:
            s = replace(s, silent_since_wall=math.nan)
        cov_bad, cov_why = _covariance(pos_var_xy, lim, holding=prev == "hold" and "covariance" in s.reason)
        if fence:
            action, reason = "hold", fence
        elif silent:
            action, reason, silent_now = "hold", why, True
        elif cov_bad:
            action, reason = "hold", cov_why
        elif prev == "hold":
            # resume only after a run of good frames, if allowed
            good_for = (s.last_valid_stamp - s.good_since_stamp) if math.isfinite(s.good_since_stamp) else -1.0
            if lim.auto_resume and good_for >= lim.resume_after_s:
                action, reason = "drive", f"resumed after: {s.reason}"
            else:
                action, reason = "hold", s.reason
    latched = s.latched or (action == "hold" and reason.startswith("geofence")) or action == "stop"
    changed = action != prev
    events = s.events + ((now_wall, action, reason),) if action != prev else s.events
    good = s.good_since_stamp
    if silent_now:
        good = math.nan   # a resume needs a fresh run of good frames after the silence
    return (replace(s, action=action, reason=reason, latched=latched, events=events,
                    good_since_stamp=good),
            Verdict(action, reason, changed))


def force_hold(s: SupervisorState, now_wall: float, reason: str,
               latch: bool = False) -> tuple[SupervisorState, Verdict]:
    """Hold now for an outside reason (the watchdog's trip, a second publisher on the pose key);
    `latch`: for the rest of the run. A resume needs a fresh run of good frames."""
    if s.action == "stop" or (s.latched and s.action == "hold"):
        return s, Verdict(s.action, s.reason, False)
    changed = s.action != "hold"
    events = s.events + ((now_wall, "hold", reason),) if changed else s.events
    s = replace(s, action="hold", reason=reason, latched=s.latched or latch, events=events,
                good_since_stamp=math.nan)
    return s, Verdict("hold", reason, changed)


class Watchdog:
    """The supervisor's own deadline: a daemon thread that holds the rover when the data path
    stops delivering valid frames or stops ticking, whatever it is doing meanwhile.

    `last_valid_wall()` and `last_tick_wall()` read the loop's wall stamps (floats written by the
    loop's thread); `send_neutral()` and `request_hold()` act on the vehicle (the caller makes
    them safe to call from this thread). Trips and clears are counted in `events`."""

    def __init__(self, lim: SafetyLimits, *, override_hz: float, last_valid_wall, last_tick_wall,
                 send_neutral, request_hold, log=None, period_s: float = 0.02,
                 stall_s: float | None = None):
        import threading
        import time

        self.lim = lim
        self.silence_s = max(lim.wall_limit(lim.mocap_timeout_s), 0.25) + lim.confirm_wall_s
        self.stall_s = stall_s if stall_s is not None else max(self.silence_s, 0.5)
        self.neutral_period_s = lim.wall_limit(1.0 / override_hz)
        self._valid, self._tick = last_valid_wall, last_tick_wall
        self._send, self._hold, self._log = send_neutral, request_hold, log
        self.period_s = period_s
        self.tripped = ""
        self.trips = 0
        self.neutral_sent = 0
        self.errors = 0
        self.events: list[tuple[float, str, str]] = []
        self.max_late_s = 0.0
        self._clock = time.monotonic
        self._lock = threading.Lock()
        self._unacked = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-watchdog", daemon=True)

    def start(self) -> "Watchdog":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def take_trips(self) -> int:
        """Trips since the last call (the loop counts each as a hold even if it has cleared)."""
        with self._lock:
            n, self._unacked = self._unacked, 0
        return n

    def verdict(self, now: float) -> str:
        """Why the rover must be held now ("" when it need not)."""
        gap = now - self._valid()
        if gap > self.silence_s:
            return f"watchdog: no valid mocap frame processed for {gap:.2f} s wall (> {self.silence_s:.2f} s)"
        late = now - self._tick()
        if late > self.stall_s:
            return f"watchdog: control loop stalled for {late:.2f} s wall (> {self.stall_s:.2f} s)"
        return ""

    def _run(self) -> None:
        last_neutral = -math.inf
        expect = self._clock() + self.period_s
        while not self._stop.wait(self.period_s):
            now = self._clock()
            self.max_late_s = max(self.max_late_s, now - expect)
            expect = now + self.period_s
            try:
                why = self.verdict(now)
                if why and not self.tripped:
                    self.tripped = why
                    self.trips += 1
                    with self._lock:
                        self._unacked += 1
                    self.events.append((now, "trip", why))
                    if self._log is not None:
                        self._log(f"SAFETY HOLD (watchdog): {why}")
                    self._send()
                    self.neutral_sent += 1
                    last_neutral = now
                    self._hold()
                elif why and now - last_neutral >= self.neutral_period_s:
                    self._send()
                    self.neutral_sent += 1
                    last_neutral = now
                elif not why and self.tripped:
                    self.events.append((now, "clear", self.tripped))
                    self.tripped = ""
            except Exception as e:   # the watchdog never dies of a send error: count, go on
                self.errors += 1
                if self.errors == 1 and self._log is not None:
                    self._log(f"WARNING: watchdog action failed: {e!r}")

    def stats(self) -> dict:
        return {"trips": self.trips, "neutral_overrides_sent": self.neutral_sent, "errors": self.errors,
                "silence_limit_wall_s": round(self.silence_s, 4), "stall_limit_wall_s": round(self.stall_s, 4),
                "max_late_s": round(self.max_late_s, 4),
                "events": [list(e) for e in self.events[:100]]}


def _outside_fence(pos_xy, lim: SafetyLimits) -> str:
    if lim.geofence is None or pos_xy is None:
        return ""
    x, y = pos_xy
    x0, x1, y0, y1 = lim.geofence
    if not (math.isfinite(x) and math.isfinite(y)):
        return ""
    if x < x0 or x > x1 or y < y0 or y > y1:
        return f"geofence: estimate ({x:.2f}, {y:.2f}) m outside x [{x0:g}, {x1:g}], y [{y0:g}, {y1:g}]"
    return ""


def _covariance(var_xy, lim: SafetyLimits, holding: bool) -> tuple[bool, str]:
    if var_xy is None:
        return False, ""
    vx, vy = var_xy
    if not (math.isfinite(vx) and math.isfinite(vy)):
        return True, "estimate covariance not finite"
    std = math.sqrt(max(vx, vy, 0.0))
    limit = lim.max_pos_std_m * (0.5 if holding else 1.0)   # hysteresis before resuming
    if std > limit:
        return True, f"estimate covariance too large: position std {std:.3f} m > {lim.max_pos_std_m:g} m"
    return False, ""
