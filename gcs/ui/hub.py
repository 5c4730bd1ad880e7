"""The control loop's side of the live page: snapshots out, operator commands in.

The loop thread calls `UiHub.service(loops, now)` once per pass. It never blocks: the snapshot is
a new dict swapped in by reference (the server thread only reads the latest one), and commands
arrive on a bounded queue that the server fills with `put_nowait` and the hub drains with
`get_nowait`. A full queue refuses the command (the page shows the refusal) rather than making
either thread wait.

Commands go through the supervisor's path: HOLD is a supervisor hold (neutral throttle, HOLD
mode requested and re-requested until the vehicle's heartbeat reports it), latched so that the
supervisor's auto-resume does not undo it, and exempt from `max_hold_s` because the operator
chose it; RESUME unlatches only an operator hold, so a geofence hold stays. DISARM holds first,
then sends the disarm command and ends that vehicle's run (its `finish` disarms again and
releases the overrides). The page confirms each one from the heartbeat (mode, armed flag).
"""
from __future__ import annotations

import collections
import math
import queue
import time
from dataclasses import replace
from typing import Any

import numpy as np

OPERATOR_HOLD = "operator HOLD (live page)"
COMMANDS = ("hold", "resume", "disarm")
SNAPSHOT_PERIOD_S = 0.1
TRAIL_POINTS = 1500


class UiHub:
    """Shared between the loop thread (`service`) and the server thread (`latest`, `submit`)."""

    def __init__(self, loops: list | None = None, max_commands: int = 32,
                 snapshot_period_s: float = SNAPSHOT_PERIOD_S):
        self.loops: list = list(loops or [])
        self.commands: queue.Queue = queue.Queue(maxsize=max_commands)
        self.latest: dict = {"t_wall": 0.0, "rovers": []}
        self.static: dict = {"rovers": []}
        self.period_s = snapshot_period_s
        self._last_snap = -math.inf
        self._rates: dict[str, tuple[float, int, int, float, float]] = {}
        self._battery: dict[str, float] = {}
        self._pending: dict[str, tuple[str, float]] = {}
        self.log: list[tuple[float, str, str, str]] = []   # (wall, rover, command, result)
        self.n_commands = 0
        self.trails: dict[str, collections.deque] = {}   # estimate (x, y) per snapshot, for late pages
        self.service_s: collections.deque = collections.deque(maxlen=100_000)   # time in the loop (s)

    # --- server thread -------------------------------------------------------------------
    def submit(self, rover: str, command: str) -> str:
        """Queue a command from the page; returns 'queued' or why it was refused."""
        if command not in COMMANDS:
            return f"unknown command {command!r}"
        names = {lp.name for lp in self.loops}
        if rover != "*" and rover not in names:
            return f"unknown rover {rover!r}"
        try:
            self.commands.put_nowait((rover, command, time.monotonic()))
        except queue.Full:
            return "busy: command queue full"
        return "queued"

    # --- loop thread ---------------------------------------------------------------------
    def attach(self, loops: list) -> None:
        """Register the loops and the per-vehicle battery tap (chained MAVLink callback)."""
        self.loops = list(loops)
        self.static = {"rovers": [_static(lp) for lp in self.loops]}
        for lp in self.loops:
            c = lp.client
            if c is None:
                continue
            prev = c.on_message

            def tap(m, _n=lp.name, _prev=prev):
                if m.get_type() == "SYS_STATUS" and m.voltage_battery not in (0, 65535):
                    self._battery[_n] = m.voltage_battery / 1000.0
                elif m.get_type() == "BATTERY_STATUS" and m.voltages[0] not in (0, 65535):
                    self._battery[_n] = m.voltages[0] / 1000.0
                if _prev is not None:
                    _prev(m)
            c.on_message = tap

    def service(self, loops: list | None = None, now: float | None = None) -> None:
        t0 = time.perf_counter()
        now = time.monotonic() if now is None else now
        if loops is not None and len(loops) != len(self.loops):
            self.attach(loops)
        while True:
            try:
                rover, cmd, t_req = self.commands.get_nowait()
            except queue.Empty:
                break
            for lp in self.loops:
                if rover in ("*", lp.name):
                    self._apply(lp, cmd, now)
        if now - self._last_snap >= self.period_s:
            self._last_snap = now
            self.latest = self.snapshot(now)
        self.service_s.append(time.perf_counter() - t0)

    def _apply(self, lp, cmd: str, now: float) -> None:
        from gcs.live import supervisor as sup

        self.n_commands += 1
        if lp.phase != "drive":
            self._note(now, lp.name, cmd, f"refused: vehicle is {lp.phase}")
            return
        if cmd in ("hold", "disarm"):
            if lp.sv.action != "hold" or not lp.sv.latched:
                reason = OPERATOR_HOLD
                was_hold = lp.sv.action == "hold"
                # one state change, hold and latched together: a reader (the loop, the page)
                # never sees the operator's hold unlatched
                lp.sv = replace(lp.sv, action="hold", reason=reason, latched=True,
                                events=lp.sv.events + ((now, "hold", reason),))
                if not was_hold:
                    lp._on_verdict(sup.Verdict("hold", reason, True), end_if_latched=False)
                elif not lp.dry_run and lp.client is not None:
                    lp._request_mode(4)   # HOLD (ROVER_MODES)
                lp.hold_since_wall = None   # the operator's hold does not time the run out
            self._pending[lp.name] = ("hold", now)
            if cmd == "disarm":
                if not lp.dry_run and lp.client is not None:
                    from gcs.live.mavlink_client import mavlink

                    c = lp.client
                    c.conn.mav.command_long_send(c.state.target_system, c.state.target_component,
                                                 mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                 0, 0, 0, 0, 0, 0, 0)
                lp.finish_request("operator DISARM (live page)", code=0)
                self._pending[lp.name] = ("disarm", now)
            self._note(now, lp.name, cmd, "sent")
        elif cmd == "resume":
            if lp.sv.action == "hold" and lp.sv.reason == OPERATOR_HOLD:
                lp.sv = replace(lp.sv, latched=False)   # the supervisor resumes after good frames
                self._pending[lp.name] = ("resume", now)
                self._note(now, lp.name, cmd, "sent")
            else:
                self._note(now, lp.name, cmd, "refused: not in an operator hold"
                           if lp.sv.action == "hold" else "refused: not holding")

    def _note(self, now, rover, cmd, result) -> None:
        self.log.append((now, rover, cmd, result))
        del self.log[:-50]

    def snapshot(self, now: float) -> dict:
        rovers = [self._rover(lp, now) for lp in self.loops]
        for r in rovers:
            e = r["estimate"]
            if e is not None:
                tr = self.trails.setdefault(r["name"], collections.deque(maxlen=TRAIL_POINTS))
                tr.append((round(e["x"], 4), round(e["y"], 4)))
        return {"t_wall": now, "rovers": rovers,
                "commands": [{"rover": r, "command": c, "result": x} for _, r, c, x in self.log[-10:]]}

    def _rover(self, lp, now: float) -> dict[str, Any]:
        c = lp.client
        st = c.state if c is not None else None
        n_msgs = sum(st.msg_counts.values()) if st is not None else 0
        # rates over the last second or more (a 10 Hz snapshot would make them jumpy)
        w0, f0, m0, mocap_hz, link_hz = self._rates.get(lp.name, (now, lp.n_frames, n_msgs, 0.0, 0.0))
        if now - w0 >= 1.0:
            mocap_hz = (lp.n_frames - f0) / (now - w0)
            link_hz = (n_msgs - m0) / (now - w0)
            w0, f0, m0 = now, lp.n_frames, n_msgs
        self._rates[lp.name] = (w0, f0, m0, mocap_hz, link_hz)
        d: dict[str, Any] = {
            "name": lp.name, "phase": lp.phase, "action": lp.sv.action, "reason": lp.sv.reason,
            "latched": lp.sv.latched, "operator_hold": lp.sv.reason == OPERATOR_HOLD,
            "hold_events": lp.hold_events, "t": _num(lp.t_prev), "dry_run": lp.dry_run,
            "mode": st.mode_name if st is not None and st.heartbeats else None,
            "armed": bool(st.armed) if st is not None and st.heartbeats else None,
            "heartbeat_age_s": _num(c.heartbeat_age_s(now)) if c is not None else None,
            "battery_v": self._battery.get(lp.name),
            "mocap_hz": round(mocap_hz, 2), "link_hz": round(link_hz, 2),
            "frames": lp.n_frames, "valid": lp.n_valid,
            "inlier_rate": (lp.n_inliers / lp.n_inlier_known) if lp.n_inlier_known else None,
            "lateral_m": None, "progress_m": None, "mocap": None, "estimate": None, "truth": None,
        }
        pose = getattr(lp, "pose_last", None)
        if pose is not None and all(math.isfinite(v) for v in pose[1:]):
            d["mocap"] = {"x": pose[1], "y": pose[2], "yaw": pose[3]}
        if lp.est_last is not None and lp.belief is not None:
            P = np.asarray(lp.belief.P)[0]
            d["estimate"] = {"x": float(lp.est_last[0]), "y": float(lp.est_last[1]),
                             "yaw": float(lp.est_last[2]),
                             "cov_xy": [_num(P[0, 0]), _num(P[0, 1]), _num(P[1, 1])]}
        if lp.t_prev is not None:
            tr = lp.truth.at(lp.t_prev)
            if tr is not None:
                d["truth"] = {"x": tr[1], "y": tr[2], "yaw": tr[3]}
        cs = lp.ctrl_state
        if cs is not None and getattr(cs, "lateral_m", None) is not None:
            d["lateral_m"] = _num(np.asarray(cs.lateral_m)[0])
            d["progress_m"] = _num(np.asarray(cs.s_m)[0])
        pend = self._pending.get(lp.name)
        if pend is not None:
            what, t_req = pend
            confirmed = _confirmed(what, d)
            d["pending"] = {"command": what, "age_s": now - t_req, "confirmed": confirmed}
        return d


def _confirmed(what: str, d: dict) -> bool | None:
    """Does the vehicle's heartbeat show the command took effect? None without a vehicle."""
    if d["mode"] is None:
        return None
    if what == "hold":
        return d["mode"] == "HOLD"
    if what == "disarm":
        return d["armed"] is False
    if what == "resume":
        return d["mode"] == "MANUAL"
    return False


def _static(lp) -> dict:
    xy = np.asarray(lp.path.xy, float)
    step = max(1, len(xy) // 800)
    return {"name": lp.name, "path": [[round(float(x), 4), round(float(y), 4)] for x, y in xy[::step]],
            "path_length_m": float(lp.path.length), "filter": lp.cfg.filter,
            "controller": lp.cfg.controller, "path_spec": lp.cfg.path,
            "speedup": lp.limits.expected_speedup}


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None
