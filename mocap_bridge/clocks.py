"""Source clocks: what time is it now on the clock the poses are stamped with.

The bridge holds a delayed delivery until its source clock reaches the due time. With the SITL,
that clock is sim time, known only through the truth messages: `SimClock` extrapolates from the
latest truth message at the measured speed-up, but never more than one truth period ahead, so a
paused SITL pauses the stream too. A replay maps log time to wall time; a real mocap uses the
bridge's monotonic clock.
"""
from __future__ import annotations

import math
from collections import deque


class SimClock:
    """Sim time estimated from (sim t, wall t) pairs of the truth stream."""

    def __init__(self, window: int = 64):
        self.hist: deque = deque(maxlen=window)

    def reset(self) -> None:
        self.hist.clear()

    def observe(self, t_sim: float, wall: float) -> None:
        self.hist.append((t_sim, wall))

    def _rate_and_period(self) -> tuple[float, float]:
        if len(self.hist) < 2:
            return 1.0, 0.0
        (t0, w0), (t1, w1) = self.hist[0], self.hist[-1]
        period = (t1 - t0) / (len(self.hist) - 1)
        rate = (t1 - t0) / (w1 - w0) if w1 > w0 and t1 > t0 else 1.0
        return rate, period

    def now(self, wall: float) -> float:
        if not self.hist:
            return -math.inf
        t1, w1 = self.hist[-1]
        rate, period = self._rate_and_period()
        return t1 + min(max(0.0, (wall - w1) * rate), period)

    def wall_wait(self, t_due: float, wall: float) -> float:
        """Wall seconds until `t_due` is expected (a hint for the event loop's timeout)."""
        if not self.hist:
            return math.inf
        rate, _ = self._rate_and_period()
        return max(0.0, (t_due - self.now(wall)) / rate)


class ReplayClock:
    """Log time `t0 + (wall - w0) * speed`; speed 0 (as fast as possible): the latest row's t."""

    def __init__(self, speed: float):
        self.speed = speed
        self.t0 = None
        self.w0 = 0.0
        self.last = -math.inf

    def start(self, t0: float, w0: float) -> None:
        self.t0, self.w0 = t0, w0

    def observe(self, t: float, wall: float) -> None:
        self.last = max(self.last, t)

    def reset(self) -> None:
        self.last = -math.inf

    def now(self, wall: float) -> float:
        if self.speed <= 0 or self.t0 is None:
            return self.last
        return max(self.last, self.t0 + (wall - self.w0) * self.speed)

    def wall_wait(self, t_due: float, wall: float) -> float:
        if self.speed <= 0 or self.t0 is None:
            return math.inf
        return max(0.0, (t_due - self.now(wall)) / self.speed)


class MonotonicClock:
    """The bridge's own monotonic clock (real mocap: stamps assigned on receipt)."""

    def observe(self, t: float, wall: float) -> None:
        pass

    def reset(self) -> None:
        pass

    def now(self, wall: float) -> float:
        return wall

    def wall_wait(self, t_due: float, wall: float) -> float:
        return max(0.0, t_due - wall)
