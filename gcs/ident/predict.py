"""The one k-step predictor of both identifications (`gcs.sysid` and `gcs.diagnose`).

`predict_windows` runs B parameter sets over S windows of a prepared grid (`t` (N,), `u`
(N, 2), step `dt`) in ONE `rover_model.dynamics.simulate_grid` call:

- parameters: a `VehicleParams` whose fields may be (B, 1) arrays (the dynamics broadcast
  them), and `EffectSet`: the structural effects (latency, pose time offset, steering rate
  limit, tyre saturation, Pacejka tyres, drivetrain fall-off, rolling friction, motor force) as
  scalars of the call, the input-side effects (steering nonlinearity, asymmetry and offset,
  throttle lag, dead band, battery sag) and the marker offset as scalars or (B, 1) arrays;
- effects applied one way (`applied_commands`): the latency plus the pose time offset (a pose
  stream stamped late is, in stamp time, a vehicle whose commands act that much later; the
  sum may be < 0) shifts the commands by its whole steps, the input-side effects map the
  shifted commands to their actuator targets at the time they act (contracts section 3), and
  the commands handed to the integrator are the ones whose linear targets are those targets;
  the throttle lag becomes, per grid step, the mean of the lagged command; the fractional
  delay stays with the integrator, which splits each step at the switch instant;
- actuator states at a window start from the command history (`actuator_history`: the exact
  first-order wheel response over the whole log from a given start wheel speed, the
  steering by its exact lag or slew), body states given by the caller (data-derived ones
  move from the measured point to the CoG with `cog_states`), the output map `observe`;
- one substep rule (`window_substeps`): per window, the stiffness rule of
  `rover_model.dynamics.substeps_each` at the window's slowest data speed (0.8 of it) and the
  batch's stiffest parameters, held over the window, with a transient substep where the
  applied steering command changes. The prediction is then a smooth function of the
  parameters and start states (finite-difference Jacobians and solver steps rely on that),
  and a window at standstill does not set the others' count.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from rover_model.dynamics import simulate_grid, slew_histories, substeps_each
from rover_model.effects import Effects
from rover_model.vehicle import ID, IW, VehicleParams

from .signals import first_order_zoh, slew_history, throttle_effective

SUBSTEP_SPEED_MARGIN = 0.8
"""The substep rule uses this fraction of a window's slowest data speed (the model's speed may
dip below the data's)."""


_MAPPED = ("delay_s", "rate_rad_s", "force_max_n", "delta_max_rad", "offset_rad", "deadband_us",
           "rate_per_s", "forward_m", "left_m", "delta_left_max_rad", "delta_right_max_rad",
           "trim_offset_rad", "mu_front", "mu_rear", "shape_c", "curvature_e", "lag_s",
           "v_free_mps", "pose_lag_s", "force_n", "gain_n_per_unit", "force_n_per_rad",
           "coeff_n_s_per_m", "rear_bias", "shape_c_rear")


@dataclass(frozen=True)
class EffectSet:
    """Effect parameters of one predictor call (contracts section 3 names and units).

    delay_s, rate_rad_s, force_max_n, mu_front, mu_rear, shape_c, curvature_e, shape_c_rear,
    v_free_mps, pose_lag_s, force_n, gain_n_per_unit, force_n_per_rad, coeff_n_s_per_m, rear_bias: scalars
    (0 = off); delta_max_rad, offset_rad, deadband_us, rate_per_s, forward_m, left_m,
    delta_left_max_rad, delta_right_max_rad, trim_offset_rad, lag_s: scalars or (B, 1) arrays
    (0 = off)."""

    delay_s: float = 0.0
    rate_rad_s: float = 0.0
    force_max_n: float = 0.0
    delta_max_rad: object = 0.0
    offset_rad: object = 0.0
    deadband_us: object = 0.0
    rate_per_s: object = 0.0
    forward_m: object = 0.0
    left_m: object = 0.0
    delta_left_max_rad: object = 0.0
    delta_right_max_rad: object = 0.0
    trim_offset_rad: object = 0.0
    mu_front: float = 0.0
    mu_rear: float = 0.0
    shape_c: float = 0.0
    curvature_e: float = 0.0
    shape_c_rear: float = 0.0
    lag_s: object = 0.0
    v_free_mps: float = 0.0
    pose_lag_s: float = 0.0
    force_n: float = 0.0
    gain_n_per_unit: float = 0.0
    force_n_per_rad: float = 0.0
    coeff_n_s_per_m: float = 0.0
    rear_bias: float = 0.0

    @classmethod
    def of(cls, e: Effects) -> "EffectSet":
        """The set of an `Effects`; an effect field this predictor does not map is an error
        (a new catalogue effect needs its place in `applied_commands` or `structural`)."""
        unknown = [f.name for f in dataclasses.fields(e)
                   if f.name not in _MAPPED and getattr(e, f.name) != f.default]
        if unknown:
            raise ValueError(f"the predictor does not map the effect field(s) {unknown}")
        return cls(**{n: getattr(e, n) for n in _MAPPED})

    @property
    def command_delay_s(self) -> float:
        """How late the commands act in the pose stamps' time (s): latency plus pose offset."""
        return float(self.delay_s) + float(self.pose_lag_s)

    def structural(self, delay_s: float) -> Effects:
        """The `Effects` the integrator applies itself (`delay_s`: the fractional rest): the
        steering rate limit and the body's (tyre saturation, Pacejka tyres, drivetrain
        fall-off, rolling friction, motor force, steering drag, viscous friction, axle balance);
        the input-side effects are in the commands already."""
        return Effects(delay_s=delay_s, rate_rad_s=float(self.rate_rad_s),
                       force_max_n=float(self.force_max_n), mu_front=float(self.mu_front),
                       mu_rear=float(self.mu_rear), shape_c=float(self.shape_c),
                       curvature_e=float(self.curvature_e), shape_c_rear=float(self.shape_c_rear),
                       v_free_mps=float(self.v_free_mps),
                       force_n=float(self.force_n),
                       gain_n_per_unit=float(self.gain_n_per_unit),
                       force_n_per_rad=float(self.force_n_per_rad),
                       coeff_n_s_per_m=float(self.coeff_n_s_per_m), rear_bias=float(self.rear_bias))

    @property
    def has_marker(self) -> bool:
        return bool(np.any(np.asarray(self.forward_m) != 0) or np.any(np.asarray(self.left_m) != 0))


def _on(x) -> bool:
    return bool(np.any(np.asarray(x) != 0))


def _tanh_limit(d, lim):
    """L tanh(d / L) where the limit L > 0, else d."""
    lim = np.asarray(lim, float)
    safe = np.where(lim > 0, lim, 1.0)
    return np.where(lim > 0, safe * np.tanh(d / safe), d)


def lagged_command(u: np.ndarray, lag_s, dt: float) -> np.ndarray:
    """The `drivetrain` throttle lag on a grid: per step the mean of the first-order lagged
    command over it (what `rover_model.dynamics.lagged_throttle` hands the integrator),
    settled on the first command. u (N,) or (1, N); lag_s scalar or (B, 1). Returns (B, N)."""
    from scipy.signal import lfilter

    lag = np.asarray(lag_s, float).reshape(-1)
    u = np.asarray(u, float).reshape(-1)
    out = np.broadcast_to(u, (lag.size, u.size)).copy()
    for i, tl in enumerate(lag):
        if tl <= 1e-9:
            continue
        q = math.exp(-dt / tl)
        gm = tl / dt * (1.0 - q)
        end, _ = lfilter([1.0 - q], [1.0, -q], u, zi=[q * u[0]])   # lagged command at k + 1
        start = np.concatenate([u[:1], end[:-1]])
        out[i] = u + (start - u) * gm
    return out


def applied_commands(t: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams,
                     eff: EffectSet):
    """Commands (B, N, 2) for the integrator and the fractional delay (s) it keeps.

    The whole steps of the command delay (`EffectSet.command_delay_s`) shift the commands; the
    steering nonlinearity, asymmetry (trim offset, then the side's limit) and offset, the
    throttle lag (on the issued commands), the dead band and the battery sag (at the time the command acts, t[k]) are
    folded into equivalent commands whose linear eq. 3.5 targets equal the affected ones."""
    n = u.shape[0]
    d = eff.command_delay_s
    m = int(math.floor(d / dt + 1e-9))
    rest = d - m * dt
    if rest < 1e-9:
        rest = 0.0
    idx = np.clip(np.arange(n) - m, 0, n - 1)
    us = u[None, idx, 0]
    # the lag acts on the issued commands (settled on the first), then the delay shifts them
    ut = lagged_command(u[:, 1], eff.lag_s, dt)[:, idx] if _on(eff.lag_s) else u[None, idx, 1]
    asym = _on(eff.delta_left_max_rad) or _on(eff.delta_right_max_rad) or _on(eff.trim_offset_rad)
    if _on(eff.delta_max_rad) or _on(eff.offset_rad) or asym:
        k = params.steer_sign * params.K_delta
        dl = k * (us - params.steer_trim)
        if _on(eff.delta_max_rad):
            dl = _tanh_limit(dl, eff.delta_max_rad)
        if asym:
            dl = dl + np.asarray(eff.trim_offset_rad, float)
            dl = np.where(dl > 0, _tanh_limit(dl, eff.delta_left_max_rad),
                          _tanh_limit(dl, eff.delta_right_max_rad))
        dl = dl + eff.offset_rad
        us = params.steer_trim + dl / k
    if _on(eff.deadband_us) or _on(eff.rate_per_s):
        db = np.asarray(eff.deadband_us, float)
        sag = np.asarray(eff.rate_per_s, float)
        e = throttle_effective(ut - params.throttle_trim, db if _on(db) else None,
                               sag if _on(sag) else None, t[None, :])
        ut = params.throttle_trim + e
    b = max(np.shape(us)[0], np.shape(ut)[0])
    out = np.empty((b, n, 2))
    out[..., 0] = us
    out[..., 1] = ut
    return out, rest


def actuator_history(ua: np.ndarray, dt: float, params: VehicleParams, eff: EffectSet,
                     rest_s: float, w0, starts) -> tuple[np.ndarray, np.ndarray]:
    """Wheel speed (rad/s) and steering angle (rad), (B, S) at the grid indices `starts`, from
    the integrator's commands `ua` (B, N, 2) with the fractional delay `rest_s`, the wheel from
    w0 (B,) at the log start and the steering from its first target.

    Both are exact responses over the whole history (a slew-limited steering never forgets
    its start when the targets move faster than the slew)."""
    starts = np.asarray(starts, int)
    b, n = ua.shape[0], ua.shape[1]
    d_t = np.broadcast_to(params.steer_sign * params.K_delta * (ua[..., 0] - params.steer_trim),
                          (b, n))
    w_t = np.broadcast_to(params.K_omega * (ua[..., 1] - params.throttle_trim), (b, n))
    tau_w = np.broadcast_to(np.asarray(params.tau_omega, float), (b, 1))[:, 0]
    tau_d = np.broadcast_to(np.asarray(params.tau_delta, float), (b, 1))
    w0 = np.broadcast_to(np.asarray(w0, float), (b,))
    fa, fb = rest_s, dt - rest_s

    def first_order(tgt, tau, y0):
        prev = np.concatenate([tgt[:1], tgt[:-1]])
        return first_order_zoh(tgt, prev, tau, fa, fb, y0)[:n]

    # parameter sets that differ only off the wheel (or the steering) share its history
    rows = np.concatenate([w_t, tau_w[:, None], w0[:, None]], axis=1)
    first, inv = _distinct_rows(rows)
    w = np.stack([first_order(w_t[i], float(tau_w[i]), float(w0[i]))[starts] for i in first])[inv]
    key = np.concatenate([d_t, tau_d], axis=1)
    first, inv = _distinct_rows(key)
    if eff.rate_rad_s <= 0:
        st = np.stack([first_order(d_t[i], float(tau_d[i, 0]), float(d_t[i, 0]))[starts]
                       for i in first])
        return w, st[inv]
    rate = float(eff.rate_rad_s)
    hist = slew_histories(d_t[first], tau_d[first, 0], rate, fa, fb)
    if hist is None:   # no compiled kernel: the scalar recursion
        hist = np.stack([slew_history(d_t[i], float(tau_d[i, 0]), rate, fa, fb) for i in first])
    return w, hist[:, starts][inv]


def _distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the first row of each distinct row of the 2-D `rows`, the distinct row of
    each row): rows are equal when their bytes are (a hash per row, no sort of long rows)."""
    seen: dict = {}
    first = []
    inv = np.empty(rows.shape[0], int)
    for i in range(rows.shape[0]):
        j = seen.setdefault(rows[i].tobytes(), len(first))
        if j == len(first):
            first.append(i)
        inv[i] = j
    return np.array(first, int), inv


def cog_states(est: np.ndarray, forward_m, left_m) -> np.ndarray:
    """Body states (..., 6) of the measured point moved to the CoG for a marker offset
    (forward_m, left_m: scalars or arrays broadcasting against est[..., 0])."""
    out = np.array(est, float, copy=True)
    f = np.asarray(forward_m, float)
    lf = np.asarray(left_m, float)
    if not (np.any(f != 0) or np.any(lf != 0)):
        return out
    out = np.broadcast_to(out, np.broadcast_shapes(out.shape, f.shape + (1,))).copy()
    c, s = np.cos(est[..., 2]), np.sin(est[..., 2])
    out[..., 0] = est[..., 0] - f * c + lf * s
    out[..., 1] = est[..., 1] - f * s - lf * c
    out[..., 3] = est[..., 3] + est[..., 5] * lf
    out[..., 4] = est[..., 4] - est[..., 5] * f
    return out


def observe(states: np.ndarray, forward_m, left_m) -> np.ndarray:
    """Pose ``[x, y, yaw]`` a mocap reports (the marker point); forward_m/left_m broadcast
    against states[..., 0]."""
    x, y, psi = states[..., 0], states[..., 1], states[..., 2]
    f = np.asarray(forward_m, float)
    lf = np.asarray(left_m, float)
    if np.any(f != 0) or np.any(lf != 0):
        c, s = np.cos(psi), np.sin(psi)
        x = x + f * c - lf * s
        y = y + f * s + lf * c
    return np.stack([x, y, psi], axis=-1)


def window_substeps(dt: float, v_min, params: VehicleParams, b: int) -> np.ndarray:
    """(B, S) RK4 substeps per step: the stiffness rule at each window's slowest data speed
    v_min (S,) (`SUBSTEP_SPEED_MARGIN`), the largest over the B parameter sets."""
    v = SUBSTEP_SPEED_MARGIN * np.nan_to_num(np.abs(np.asarray(v_min, float)), nan=0.0)
    n = substeps_each(dt, v[None, :], 0.0, params)
    n = np.broadcast_to(n, (max(b, n.shape[0]) if n.ndim == 2 else b, v.size))
    return np.broadcast_to(n.max(axis=0), (b, v.size)).astype(np.int64)


def predict_windows(t: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams,
                    eff: EffectSet, starts, n_steps: int, body0: np.ndarray, w0_log,
                    n_substeps: Optional[np.ndarray] = None, v_min=None,
                    wheel0: Optional[np.ndarray] = None, states_out: bool = False) -> np.ndarray:
    """Predicted observed poses (B, S, n_steps + 1, 3) (states (..., 8) with `states_out`).

    body0 (B, S, 6): CoG body states at the window starts; w0_log (B,): the wheel speed at the
    log start (the wheel history's initial value); wheel0 (B, S): start wheel speeds that
    replace the history's where finite. n_substeps (B, S) fixes the schedule (a fit's frozen
    one); default `window_substeps` at v_min (S,) (0: the slowest rule)."""
    starts = np.asarray(starts, int)
    b, s = body0.shape[0], body0.shape[1]
    nk = u.shape[0]
    ua, rest = applied_commands(t, u, dt, params, eff)
    ua = np.broadcast_to(ua, (b,) + ua.shape[1:])
    w_s, st_s = actuator_history(ua, dt, params, eff, rest, w0_log, starts)
    x0 = np.empty((b, s, 8))
    x0[..., :6] = body0
    x0[..., IW] = w_s
    if wheel0 is not None:
        x0[..., IW] = np.where(np.isfinite(wheel0), wheel0, w_s)
    x0[..., ID] = st_s
    cols = np.minimum(starts[:, None] + np.arange(n_steps)[None, :], nk - 1)
    useg = ua[:, cols]                                    # (B, S, n, 2)
    ub = ua[:, np.maximum(starts - 1, 0)]                 # (B, S, 2)
    if n_substeps is None:
        n_substeps = window_substeps(dt, np.zeros(s) if v_min is None else v_min, params, b)
    # a trial far outside the data's regime may diverge: callers treat non-finite output
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        states = simulate_grid(x0, useg, dt, params, eff.structural(rest), 0.0, ub,
                               n_substeps=np.asarray(n_substeps, np.int64),
                               command_transients=True)
    if states_out:
        return states
    f = np.asarray(eff.forward_m, float)
    lf = np.asarray(eff.left_m, float)
    return observe(states, f[..., None] if f.ndim == 2 else f, lf[..., None] if lf.ndim == 2 else lf)


def window_min_speed(speed: np.ndarray, starts, n_steps: int) -> np.ndarray:
    """(S,) slowest of the (N,) data speeds over each window [start, start + n_steps]."""
    starts = np.asarray(starts, int)
    n = speed.shape[0]
    idx = np.minimum(starts[:, None] + np.arange(n_steps + 1)[None, :], n - 1)
    sp = np.abs(speed[idx])
    with np.errstate(all="ignore"):
        out = np.nanmin(np.where(np.isfinite(sp), sp, np.inf), axis=1)
    return np.where(np.isfinite(out), out, 0.0)
