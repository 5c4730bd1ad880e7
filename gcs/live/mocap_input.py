"""Mocap pose intake of the live loop: the Zenoh boundary of `rover/<name>/mocap/pose`.

Everything a hostile or broken publisher can send ends here as a counted rejection by reason;
nothing raises past `PoseIntake.accept`. The rules and their reasons:

- size: a payload over `MAX_PAYLOAD_BYTES` is dropped in the Zenoh callback on its length alone
  (no copy, no parse), so a flood of big payloads never reaches the loop's thread;
- bounded queue: `FrameQueue` holds at most `maxsize` items; when full the oldest is dropped
  (counted `queue_overflow`), so memory stays bounded and the newest frames win;
- decoding: `rover_common.zenoh_session.decode` (finite numbers, short integers, bounded nesting,
  schema, a non-negative integer `seq`);
- range: |x|, |y| above `max_abs_pos_m` or |yaw| above `max_abs_yaw_rad` is `out_of_range`
  (a finite absurd pose would otherwise reach the filter);
- stamps against the local clock: a stamp may not run ahead of the last accepted stamp by more
  than the wall time since it (scaled by the expected speedup, with slack) plus
  `max_stamp_lead_s` (`future`), nor go back (`backwards`). One frame stamped in the future
  therefore neither ends the run nor locks out the genuine frames after it. Before the filter is
  initialised a stamp going back restarts the initialisation instead (the first frame may be
  the hostile one), counted in `restarts`;
- source: the bridge writes its publisher id in `src`. The first id seen is the rover's source;
  a frame with another (or no) `src` after that is `foreign_source`, and so is a stream whose
  frames keep being rejected for their stamps (a second publisher interleaving with the first).
  Either sets `conflict`, which the supervisor turns into a latched hold.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field
from typing import Any, Optional

from rover_common.zenoh_session import (MAX_PAYLOAD_BYTES, POSE_SCHEMA, BoundedQueue, PayloadError, decode,
                                        finite_number)


FrameQueue = BoundedQueue


class SizeGate:
    """Counts, per vehicle, the payloads dropped in the Zenoh callback for their size."""

    def __init__(self, max_bytes: int = MAX_PAYLOAD_BYTES):
        self.max_bytes = max_bytes
        self.too_large: dict[int, int] = {}
        self.last_rx_wall: dict[int, float] = {}

    def pose_callback(self, q, idx: int):
        """The subscriber callback: length check, then enqueue `(idx, "pose", bytes, wall)`."""
        mono = time.monotonic

        def on_pose(sample, _i=idx):
            try:
                pl = sample.payload
                if len(pl) > self.max_bytes:
                    self.too_large[_i] = self.too_large.get(_i, 0) + 1
                    return
                data = pl.to_bytes()
            except Exception:   # an unreadable sample is a rejection like any other
                self.too_large[_i] = self.too_large.get(_i, 0)
                return
            now = mono()
            self.last_rx_wall[_i] = now
            q.put((_i, "pose", bytes(data), now))
        return on_pose


@dataclass(frozen=True)
class IntakeLimits:
    max_abs_pos_m: float = 1e4
    max_abs_yaw_rad: float = 1e3
    max_stamp_lead_s: float = 0.5
    """Stamp-clock seconds a frame may lead the local prediction (jitter, batching)."""
    lead_wall_slack: float = 1.5
    """The local prediction allows the stamps to run this much faster than the expected speedup."""
    lead_wall_floor_s: float = 0.1
    """Wall seconds added to every gap (delivery jitter on a loaded machine)."""
    conflict_window_s: float = 1.0
    conflict_min: int = 3
    conflict_share: float = 0.25
    """`conflict_min` stamp rejections and at least this share of the frames within the wall
    window mean two streams interleave on the key."""


@dataclass
class PoseFrame:
    t: float
    x: float
    y: float
    yaw: float
    valid: bool
    seq: Optional[int]
    msg: dict
    restarted: bool = False
    """The stamp reference restarted on this frame (initialisation only): drop earlier frames."""


@dataclass
class PoseIntake:
    """Decoding and admission of one vehicle's pose frames (runs on the loop's thread)."""

    speedup: float = 1.0
    limits: IntakeLimits = IntakeLimits()
    rejected: dict[str, int] = field(default_factory=dict)
    last_t: Optional[float] = None
    last_wall: Optional[float] = None
    last_valid_wall: float = -math.inf
    src: Optional[str] = None
    conflict: str = ""
    restarts: int = 0
    _recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def restart(self) -> None:
        """Forget the stamp reference and the source (a new initialisation)."""
        self.last_t = self.last_wall = None
        self.src = None
        self._recent.clear()

    def accept(self, payload: bytes, wall_rx: float, initialising: bool = False) -> tuple[Optional[PoseFrame], str]:
        """-> (frame, "") or (None, reason); the rejection is counted. Never raises."""
        try:
            return self._accept(payload, wall_rx, initialising)
        except Exception as e:   # a bug here must not take the loop down: count it
            self.reject("internal_error")
            return None, f"internal_error: {e!r}"

    def _accept(self, payload, wall_rx, initialising):
        try:
            m = decode(payload, POSE_SCHEMA, ("t",))
        except PayloadError as e:
            self.reject(e.reason)
            return None, f"{e.reason}: {e}"
        t = float(m["t"])
        xyz = [m.get(k) for k in ("x", "y", "yaw")]
        v = m.get("valid", True)
        if not isinstance(v, bool):
            self.reject("bad_field")
            return None, "bad_field: 'valid' is not a boolean"
        valid = v and all(finite_number(c) for c in xyz)
        if valid:
            L = self.limits
            if abs(xyz[0]) > L.max_abs_pos_m or abs(xyz[1]) > L.max_abs_pos_m or abs(xyz[2]) > L.max_abs_yaw_rad:
                self.reject("out_of_range")
                return None, f"out_of_range: pose ({xyz[0]:.3g}, {xyz[1]:.3g}, {xyz[2]:.3g})"
        src = m.get("src")
        if src is not None and not isinstance(src, str):
            self.reject("bad_field")
            return None, "bad_field: 'src' is not a string"
        if self.src is not None and src != self.src:
            self.reject("foreign_source")
            if not initialising:
                self.conflict = self.conflict or f"second publisher on the pose key: src {str(src)[:40]!r} != {self.src!r}"
            return None, f"foreign_source: src {str(src)[:40]!r}"
        why = self._stamp_check(t, wall_rx)
        restarted = False
        if why:
            if initialising:
                self.restart()          # either side may be the odd frame: start over from this one
                self.restarts += 1
                restarted = True
            else:
                self.reject(why)
                self._note(wall_rx, bad=True, initialising=initialising)
                return None, f"{why}: stamp {t:.6g}"
        if self.src is None and src is not None:
            self.src = src
        self.last_t, self.last_wall = t, wall_rx
        self._note(wall_rx, bad=False, initialising=initialising)
        if valid:
            self.last_valid_wall = wall_rx
        seq = m.get("seq")
        return PoseFrame(t, *(float(c) if finite_number(c) else math.nan for c in xyz), valid=bool(valid),
                         seq=seq if isinstance(seq, int) else None, msg=m, restarted=restarted), ""

    def _stamp_check(self, t: float, wall_rx: float) -> str:
        if self.last_t is None:
            return ""
        if t < self.last_t - 1e-9:
            return "backwards"
        L = self.limits
        gap_wall = max(wall_rx - self.last_wall, 0.0) + L.lead_wall_floor_s
        if t - self.last_t > L.max_stamp_lead_s + gap_wall * self.speedup * L.lead_wall_slack:
            return "future"
        return ""

    def _note(self, wall: float, bad: bool, initialising: bool) -> None:
        L = self.limits
        self._recent.append((wall, bad))
        if not bad or initialising or self.conflict:
            return
        lo = wall - L.conflict_window_s
        n = nbad = 0
        for w, b in reversed(self._recent):
            if w < lo:
                break
            n += 1
            nbad += b
        if nbad >= L.conflict_min and nbad >= L.conflict_share * n:
            self.conflict = (f"conflicting pose streams: {nbad} of {n} frames in {L.conflict_window_s:g} s "
                             f"rejected for their stamps (a second publisher?)")

    def stats(self) -> dict[str, Any]:
        return {"rejected_by_reason": dict(sorted(self.rejected.items())), "source": self.src,
                "conflict": self.conflict or None}
