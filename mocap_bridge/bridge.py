"""The bridge's event loop: sources hand raw input to `inbox.put`, the pipelines run under one lock.

Sources (zenoh callbacks, the replay thread, the NatNet receiver) call `inbox.put(item)`. Inline
mode (default): the item is processed at once on the caller's thread under the bridge's lock,
so a pose is published without a thread hand-off (the GIL's 5 ms switch interval would
otherwise dominate the added latency); the loop thread only releases held (delayed) frames and
logs statistics. Queue mode (`inline=False`): items are queued and the loop thread does all the
work. Either way a bad input can only ever become a counted rejection.
"""
from __future__ import annotations

import math
import queue
import sys
import threading
import time
from typing import Callable, Optional

import numpy as np

from mocap_bridge.clocks import MonotonicClock, ReplayClock, SimClock
from mocap_bridge.disturbances import DisturbanceConfig
from mocap_bridge.pipeline import RoverPipeline, rover_rng
from rover_common.zenoh_session import TRUTH_SCHEMA, BoundedQueue, PayloadError, loads

TRUTH = 0      # (TRUTH, name, payload bytes, recv wall)
POSE = 1       # (POSE, name, (t, x, y, yaw, z, frame, t_capture), recv wall)
REJECT = 2     # (REJECT, name or None, reason, recv wall)
DONE = 3       # (DONE, None, None, wall): the source has no more data (replay end)

RESET_BACK_S = 1.0
"""A source clock that jumps back more than this restarts the rover's stream (SITL restart)."""


def parse_truth(payload: bytes):
    """-> (t, x, y, yaw, seq) or a rejection reason string (contracts section 6 truth)."""
    try:
        obj = loads(payload)   # size, nesting, finite numbers, short integers: see zenoh_session
    except PayloadError as e:
        return e.reason
    if not isinstance(obj, dict):
        return "not_object"
    if obj.get("schema") != TRUTH_SCHEMA:
        return "wrong_schema"
    vals = []
    for k in ("t", "x", "y", "yaw"):
        v = obj.get(k)
        if v is None:
            return "missing_field" if k not in obj else "nonfinite"
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return "bad_type"
        if not math.isfinite(v):
            return "nonfinite"
        vals.append(float(v))
    mx, my = obj.get("marker_x"), obj.get("marker_y")
    if mx is not None or my is not None:
        # the SITL's hidden marker_offset effect: the mocap sees the marker, not the CoG
        if (isinstance(mx, bool) or isinstance(my, bool) or not isinstance(mx, (int, float))
                or not isinstance(my, (int, float)) or not math.isfinite(mx)
                or not math.isfinite(my)):
            return "nonfinite"
        vals[1], vals[2] = float(mx), float(my)
    seq = obj.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int):
        seq = None
    return vals[0], vals[1], vals[2], vals[3], seq


class Bridge:
    """Pipelines of several rovers behind one queue; publishes through `publish(name, bytes)`."""

    def __init__(self, names: list[str], dist: DisturbanceConfig, *, source: str = "sitl",
                 metadata: str = "receive_only", seed: int = 0, debug_fields: bool = False,
                 publish: Optional[Callable[[str, bytes], None]] = None,
                 replay_speed: float = 1.0, stats_interval_s: float = 5.0, log=sys.stderr,
                 latency_window: int = 200_000, inline: bool = True):
        self.names = list(names)
        self.dist = dist
        self.source = source
        self.pipes = {n: RoverPipeline(n, dist, rover_rng(seed, n), metadata, debug_fields)
                      for n in names}
        if source == "sitl":
            self.clocks = {n: SimClock() for n in names}
        elif source == "replay":
            self.clocks = {n: ReplayClock(replay_speed) for n in names}
        else:
            self.clocks = {n: MonotonicClock() for n in names}
        self.resets = {n: 0 for n in names}
        self.inline = inline
        self.lock = threading.Lock()
        self._wake = threading.Event()
        # queue mode: bounded, so a flood on the truth key cannot grow memory (oldest dropped, counted)
        self.inbox = _InlineInbox(self) if inline else BoundedQueue(maxsize=65536)
        self.internal_errors = 0
        self.publish = publish or (lambda name, data: None)
        self.unattributed: dict[str, int] = {}
        self.stats_interval_s = stats_interval_s
        self.log = log
        self.latency = np.zeros(latency_window)
        self.n_latency = 0
        self.t_start = time.monotonic()
        self.done = False

    # --- input -----------------------------------------------------------------------------
    def reject(self, name: Optional[str], reason: str) -> None:
        if name in self.pipes:
            p = self.pipes[name]
            p.stats.received += 1
            p.stats.reject(reason)
        else:
            self.unattributed[reason] = self.unattributed.get(reason, 0) + 1

    def handle(self, item) -> None:
        kind, name, data, wall = item
        if kind == TRUTH:
            r = parse_truth(data)
            if isinstance(r, str):
                self.reject(name, r)
                return
            t, x, y, yaw, seq = r
            self._accept(name, t, x, y, yaw, 0.0, seq, t, wall)
        elif kind == POSE:
            t, x, y, yaw, z, frame, t_capture = data
            if not all(math.isfinite(v) for v in (t, x, y, yaw, z)):
                self.reject(name, "nonfinite")
                return
            self._accept(name, t, x, y, yaw, z, frame, t_capture, wall)
        elif kind == REJECT:
            self.reject(name, data)
        elif kind == DONE:
            self.done = True

    def _accept(self, name, t, x, y, yaw, z, frame, t_capture, wall) -> None:
        pipe = self.pipes.get(name)
        if pipe is None:
            self.reject(None, "unknown_rover")
            return
        pipe.stats.received += 1
        clock = self.clocks[name]
        if pipe.last_t is not None and t < pipe.last_t:
            if self.source == "sitl" and t < pipe.last_t - RESET_BACK_S:
                self._publish(name, pipe.flush())
                pipe.reset()
                clock.reset()
                self.resets[name] += 1
            else:
                pipe.stats.reject("time_went_back")
                return
        clock.observe(t, wall)
        pipe.feed(t, x, y, yaw, z, frame, t_capture, wall)
        if pipe.pending:
            self._publish(name, pipe.release(t if self.source == "sitl" else clock.now(wall)))

    # --- output ----------------------------------------------------------------------------
    def release_due(self, wall: float) -> None:
        for n, pipe in self.pipes.items():
            if pipe.pending:
                self._publish(n, pipe.release(self.clocks[n].now(wall)))

    def flush_all(self) -> None:
        for n, pipe in self.pipes.items():
            self._publish(n, pipe.flush())

    def _publish(self, name: str, msgs) -> None:
        for data, recv_wall in msgs:
            self.publish(name, data)
            # ring buffer: the statistics describe the most recent `latency_window` frames
            self.latency[self.n_latency % self.latency.shape[0]] = time.monotonic() - recv_wall
            self.n_latency += 1

    def wait_hint(self, wall: float) -> float:
        w = math.inf
        for n, pipe in self.pipes.items():
            d = pipe.next_due()
            if d is not None:
                w = min(w, self.clocks[n].wall_wait(d, wall))
        return w

    def submit(self, item) -> None:
        """Inline mode: process one item now (any thread)."""
        with self.lock:
            self._safe_handle(item)
            held = any(p.pending for p in self.pipes.values())
        if held or self.done:
            self._wake.set()

    def _safe_handle(self, item) -> None:
        try:
            self.handle(item)
        except Exception as e:  # a bug must not take the stream down: count it, say it once
            self.internal_errors += 1
            self.unattributed["internal_error"] = self.unattributed.get("internal_error", 0) + 1
            if self.internal_errors == 1:
                print(f"mocap-bridge: internal error on input (counted, continuing): {e!r}",
                      file=self.log, flush=True)

    # --- loop ------------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool], deadline: Optional[float] = None,
            stop_on_done: bool = True) -> None:
        """Run until `should_stop()`, the wall `deadline` or the source is done."""
        if self.inline:
            return self._run_inline(should_stop, deadline, stop_on_done)
        next_stats = time.monotonic() + self.stats_interval_s if self.stats_interval_s > 0 else math.inf
        get = self.inbox.get
        while not should_stop():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            timeout = min(0.1, max(self.wait_hint(now), 0.0005), next_stats - now)
            if deadline is not None:
                timeout = min(timeout, deadline - now)
            try:
                item = get(timeout=max(timeout, 0.0))
            except queue.Empty:
                item = None
            if item is not None:
                self._safe_handle(item)
                for _ in range(1000):  # drain what is already there before releasing
                    try:
                        self._safe_handle(self.inbox.get_nowait())
                    except queue.Empty:
                        break
            self.release_due(time.monotonic())
            if self.done and stop_on_done:
                self.flush_all()
                break
            now = time.monotonic()
            if now >= next_stats:
                self.log_stats("stats")
                next_stats = now + self.stats_interval_s

    def _run_inline(self, should_stop, deadline, stop_on_done) -> None:
        next_stats = time.monotonic() + self.stats_interval_s if self.stats_interval_s > 0 else math.inf
        while not should_stop():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            with self.lock:
                hint = self.wait_hint(now)
            timeout = min(0.1, max(hint, 0.0005), next_stats - now)
            if deadline is not None:
                timeout = min(timeout, deadline - now)
            self._wake.wait(max(timeout, 0.0))
            self._wake.clear()
            with self.lock:
                self.release_due(time.monotonic())
                if self.done and stop_on_done:
                    self.flush_all()
                    break
            now = time.monotonic()
            if now >= next_stats:
                self.log_stats("stats")
                next_stats = now + self.stats_interval_s

    # --- statistics ------------------------------------------------------------------------
    def latency_summary(self) -> dict:
        lat = self.latency[:min(self.n_latency, self.latency.shape[0])]
        if lat.size == 0:
            return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
        return {"n": int(lat.size), "frames": self.n_latency, "p50_ms": float(np.percentile(lat, 50) * 1e3),
                "p99_ms": float(np.percentile(lat, 99) * 1e3), "max_ms": float(lat.max() * 1e3)}

    def stats(self) -> dict:
        with self.lock:
            return self._stats()

    def _stats(self) -> dict:
        rovers = {}
        for n, p in self.pipes.items():
            d = p.stats.as_dict()
            d["clock_resets"] = self.resets[n]
            rovers[n] = d
        tot: dict = {}
        for d in rovers.values():
            for k, v in d.items():
                if isinstance(v, dict):
                    agg = tot.setdefault(k, {})
                    for kk, vv in v.items():
                        agg[kk] = agg.get(kk, 0) + vv
                else:
                    tot[k] = tot.get(k, 0) + v
        rej = tot.setdefault("rejected", {})
        for k, v in self.unattributed.items():
            rej[k] = rej.get(k, 0) + v
        dropped = getattr(self.inbox, "dropped", 0)
        if dropped:
            rej["queue_overflow"] = rej.get("queue_overflow", 0) + dropped
        return {"elapsed_s": time.monotonic() - self.t_start, "source": self.source,
                "disturbance": self.dist.name, "totals": tot, "rovers": rovers,
                "unattributed_rejected": dict(self.unattributed),
                "added_latency": self.latency_summary()}

    def log_stats(self, label: str) -> dict:
        s = self.stats()
        t = s["totals"]
        rej = t.get("rejected", {})
        rej_s = ",".join(f"{k}={v}" for k, v in sorted(rej.items())) or "0"
        lat = s["added_latency"]
        lat_s = f"{lat['p50_ms']:.3f}/{lat['p99_ms']:.3f}ms" if lat["n"] else "-"
        print(f"mocap-bridge {label}: elapsed={s['elapsed_s']:.1f}s rovers={len(self.pipes)} "
              f"received={t.get('received', 0)} published={t.get('published', 0)} "
              f"dropped={t.get('dropped', 0)} decimated={t.get('decimated', 0)} "
              f"lost={t.get('lost', 0)} rejected[{rej_s}] outliers={t.get('outliers', 0)} "
              f"loss_periods={t.get('loss_periods', 0)} stale={t.get('stale', 0)} "
              f"latency_p50/p99={lat_s}", file=self.log, flush=True)
        return s


class _InlineInbox:
    """`put` processes the item at once (inline mode)."""

    __slots__ = ("put",)

    def __init__(self, bridge: Bridge):
        self.put = bridge.submit
