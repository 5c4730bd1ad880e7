"""The boot clock every SITL timer uses, and the pacer that ties it to wall time.

Simulated time advances only in fixed physics steps (lockstep, as ArduPilot SITL): `time_boot_ms`,
TIMESYNC, RC_OVERRIDE_TIME, the failsafes, stream rates and the truth stamps all read it, so
`--speedup K` scales every timeout together. The pacer keeps sim time at K x wall time from a
fixed wall origin (so the long-run real-time factor is exact while the CPU keeps up); when the
loop falls behind by more than `max_lag_wall_s` the origin is moved and the overrun counted.
"""
from __future__ import annotations

import time


class BootClock:
    """Simulated seconds since boot, advanced by `dt_s` per physics step."""

    def __init__(self, rate_hz: float):
        if not rate_hz >= 50:
            raise ValueError(f"physics rate must be >= 50 Hz, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.steps = 0

    @property
    def t_s(self) -> float:
        # steps * dt, not a running sum, so that the clock never drifts
        return self.steps * self.dt_s

    def advance(self) -> float:
        self.steps += 1
        return self.t_s

    @property
    def boot_ms(self) -> int:
        return int(self.steps * 1000 // self.rate_hz) & 0xFFFFFFFF

    @property
    def boot_us(self) -> int:
        return int(self.steps * 1_000_000 // self.rate_hz)


class Pacer:
    """Maps sim time to wall time at `speedup` (0 or inf: as fast as possible)."""

    def __init__(self, speedup: float, max_lag_wall_s: float = 0.25, now=time.perf_counter):
        self.speedup = float(speedup)
        self.unpaced = not (0 < self.speedup < float("inf"))
        self.now = now
        self.max_lag_wall_s = max_lag_wall_s
        self.wall0 = now()
        self.sim0 = 0.0
        self.overruns = 0
        self.start_wall = self.wall0

    def start(self, sim_t: float) -> None:
        self.wall0 = self.start_wall = self.now()
        self.sim0 = sim_t

    def target_sim(self) -> float:
        """Sim time that should have been reached by now."""
        if self.unpaced:
            return float("inf")
        return self.sim0 + (self.now() - self.wall0) * self.speedup

    def check_lag(self, sim_t: float) -> None:
        """Rebase the wall origin when more than `max_lag_wall_s` behind."""
        if self.unpaced:
            return
        lag_wall = (self.now() - self.wall0) - (sim_t - self.sim0) / self.speedup
        if lag_wall > self.max_lag_wall_s:
            self.wall0 = self.now()
            self.sim0 = sim_t
            self.overruns += 1

    def wall_until(self, sim_t: float) -> float:
        """Wall seconds until sim time `sim_t` is due (<= 0: due now)."""
        if self.unpaced:
            return 0.0
        return self.wall0 + (sim_t - self.sim0) / self.speedup - self.now()

    def real_time_factor(self, sim_elapsed: float) -> float:
        wall = self.now() - self.start_wall
        return sim_elapsed / wall if wall > 0 else float("nan")
