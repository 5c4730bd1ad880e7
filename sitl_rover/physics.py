"""The simulated rover body: servo PWMs -> RC dynamic model (contracts 2) with hidden effects.

Pure (no I/O, no clocks): `step(steer_pwm, throttle_pwm, t_s, dt_s)` advances the state by one
fixed physics step. The `latency` effect keeps the command history in a deque and splits the
step exactly at every delayed command switch (as `dynamics.simulate_grid` does).
"""
from __future__ import annotations

import math
from collections import deque

from rover_model.dynamics import rc_dynamic_step_scalar
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import IPSI, IX, IY, VehicleParams

MIN_VALID_PWM = 500.0
"""Below this a servo output counts as "no pulse" (e.g. MOT_SAFE_DISARM): the actuator holds
trim, like ArduPilot's SIM_Rover treating servo 0 as zero throttle."""


class RoverBody:
    def __init__(self, params: VehicleParams, effects: Effects = NO_EFFECTS,
                 x0: tuple = (0.0,) * 8):
        self.params = params
        self.effects = effects
        self.state = tuple(float(v) for v in x0)
        self.u = (params.steer_trim, params.throttle_trim)
        # (t_cmd, steer, throttle): commands as sent; the applied one is u(t - delay)
        self.hist: deque = deque([(-math.inf, params.steer_trim, params.throttle_trim)])
        # the first call loads (or, after an install, compiles) the model kernel: here, before
        # the SITL's clock starts, not in its first paced step
        rc_dynamic_step_scalar(self.state, self.u[0], self.u[1], 1e-3, params, effects, 0.0)

    def _clean(self, steer: float, thr: float) -> tuple[float, float]:
        p = self.params
        if not steer >= MIN_VALID_PWM:
            steer = p.steer_trim
        if not thr >= MIN_VALID_PWM:
            thr = p.throttle_trim
        return float(steer), float(thr)

    def step(self, steer_pwm: float, throttle_pwm: float, t_s: float, dt_s: float) -> tuple:
        """Advance from `t_s` to `t_s + dt_s` with the servo outputs commanded at `t_s`."""
        u = self._clean(steer_pwm, throttle_pwm)
        p, e = self.params, self.effects
        d = e.delay_s
        if d <= 0:
            self.u = u
            self.state = rc_dynamic_step_scalar(self.state, u[0], u[1], dt_s, p, e, t_s)
            return self.state
        h = self.hist
        if u != (h[-1][1], h[-1][2]):
            h.append((t_s, u[0], u[1]))
        # drop entries no longer needed: keep the last one applied at or before t_s
        while len(h) > 1 and h[1][0] + d <= t_s + 1e-12:
            h.popleft()
        t, t_end = t_s, t_s + dt_s
        i = 0
        while True:
            cur = h[i]
            nxt_t = h[i + 1][0] + d if i + 1 < len(h) else math.inf
            seg_end = min(nxt_t, t_end)
            if seg_end - t > 1e-12:
                self.state = rc_dynamic_step_scalar(self.state, cur[1], cur[2], seg_end - t, p,
                                                    e, t)
            self.u = (cur[1], cur[2])
            t = seg_end
            if t >= t_end - 1e-12:
                break
            i += 1
        return self.state

    def marker_xy(self) -> tuple[float, float]:
        """Position of the `marker_offset` body point (the CoG when the effect is off)."""
        s, e = self.state, self.effects
        x, y, psi = s[IX], s[IY], s[IPSI]
        c, sn = math.cos(psi), math.sin(psi)
        return (x + e.forward_m * c - e.left_m * sn, y + e.forward_m * sn + e.left_m * c)
