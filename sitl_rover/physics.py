"""The simulated rover body: servo PWMs -> RC dynamic model (contracts 2) with hidden effects.

Pure (no I/O, no clocks): `step(steer_pwm, throttle_pwm, t_s, dt_s)` advances the state by one
fixed physics step. The `latency` effect keeps the command history in a deque and splits the
step exactly at every delayed command switch (as `dynamics.simulate_grid` does).

Integrator work is bounded: the stiffness rule (`dynamics.substeps_for`) asks for the most RK4
substeps at standstill (vx = 0, rim speed 0: slip stiffness C_sigma / (m v_slip_min) and the
blended tyre stiffness both peak there), so that count bounds every step of a parameter set.
Parameters needing more than `MAX_SUBSTEPS_PER_STEP` are refused where they enter
(`check_integrator_work`), and a body handed such parameters anyway holds still instead of
integrating, so no parameter combination can stall the physics loop.
"""
from __future__ import annotations

import math
from collections import deque

from rover_common.config import ConfigError
from rover_common.mathns import FLOAT
from rover_model.dynamics import lagged_throttle, rc_dynamic_step_scalar, substeps_for
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import IPSI, IX, IY, VehicleParams

MIN_VALID_PWM = 500.0
"""Below this a servo output counts as "no pulse" (e.g. MOT_SAFE_DISARM): the actuator holds
trim, like ArduPilot's SIM_Rover treating servo 0 as zero throttle."""


MAX_SUBSTEPS_PER_STEP = 64
"""RK4 substeps one physics step may cost (at 240 Hz: about 15k substeps per simulated second,
still faster than real time); the profiles need one."""


def worst_case_substeps(params: VehicleParams, dt_s: float) -> float:
    """Substeps the stiffness rule asks for per `dt_s` step in the stiffest state (inf if the
    count is not a finite number)."""
    try:
        n = substeps_for(dt_s, 0.0, 0.0, params)
    except (OverflowError, ValueError, ZeroDivisionError):
        return math.inf
    return float(n) if math.isfinite(n) else math.inf


def check_integrator_work(params: VehicleParams, dt_s: float) -> None:
    """Raise ConfigError if `params` need more than MAX_SUBSTEPS_PER_STEP per `dt_s` step."""
    n = worst_case_substeps(params, dt_s)
    if n > MAX_SUBSTEPS_PER_STEP:
        raise ConfigError(
            f"vehicle too stiff to simulate: {n:.3g} integrator substeps per {dt_s * 1e3:.3g} ms "
            f"step (limit {MAX_SUBSTEPS_PER_STEP}); lower C_sigma or C_alpha, or raise m, I_z "
            f"or v_slip_min (C_sigma/(m v_slip_min) = "
            f"{params.C_sigma / (params.m * params.v_slip_min):.3g} 1/s)")


class RoverBody:
    def __init__(self, params: VehicleParams, effects: Effects = NO_EFFECTS,
                 x0: tuple = (0.0,) * 8):
        self.params = params
        self._ok = (None, 0.0)  # (params, dt_s) last found within the work bound
        self.refused_steps = 0
        self.effects = effects
        self.state = tuple(float(v) for v in x0)
        self.u = (params.steer_trim, params.throttle_trim)
        self.uf = params.throttle_trim  # the lagged throttle of the `drivetrain` effect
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
        if p is not self._ok[0] or dt_s > self._ok[1]:
            if worst_case_substeps(p, dt_s) > MAX_SUBSTEPS_PER_STEP:
                self.refused_steps += 1  # hold still: a stalled loop would also stop the link
                self.state = self.state[:3] + (0.0,) * 5
                return self.state
            self._ok = (p, dt_s)
        d = e.delay_s
        if d <= 0:
            self.u = u
            self._advance(u[0], u[1], dt_s, t_s)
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
                self._advance(cur[1], cur[2], seg_end - t, t)
            self.u = (cur[1], cur[2])
            t = seg_end
            if t >= t_end - 1e-12:
                break
            i += 1
        return self.state

    def _advance(self, steer: float, thr: float, h_s: float, t_s: float) -> None:
        """Integrate `h_s` seconds under the applied command (through the throttle lag)."""
        e = self.effects
        if e.lag_s > 0:
            thr, self.uf = lagged_throttle(self.uf, thr, h_s, e.lag_s, FLOAT)
        self.state = rc_dynamic_step_scalar(self.state, steer, thr, h_s, self.params, e, t_s)

    def marker_xy(self) -> tuple[float, float]:
        """Position of the `marker_offset` body point (the CoG when the effect is off)."""
        s, e = self.state, self.effects
        x, y, psi = s[IX], s[IY], s[IPSI]
        c, sn = math.cos(psi), math.sin(psi)
        return (x + e.forward_m * c - e.left_m * sn, y + e.forward_m * sn + e.left_m * c)
