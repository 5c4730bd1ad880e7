"""Control-loop stalls: wall-time gaps between loop passes long enough to miss control ticks.

A pass normally follows the last within the queue poll (milliseconds). A gap longer than two
control periods in the vehicle's clock (wall gap x expected speedup > 2 / control rate) means at
least one control tick was missed and the vehicle drove that long on a frozen command: at 10x, a 0.27 s wall stall is 2.7 s of sim time
with the steering unchanged. The run summary reports their count, the longest and the total, in
wall and vehicle seconds.
"""
from __future__ import annotations

import math


class StallMeter:
    def __init__(self, control_rate_hz: float, speedup: float = 1.0):
        self.speedup = float(speedup)
        self.limit_wall_s = 2.0 / (control_rate_hz * self.speedup)
        self._prev: float | None = None
        self.count = 0
        self.max_wall_s = 0.0
        self.total_wall_s = 0.0

    def observe(self, now_wall: float, active: bool = True) -> None:
        """One loop pass at `now_wall` (monotonic s); gaps count only while `active` (driving)."""
        if self._prev is not None and active:
            gap = now_wall - self._prev
            if gap > self.limit_wall_s:
                self.count += 1
                self.total_wall_s += gap
                self.max_wall_s = max(self.max_wall_s, gap)
        self._prev = now_wall if active else None

    def summary(self) -> dict:
        return {"count": self.count, "max_wall_s": self.max_wall_s, "total_wall_s": self.total_wall_s,
                "max_vehicle_s": self.max_wall_s * self.speedup,
                "total_vehicle_s": self.total_wall_s * self.speedup,
                "limit_wall_s": self.limit_wall_s if math.isfinite(self.limit_wall_s) else None}
