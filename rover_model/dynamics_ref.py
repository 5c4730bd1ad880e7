"""The numpy reference implementation of the RC vehicle model (contracts section 2).

`rover_model.dynamics` is the public interface; it runs the compiled kernel
(`rover_model._kernel`), and this module is the readable reference that kernel is tested
against (to 1e-9, `tests/test_kernel.py`) and the fallback where numba is unavailable.
Pure functions of (state, input, params): no I/O, no clocks. Batched over leading dimensions
(numpy) and with a scalar path (`math`); both run the same formulas (`_derivatives`).
A batch here shares one substep schedule (its stiffest member's); the kernel gives every
vehicle its own, which equals this module run on each vehicle alone.

State (`vehicle.STATE_NAMES`): ``[x, y, yaw, vx, vy, yaw_rate, wheel_speed, steer]``.
Input: ``[steer_pwm, throttle_pwm]`` (us, or normalized units for `input_units: normalized`).

Integration (`rc_dynamic_step`): over one zero-order-hold input interval the two first-order
actuators (eq. 3.5) are linear with a constant target, so they are evaluated in closed form at
every RK4 stage time; `tau_delta = 1.3 ms` is then exact at any step, and with the steering slew
limit effect the closed form is the piecewise ramp-then-exponential solution. The six body
states (eq. 3.8 with the eq. 2.12 kinematics) use classical RK4 with substeps no longer than
`H_MAX_S` and short enough for the slip stiffness (it grows as 1/(r*w)). The lateral/yaw tyre
modes stiffen as 1/vx towards standstill; where a substep would not resolve them they go into
the linear part of an exponential RK4 substep (`_substep`), so the substep count does not grow
with them (only `TYRE_GAIN` bounds it, for a tyre leaving a slide within a substep). Below `v_kin_lo` the lateral velocity and yaw rate relax to the kinematic
bicycle's values (the tyre slip angles are singular at standstill); between `v_kin_lo` and
`v_kin_hi` the two are blended smoothly.

Slip ratio: contracts eq. 2.3, written as ``(r*w - vx) / max(|r*w|, |vx|, v_slip_min)``: identical
for forward driving above `v_slip_min` (0.05 m/s), the right sign in reverse, and no 0/0 at
standstill. The floor is the low-speed convention of the independent reference implementation
(`shared/reference/model_vectors`, matched to 1e-6 m/s at start-up); without it the slip force
is infinitely stiff as r*w -> 0.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from rover_common.mathns import FLOAT

from .effects import NO_EFFECTS, Effects
from .vehicle import IPSI, IR, IVX, IVY, IW, IX, IY, ID, VehicleParams

H_MAX_S = 0.02
"""Longest RK4 body substep (s); halving it changes a 20 s run by far less than 1 mm."""
TAU_KIN_S = 0.02
"""Relaxation time of vy and yaw rate to their kinematic values at very low speed (s)."""
_STIFF_GAIN = 1.0
"""Substep h <= _STIFF_GAIN / (largest local rate); RK4 is stable to 2.78."""


RESIST_SIGN_MPS = 0.1
"""Speed scale (m/s) of the smoothed sign tanh(vx / RESIST_SIGN_MPS) of `rolling_friction`: the
force is within 4 % of its full value above 0.2 m/s, and its stiffness at
standstill, F / (m RESIST_SIGN_MPS), keeps RK4 stable at the longest substep (`H_MAX_S`) for a
resistance up to m * g (H_MAX_S * g / RESIST_SIGN_MPS = 1.96 < 2.78) without a term in the
substep rule."""

_S = FLOAT  # the scalar fast path's math namespace


def actuator_targets(u_steer: Any, u_throttle: Any, params: VehicleParams,
                     effects: Effects = NO_EFFECTS, t_s: float = 0.0, xp: Any = np):
    """Steady-state steering angle (rad) and wheel speed (rad/s) the actuators head for.

    Eq. 3.5 targets, with the steering nonlinearity/offset, throttle dead band and battery sag
    effects of contracts section 3 applied.
    """
    d = params.steer_sign * params.K_delta * (u_steer - params.steer_trim)
    left, right = effects.delta_left_max_rad, effects.delta_right_max_rad
    if left != 0 or right != 0 or effects.trim_offset_rad != 0:
        d = _asymmetric_map(d + effects.trim_offset_rad, left, right, xp)
    if effects.delta_max_rad > 0:
        d = effects.delta_max_rad * xp.tanh(d / effects.delta_max_rad)
    if effects.offset_rad != 0:
        d = d + effects.offset_rad
    e = u_throttle - params.throttle_trim
    if effects.deadband_us > 0:
        e = xp.sign(e) * xp.maximum(xp.abs(e) - effects.deadband_us, 0.0)
    k_omega = params.K_omega
    if effects.rate_per_s > 0:
        k_omega = k_omega * xp.maximum(1.0 - effects.rate_per_s * t_s, 0.0)
    return d, k_omega * e


def _asymmetric_map(d, left, right, xp):
    """`steering_asymmetric`: L*tanh(d/L) with L the left limit for d > 0 and the right one
    for d < 0 (rad); a limit of 0 leaves its side linear. Slope 1 at 0 on both sides."""
    pos = left * xp.tanh(d / left) if left > 0 else d
    neg = right * xp.tanh(d / right) if right > 0 else d
    return xp.where(d > 0, pos, neg)


def lagged_throttle(uf0, u_throttle, h_s, lag_s: float, xp: Any = np):
    """The `drivetrain` lag over one held interval of `h_s` seconds.

    The lagged throttle command follows uf' = (u - uf)/lag_s from `uf0`; returns (its mean over
    the interval, which the model applies over it; its value at the end). Like
    `latency`, the lag is the caller's: it needs the command history, which the state lacks.
    """
    g = -xp.expm1(-h_s / lag_s) if xp is np else -math.expm1(-h_s / lag_s)
    e0 = uf0 - u_throttle
    return u_throttle + e0 * g * (lag_s / h_s), u_throttle + e0 * (1.0 - g)


def _first_order(y0, target, tau, elapsed, xp):
    return target + (y0 - target) * xp.exp(-elapsed / tau)


def _slew_limited(y0, target, tau, rate, elapsed, xp):
    """Exact solution of y' = clip((target - y)/tau, -rate, rate) after `elapsed` seconds."""
    e0 = y0 - target
    a = xp.abs(e0)
    s = xp.sign(e0)
    band = rate * tau
    t1 = (a - band) / rate  # time spent on the slew ramp (<= 0 when never saturated)
    ramp = y0 - s * rate * elapsed
    expo = target + s * xp.minimum(a, band) * xp.exp(-(elapsed - xp.maximum(t1, 0.0)) / tau)
    return xp.where(elapsed < t1, ramp, expo)


def _actuators_at(steer0, w0, d_tgt, w_tgt, elapsed, params, effects, xp):
    if effects.rate_rad_s > 0:
        steer = _slew_limited(steer0, d_tgt, params.tau_delta, effects.rate_rad_s, elapsed, xp)
    else:
        steer = _first_order(steer0, d_tgt, params.tau_delta, elapsed, xp)
    return steer, _first_order(w0, w_tgt, params.tau_omega, elapsed, xp)


def _derivatives(psi, vx, vy, r, w, steer, params: VehicleParams, effects: Effects, xp,
                 steer_trig=None):
    """Body derivatives (dX, dY, dpsi, dvx, dvy, dr): thesis eq. 3.8 with eq. 2.12 kinematics.

    `steer_trig` = (cos, sin) of `steer` when the caller has them (RK4 stages 2 and 3 share
    the steering angle).
    """
    m, iz, lf, lr = params.m, params.inertia, params.l_f, params.l_r
    c, s = xp.cos(psi), xp.sin(psi)
    dx = vx * c - vy * s
    dy = vx * s + vy * c

    avx = xp.abs(vx)
    lo, hi = params.v_kin_lo, params.v_kin_hi
    # all members above the blend band: the dynamic model alone (skips the kinematic terms)
    # (ndarray.min: np.min's dispatch is a measurable share of the diagnosis's time at its batch sizes)
    dynamic = (bool(avx.min() >= hi) if isinstance(avx, np.ndarray) else bool(np.min(avx) >= hi)) \
        if xp is np else avx >= hi
    if dynamic:
        vx_safe = vx
    else:
        z = xp.minimum(xp.maximum((avx - lo) / (hi - lo), 0.0), 1.0)  # not clip: numpy's is slow
        wb = z * z * (3.0 - 2.0 * z)  # smoothstep: 0 kinematic, 1 dynamic
        # vx is floored where the blend has switched the tyres off
        vx_safe = xp.where(avx < lo, xp.where(vx < 0, -lo, lo), vx)

    # Tyres (eq. 2.2-2.4). atan(./vx) equals the contract's atan2 for vx > 0 and is the usual
    # symmetric form in reverse.
    alpha_f = steer - xp.arctan((vy + lf * r) / vx_safe)
    alpha_r = -xp.arctan((vy - lr * r) / vx_safe)
    ca_f, ca_r = axle_stiffness(params.C_alpha, effects.rear_bias)
    f_yf = ca_f * alpha_f
    f_yr = ca_r * alpha_r
    if effects.mu_front != 0 or effects.mu_rear != 0:
        f_yf, f_yr = _pacejka(alpha_f, alpha_r, f_yf, f_yr, params, effects, xp)
    if effects.force_max_n > 0:
        fm = effects.force_max_n
        f_yf = fm * xp.tanh(f_yf / fm)
        f_yr = fm * xp.tanh(f_yr / fm)
    if effects.gain_n_per_unit > 0:
        # motor_force: the wheel-speed state is K_omega times the lagged command; no slip
        f_xr = effects.gain_n_per_unit * w / params.K_omega
    else:
        rw = params.r_wheel * w
        denom = xp.maximum(xp.maximum(xp.abs(rw), avx), params.v_slip_min)
        sigma = xp.minimum(xp.maximum((rw - vx) / denom, -1.0), 1.0)
        f_xr = params.C_sigma * sigma
    if effects.v_free_mps > 0:
        # the driving force (along the motion) falls off with speed; braking is not scaled
        fall = xp.maximum(1.0 - avx / effects.v_free_mps, 0.0)
        f_xr = xp.where(f_xr * vx > 0, f_xr * fall, f_xr)
    if effects.force_n > 0:
        # rolling friction, against the motion (smoothed sign)
        f_xr = f_xr - effects.force_n * xp.tanh(vx / RESIST_SIGN_MPS)
    if effects.force_n_per_rad > 0:
        # steering_drag: the steered wheels scrub, against the motion (smoothed sign)
        f_xr = f_xr - effects.force_n_per_rad * xp.abs(steer) * xp.tanh(vx / RESIST_SIGN_MPS)
    if effects.coeff_n_s_per_m > 0:
        f_xr = f_xr - effects.coeff_n_s_per_m * vx

    cd, sd = (xp.cos(steer), xp.sin(steer)) if steer_trig is None else steer_trig
    f_yf_cd = f_yf * cd
    dvy_dyn = (f_yf_cd + f_yr) / m - r * vx
    dr_dyn = (lf * f_yf_cd - lr * f_yr) / iz
    if dynamic:
        dvx = (f_xr - f_yf * sd - params.mu * vx * avx) / m + r * vy
        return dx, dy, r, dvx, dvy_dyn, dr_dyn
    dvx = (f_xr - wb * f_yf * sd - params.mu * vx * avx) / m + r * vy
    tan_d = xp.tan(xp.minimum(xp.maximum(steer, -1.4), 1.4))
    r_kin = vx * tan_d / (lf + lr)
    vy_kin = lr * r_kin
    dvy = wb * dvy_dyn + (1.0 - wb) * (vy_kin - vy) / TAU_KIN_S
    dr = wb * dr_dyn + (1.0 - wb) * (r_kin - r) / TAU_KIN_S
    return dx, dy, r, dvx, dvy, dr


G_MPS2 = 9.81
"""Gravity (m/s^2): the static axle loads of `tire_pacejka`."""


def axle_stiffness(c_alpha, rear_bias):
    """`tire_balance`: (front, rear) cornering stiffness (N/rad) of the axles."""
    return c_alpha * (1.0 - rear_bias), c_alpha * (1.0 + rear_bias)


def _magic(alpha, mu, load_n, c_alpha, shape_c, curv_e, xp):
    """Pacejka's magic formula D sin(C atan(B a - E (B a - atan(B a)))), D = mu * load,
    B = C_alpha / (C D) (so the slope at zero slip is C_alpha)."""
    d = mu * load_n
    ba = c_alpha / (shape_c * d) * alpha
    return d * xp.sin(shape_c * xp.arctan(ba - curv_e * (ba - xp.arctan(ba))))


def _pacejka(alpha_f, alpha_r, f_yf, f_yr, params: VehicleParams, effects: Effects, xp):
    """`tire_pacejka`: the lateral force of each axle whose peak coefficient is set follows the
    magic formula on that axle's static load (the rear with its own shape factor where
    `shape_c_rear` is set); an axle with mu 0 keeps the linear force."""
    w = params.m * G_MPS2 / (params.l_f + params.l_r)
    c, e = effects.shape_c, effects.curvature_e
    mf, mr = effects.mu_front, effects.mu_rear
    ca_f, ca_r = axle_stiffness(params.C_alpha, effects.rear_bias)
    if mf != 0:
        f_yf = _magic(alpha_f, mf, w * params.l_r, ca_f, c, e, xp)
    if mr != 0:
        f_yr = _magic(alpha_r, mr, w * params.l_f, ca_r, effects.shape_c_rear or c, e, xp)
    return f_yf, f_yr


_V_PEAK: dict = {}


def _blend_peak_speed(lo: float, hi: float) -> float:
    """Speed (m/s) where the blended tyre stiffness wb(v)/v peaks (lo < v_peak <= hi)."""
    key = (lo, hi)
    if key not in _V_PEAK:
        z = np.linspace(0.0, 1.0, 2001)[1:]
        v = lo + z * (hi - lo)
        _V_PEAK[key] = float(v[np.argmax(z * z * (3.0 - 2.0 * z) / v)])
    return _V_PEAK[key]


def tyre_rate(vx, params: VehicleParams, xp: Any = np):
    """Largest rate (1/s) of the lateral/yaw tyre modes at forward speed vx and above.

    Tyre (lateral and yaw) stiffness 2 C_alpha / (m v) and C_alpha (l_f^2 + l_r^2) / (I_z v),
    scaled by the kinematic/dynamic blend weight wb(v) that switches the tyres off at
    standstill; the envelope over all speeds >= |vx| (the speed can rise within a step), which
    is finite: wb(v)/v peaks at `_blend_peak_speed`. It sets how much of the lateral/yaw
    Jacobian the exponential substep takes (`_etd_weight`), not the substep count.
    `tire_balance` moves stiffness between the axles: the lateral mode's sum stays 2 C_alpha
    and the yaw mode's grows by at most |rear_bias| |l_r^2 - l_f^2| / (l_f^2 + l_r^2) <= 0.9,
    inside RK4's stability margin over `_STIFF_GAIN` (2.78).
    """
    lo, hi = params.v_kin_lo, params.v_kin_hi
    ve = xp.maximum(xp.abs(vx), _blend_peak_speed(lo, hi))
    z = xp.minimum(xp.maximum((ve - lo) / (hi - lo), 0.0), 1.0)
    tyre = z * z * (3.0 - 2.0 * z) * params.C_alpha / ve
    return tyre * xp.maximum(2.0 / params.m,
                             (params.l_f ** 2 + params.l_r ** 2) / params.inertia)


def local_rate(vx, rw, params: VehicleParams, xp: Any = np):
    """Largest local rate (1/s) the substep rule resolves, at forward speed vx and wheel rim
    speed rw: the slip stiffness C_sigma / (m max(|rw|, |vx|, v_slip_min)) and the tyre
    modes' `tyre_rate`, or, where resolving the tyre modes would take more than ETD_COST times
    the substeps, only `tyre_rate` / TYRE_GAIN: the exponential substep (`_substep`) then
    takes the stiff lateral/yaw modes (and the relaxation to the kinematic bicycle) exactly.
    """
    avx = xp.abs(vx)
    slip_rate = params.C_sigma / (params.m * xp.maximum(xp.maximum(xp.abs(rw), avx),
                                                        params.v_slip_min))
    tyre = tyre_rate(vx, params, xp)
    etd = xp.maximum(slip_rate, tyre / TYRE_GAIN)
    # RK4 resolving the tyre modes where that costs less than the exponential substeps
    rk4 = xp.maximum(slip_rate, tyre)
    return xp.where(rk4 <= ETD_COST * xp.maximum(etd, 1.0 / H_MAX_S), rk4, etd)


# --- the exponential substep for the stiff lateral/yaw modes ------------------------------------

TYRE_GAIN = 8.0
"""Substep h <= TYRE_GAIN / `tyre_rate`: the exponential substep's linear part is the
Jacobian at the substep start, and a tyre leaving a slide within a substep stiffens by up to
the full `tyre_rate`; the explicit remainder stays stable only while h * tyre_rate is bounded."""
ETD_COST = 2.5
"""An exponential substep costs about this many RK4 substeps (two more derivative calls and
the 2x2 matrix functions)."""
ETD_ON = 1.0
"""h * `tyre_rate` below this: plain RK4 (the lateral/yaw modes are not stiff at this substep;
where the substep rule resolves the tyre modes it is below 1)."""
ETD_FULL = 1.5
"""h * `tyre_rate` above this: the full lateral/yaw Jacobian goes into the exponential part; in
between its weight rises smoothly (smoothstep), so a prediction is a smooth function of the
state and parameters where the treatment changes."""
JAC_REL = 1e-7
"""Finite-difference step of the lateral/yaw Jacobian, relative to the speed scale."""
_TAYLOR_TERMS = 11
"""Taylor terms of phi_3 at a 2x2 argument of norm <= 1/2 (truncation below 1e-15)."""


def _etd_weight(h, vx, params: VehicleParams, xp):
    """Weight (0..1) of the lateral/yaw Jacobian in the exponential part of a substep of h s."""
    z = xp.minimum(xp.maximum((h * tyre_rate(vx, params, xp) - ETD_ON) / (ETD_FULL - ETD_ON),
                              0.0), 1.0)
    return z * z * (3.0 - 2.0 * z)


def _mm(a, b):
    """2x2 product of row-major 4-tuples (entries scalars or arrays)."""
    return (a[0] * b[0] + a[1] * b[2], a[0] * b[1] + a[1] * b[3],
            a[2] * b[0] + a[3] * b[2], a[2] * b[1] + a[3] * b[3])


def _halvings(m, xp):
    """Halvings s >= 0 so that ||m / 2^s||_inf <= 1/2 (exact: from the binary exponent)."""
    nrm = xp.maximum(xp.abs(m[0]) + xp.abs(m[1]), xp.abs(m[2]) + xp.abs(m[3]))
    if xp is np:
        f, e = np.frexp(nrm)
        return np.maximum(0, e + (f > 0.5)).astype(int)
    f, e = math.frexp(nrm)
    return max(0, e + (1 if f > 0.5 else 0))


def _phi_double(e, p1, p2, p3):
    """(e^Y, phi_1..3(Y)) at Y = 2X from their values at X (the phi functions' doubling rules:
    phi_k(2X) = 2^-k (e^X phi_k(X) + sum_j phi_j(X) / (k - j)!))."""
    i = (1.0, 0.0, 0.0, 1.0)
    e2 = _mm(e, e)
    q1 = _mm(p1, tuple(a + b for a, b in zip(e, i)))
    ep2 = _mm(e, p2)
    ep3 = _mm(e, p3)
    return (e2, tuple(0.5 * a for a in q1),
            tuple(0.25 * (a + b + c) for a, b, c in zip(ep2, p1, p2)),
            tuple(0.125 * (a + 0.5 * b + c + d) for a, b, c, d in zip(ep3, p1, p2, p3)))


def _etd_matrices(L, h, xp):
    """The ETDRK4 (Cox & Matthews 2002) coefficient matrices of the 2x2 linear part L (1/s)
    over a substep of h s: e^{hL}, e^{hL/2}, (h/2) phi_1(hL/2), and h times
    phi_1 - 3 phi_2 + 4 phi_3, phi_2 - 2 phi_3, 4 phi_3 - phi_2 at hL.

    Scaling and squaring: phi_3 by its Taylor series at hL / 2^(s+1) of norm <= 1/2, phi_2,
    phi_1 and the exponential from it exactly (phi_k = X phi_{k+1} + 1/k!), then s doublings
    to hL/2 and one more to hL. Any L: no eigenvalues, no division by L.
    """
    half = tuple(0.5 * h * a for a in L)
    s = _halvings(half, xp)
    sc = xp.exp2(-s) if xp is np else 2.0 ** -s
    x = tuple(a * sc for a in half)
    fact = [1.0 / math.factorial(k + 3) for k in range(_TAYLOR_TERMS + 1)]
    p3 = (fact[-1], 0.0, 0.0, fact[-1])
    for c in fact[-2::-1]:
        t = _mm(x, p3)
        p3 = (t[0] + c, t[1], t[2], t[3] + c)
    t = _mm(x, p3)
    p2 = (t[0] + 0.5, t[1], t[2], t[3] + 0.5)
    t = _mm(x, p2)
    p1 = (t[0] + 1.0, t[1], t[2], t[3] + 1.0)
    t = _mm(x, p1)
    e = (t[0] + 1.0, t[1], t[2], t[3] + 1.0)
    if xp is np:
        for k in range(int(np.max(s)) if np.size(s) else 0):
            on = k < s
            nxt = _phi_double(e, p1, p2, p3)
            e, p1, p2, p3 = (tuple(np.where(on, a, b) for a, b in zip(new, old))
                             for new, old in zip(nxt, (e, p1, p2, p3)))
    else:
        for _k in range(s):
            e, p1, p2, p3 = _phi_double(e, p1, p2, p3)
    e_half = e
    q = tuple(0.5 * h * a for a in p1)
    e, p1, p2, p3 = _phi_double(e, p1, p2, p3)
    f1 = tuple(h * (a - 3.0 * b + 4.0 * c) for a, b, c in zip(p1, p2, p3))
    f2 = tuple(h * (b - 2.0 * c) for b, c in zip(p2, p3))
    f3 = tuple(h * (4.0 * c - b) for b, c in zip(p2, p3))
    return e, e_half, q, f1, f2, f3


def _mv(a, x0, x1):
    return a[0] * x0 + a[1] * x1, a[2] * x0 + a[3] * x1


def _substep(psi, vx, vy, r, h, act1, act2, act4, params: VehicleParams, effects: Effects,
             xp, trig2=None):
    """One body substep of h s: the increments (dx, dy, dpsi, dvx) and the new (vy, r).

    act1, act2, act4: (steer, wheel speed) at the substep's start, middle and end. Classical
    RK4, except that the stiff lateral/yaw modes go into the linear part of an exponential
    RK4 (ETDRK4, Cox & Matthews 2002): the Jacobian of (dvy, dr) in (vy, r) at the substep
    start (finite differences of `_derivatives`, so any tyre model), weighted by
    `_etd_weight`. The method is exact for the linear part at any h and is classical RK4 for
    the other states and wherever the weight is 0, so the substep count follows only the
    non-stiff rates (`local_rate`).
    """
    f = _derivatives
    (st1, w1), (st2, w2), (st4, w4) = act1, act2, act4
    k1 = f(psi, vx, vy, r, w1, st1, params, effects, xp)
    sig = _etd_weight(h, vx, params, xp)
    etd = bool(np.any(sig > 0)) if xp is np else sig > 0
    if not etd:
        k2 = f(psi + 0.5 * h * k1[2], vx + 0.5 * h * k1[3], vy + 0.5 * h * k1[4],
               r + 0.5 * h * k1[5], w2, st2, params, effects, xp, trig2)
        k3 = f(psi + 0.5 * h * k2[2], vx + 0.5 * h * k2[3], vy + 0.5 * h * k2[4],
               r + 0.5 * h * k2[5], w2, st2, params, effects, xp, trig2)
        k4 = f(psi + h * k3[2], vx + h * k3[3], vy + h * k3[4], r + h * k3[5],
               w4, st4, params, effects, xp)
        g = h / 6.0
        return (tuple(g * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(4))
                + (vy + g * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4]),
                   r + g * (k1[5] + 2 * k2[5] + 2 * k3[5] + k4[5])))
    # the lateral/yaw Jacobian by forward differences, times the weight
    ev = JAC_REL * (xp.abs(vx) + xp.abs(vy) + params.v_kin_hi)
    er = ev / params.wheelbase
    kv = f(psi, vx, vy + ev, r, w1, st1, params, effects, xp)
    kr = f(psi, vx, vy, r + er, w1, st1, params, effects, xp)
    L = (sig * (kv[4] - k1[4]) / ev, sig * (kr[4] - k1[4]) / er,
         sig * (kv[5] - k1[5]) / ev, sig * (kr[5] - k1[5]) / er)
    E, E2, Q, F1, F2, F3 = _etd_matrices(L, h, xp)

    def nl(k, zv, zr):  # the nonlinear remainder N = f - L z of (dvy, dr)
        lv, lr_ = _mv(L, zv, zr)
        return k[4] - lv, k[5] - lr_

    na = nl(k1, vy, r)
    e2v, e2r = _mv(E2, vy, r)
    qa = _mv(Q, *na)
    av, ar = e2v + qa[0], e2r + qa[1]
    k2 = f(psi + 0.5 * h * k1[2], vx + 0.5 * h * k1[3], av, ar, w2, st2, params, effects, xp,
           trig2)
    nb = nl(k2, av, ar)
    qb = _mv(Q, *nb)
    bv, br = e2v + qb[0], e2r + qb[1]
    k3 = f(psi + 0.5 * h * k2[2], vx + 0.5 * h * k2[3], bv, br, w2, st2, params, effects, xp,
           trig2)
    nc = nl(k3, bv, br)
    ea = _mv(E2, av, ar)
    qc = _mv(Q, 2.0 * nc[0] - na[0], 2.0 * nc[1] - na[1])
    cv, cr = ea[0] + qc[0], ea[1] + qc[1]
    k4 = f(psi + h * k3[2], vx + h * k3[3], cv, cr, w4, st4, params, effects, xp)
    nd = nl(k4, cv, cr)
    g = h / 6.0
    ez = _mv(E, vy, r)
    t1 = _mv(F1, *na)
    t2 = _mv(F2, nb[0] + nc[0], nb[1] + nc[1])
    t3 = _mv(F3, *nd)
    return (tuple(g * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(4))
            + (ez[0] + t1[0] + 2.0 * t2[0] + t3[0], ez[1] + t1[1] + 2.0 * t2[1] + t3[1]))


def _n_substeps(dt_s: float, vx, rw, params: VehicleParams, xp) -> int:
    """Substeps so that h <= H_MAX_S and h * (largest `local_rate`) <= _STIFF_GAIN."""
    rate = local_rate(vx, rw, params, xp)
    rate_max = float(np.max(rate)) if xp is np else float(rate)
    h = min(H_MAX_S, _STIFF_GAIN / rate_max)
    return max(1, int(math.ceil(dt_s / h - 1e-9)))


def substeps_for(dt_s: float, vx, rw, params: VehicleParams) -> int:
    """RK4 substeps per `dt_s` step that the stiffness rule asks for at forward speed(s) vx
    (m/s) and wheel rim speed(s) rw (m/s); the largest over any batched values/parameters.
    A caller that needs a fixed schedule (a fit) passes it to `simulate_grid`."""
    return _n_substeps(dt_s, np.asarray(vx, float), np.asarray(rw, float), params, np)


_TRANSIENT_RAD = 1e-6
"""A steering error above this (rad) at a step start gets the short transient substeps."""
_TRANSIENT_TAUS = 6.0
_TRANSIENT_SUBSTEPS = 1
"""One RK4 substep over the first 6 tau_delta: 0.35 mm from the reference runs (3 give 0.01 mm
at 1.85x the cost of a 50 Hz step)."""


def _substep_schedule(dt_s: float, n: int, transient: bool, params: VehicleParams):
    """(start, length) of the RK4 substeps over one step.

    After a steering command change the servo settles within a few `tau_delta` (1.3 ms): that
    transient gets its own substep over the first min(6 tau_delta, dt/(n+1)) so the stages
    see it, then `n` uniform substeps. The transient substep is no longer than the others (a
    slow servo must not make a substep longer than the stiffness rule allows). The split point
    is continuous in tau_delta, so a fitted tau_delta sees a continuous cost.
    """
    sched = []
    t0 = 0.0
    if transient:
        t1 = min(dt_s / (n + 1), _TRANSIENT_TAUS * float(np.max(params.tau_delta)))
        h1 = t1 / _TRANSIENT_SUBSTEPS
        sched = [(k * h1, h1) for k in range(_TRANSIENT_SUBSTEPS)]
        t0 = t1
    h = (dt_s - t0) / n
    sched += [(t0 + k * h, h) for k in range(n)]
    return sched


def rc_dynamic_step(state, u, dt_s: float, params: VehicleParams,
                    effects: Effects = NO_EFFECTS, t_s: float = 0.0,
                    n_substeps: int | None = None, transient: bool | None = None) -> np.ndarray:
    """Advance the RC dynamic model (thesis eq. 3.8) by `dt_s` under a held input.

    state: (..., 8); u: (..., 2) ``[steer_pwm, throttle_pwm]``; returns the new state (..., 8).
    `t_s` is the time since the log/run start (used by `battery_sag` only). The `latency`
    effect and the `drivetrain` lag are the caller's: pass the command in effect
    (`delayed_command`, `lagged_throttle`, `simulate_grid`).
    `n_substeps` and `transient` fix the substep schedule (see `step_from_targets`).
    """
    state = np.asarray(state, dtype=float)
    u = np.asarray(u, dtype=float)
    if dt_s <= 0:
        return state.copy()
    d_tgt, w_tgt = actuator_targets(u[..., 0], u[..., 1], params, effects, t_s, np)
    return step_from_targets(state, d_tgt, w_tgt, dt_s, params, effects, n_substeps, transient)


def step_from_targets(state, d_tgt, w_tgt, dt_s: float, params: VehicleParams,
                      effects: Effects = NO_EFFECTS, n_substeps: int | None = None,
                      transient: bool | None = None) -> np.ndarray:
    """`rc_dynamic_step` given the actuator targets (rad, rad/s) instead of the commands.

    For callers that transform the commands themselves (the diagnosis fits effect parameters
    per window). `n_substeps` (uniform RK4 substeps after any steering transient) defaults to
    the stiffness rule of `_n_substeps` on the current state; `transient` (whether the first
    substep covers a steering transient) defaults to "some member's steering is away from its
    target". A fit passes both, so its cost does not jump where the state-dependent rule
    switches.
    """
    x, y, psi = state[..., IX], state[..., IY], state[..., IPSI]
    vx, vy, r = state[..., IVX], state[..., IVY], state[..., IR]
    w0, steer0 = state[..., IW], state[..., ID]
    n = n_substeps if n_substeps is not None else _n_substeps(
        dt_s, vx, params.r_wheel * np.maximum(np.abs(w0), np.abs(w_tgt)), params, np)
    if transient is None:
        transient = bool(np.any(np.abs(steer0 - d_tgt) > _TRANSIENT_RAD))
    for t0, h in _substep_schedule(dt_s, n, transient, params):
        a1 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0, params, effects, np)
        a2 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0 + 0.5 * h, params, effects, np)
        a4 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0 + h, params, effects, np)
        dx_, dy_, dpsi, dvx, vy, r = _substep(psi, vx, vy, r, h, a1, a2, a4, params, effects,
                                              np, (np.cos(a2[0]), np.sin(a2[0])))
        x, y, psi, vx = x + dx_, y + dy_, psi + dpsi, vx + dvx
    steer, w = _actuators_at(steer0, w0, d_tgt, w_tgt, dt_s, params, effects, np)
    return np.stack([x, y, psi, vx, vy, r, w, steer], axis=-1)


def rc_dynamic_step_scalar(state: tuple, steer_u: float, throttle_u: float, dt_s: float,
                           params: VehicleParams, effects: Effects = NO_EFFECTS,
                           t_s: float = 0.0) -> tuple:
    """`rc_dynamic_step` for one vehicle with plain floats (the SITL's 200+ Hz physics).

    Same formulas (`_derivatives`, `_actuators_at`) evaluated with `math` instead of numpy.
    """
    if dt_s <= 0:
        return tuple(state)
    x, y, psi, vx, vy, r, w0, steer0 = (float(v) for v in state)
    d_tgt, w_tgt = actuator_targets(float(steer_u), float(throttle_u), params, effects, t_s, _S)
    n = _n_substeps(dt_s, vx, params.r_wheel * max(abs(w0), abs(w_tgt)), params, _S)
    for t0, h in _substep_schedule(dt_s, n, abs(steer0 - d_tgt) > _TRANSIENT_RAD, params):
        a1 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0, params, effects, _S)
        a2 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0 + 0.5 * h, params, effects, _S)
        a4 = _actuators_at(steer0, w0, d_tgt, w_tgt, t0 + h, params, effects, _S)
        dx_, dy_, dpsi, dvx, vy, r = _substep(psi, vx, vy, r, h, a1, a2, a4, params, effects,
                                              _S)
        x, y, psi, vx = x + dx_, y + dy_, psi + dpsi, vx + dvx
    steer, w = _actuators_at(steer0, w0, d_tgt, w_tgt, dt_s, params, effects, _S)
    return (x, y, psi, vx, vy, r, w, steer)


# --- latency (the `latency` effect needs the command history) ----------------------------------

def delayed_command(hist_t, hist_u, t_s: float, delay_s: float):
    """Command in effect at `t_s` when commands act `delay_s` late (zero-order hold).

    hist_t: (N,) increasing command times; hist_u: (N, ...) commands. Before the first command
    the first one is used.
    """
    hist_t = np.asarray(hist_t)
    i = int(np.searchsorted(hist_t, t_s - delay_s + 1e-12, side="right")) - 1
    return np.asarray(hist_u)[max(i, 0)]


def simulate_grid(x0, u, dt_s: float, params: VehicleParams, effects: Effects = NO_EFFECTS,
                  t0_s: float = 0.0, u_before=None, n_substeps: int | None = None,
                  command_transients: bool = False) -> np.ndarray:
    """Open-loop run on a regular grid: commands u[k] held over [t_k, t_k + dt).

    x0: (..., 8); u: (..., N, 2). Returns states (..., N + 1, 8) at t0 + k*dt. With `latency`
    the applied command over a step is the delayed one, split exactly at the switch instant;
    `u_before` (..., 2) is the command in effect before the grid starts (default u[..., 0, :]).
    A fixed `n_substeps` with `command_transients` (a steering transient substep exactly where
    the applied steering command changes) makes the result a smooth function of the
    parameters and start states (what a fit needs); the default adapts both to the state.
    """
    x = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    n = u.shape[-2]
    out = np.empty(u.shape[:-2] + (n + 1, 8))
    out[..., 0, :] = x
    delay = effects.delay_s
    first = u[..., 0, :] if u_before is None else np.asarray(u_before, dtype=float)
    m = int(math.floor(delay / dt_s + 1e-12))
    frac = delay / dt_s - m
    if frac < 1e-9:
        frac = 0.0

    def cmd(j):
        return first if j < 0 else u[..., j, :]

    def changed(j):
        if not command_transients:
            return None
        return bool(np.any(cmd(j)[..., 0] != cmd(j - 1)[..., 0])) if j >= 0 else False

    lag = effects.lag_s
    uf = [first[..., 1]]  # the lagged throttle (`drivetrain`), settled before the grid

    def step(x, uj, h, t, tr):
        if lag > 0:
            mean, uf[0] = lagged_throttle(uf[0], uj[..., 1], h, lag)
            uj = np.stack(np.broadcast_arrays(uj[..., 0], mean), axis=-1)
        return rc_dynamic_step(x, uj, h, params, effects, t, n_substeps, tr)

    for k in range(n):
        t = t0_s + k * dt_s
        if delay <= 0:
            x = step(x, u[..., k, :], dt_s, t, changed(k))
        elif frac == 0.0:
            x = step(x, cmd(k - m), dt_s, t, changed(k - m))
        else:
            x = step(x, cmd(k - m - 1), frac * dt_s, t, changed(k - m - 1))
            x = step(x, cmd(k - m), (1 - frac) * dt_s, t + frac * dt_s, changed(k - m))
        out[..., k + 1, :] = x
    return out


def simulate_log(t_s, u, params: VehicleParams, effects: Effects = NO_EFFECTS,
                 x0=None) -> np.ndarray:
    """Open-loop run on an irregular command log (zero-order hold between rows).

    t_s: (N,) non-decreasing stamps; u: (N, 2). Returns (N, 8) states at the rows' times, from
    `x0` (default rest at the origin, yaw 0) at t_s[0]. Command switches delayed by `latency`
    are integrated exactly (the step is split at each switch).
    """
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u, dtype=float)
    n = t.shape[0]
    x = np.zeros(8) if x0 is None else np.asarray(x0, dtype=float)
    out = np.empty((n, 8))
    if n == 0:
        return out
    out[0] = x
    d = effects.delay_s
    lag = effects.lag_s
    uf = float(u[0, 1])  # the lagged throttle (`drivetrain`), settled on the first command
    start = t[0]
    for i in range(1, n):
        ta, tb = t[i - 1], t[i]
        if not tb > ta:
            out[i] = x
            continue
        # applied command switches inside (ta, tb]: at t_j + d for rows j
        cuts = [ta]
        if d > 0:
            lo = np.searchsorted(t, ta - d, side="right")
            hi = np.searchsorted(t, tb - d, side="left")
            cuts += [float(tj + d) for tj in t[lo:hi] if ta < tj + d < tb]
        cuts.append(tb)
        for a, b in zip(cuts[:-1], cuts[1:]):
            ua = delayed_command(t, u, a, d) if d > 0 else u[i - 1]
            if lag > 0:
                mean, uf = lagged_throttle(uf, float(ua[1]), float(b - a), lag, _S)
                ua = np.array([ua[0], mean])
            x = rc_dynamic_step(x, ua, b - a, params, effects, a - start)
        out[i] = x
    return out


def pose_stream(t_s, pose, effects: Effects = NO_EFFECTS) -> np.ndarray:
    """Poses (N, 3) the stream stamps `t_s` with, from the true poses `pose` (N, 3) at `t_s`.

    `pose_time_offset`: the pose stamped t is the one at t - pose_lag_s (linear interpolation,
    yaw unwrapped; held at the ends of the run). It shifts the pose time axis only: the
    vehicle and its commands are untouched (unlike `latency`).
    """
    pose = np.asarray(pose, dtype=float)
    lag = effects.pose_lag_s
    if lag == 0:
        return pose.copy()
    t = np.asarray(t_s, dtype=float)
    q = t - lag
    yaw = np.unwrap(pose[:, 2])
    return np.stack([np.interp(q, t, pose[:, 0]), np.interp(q, t, pose[:, 1]),
                     np.interp(q, t, yaw)], axis=-1)


def observe_pose(state, effects: Effects = NO_EFFECTS) -> np.ndarray:
    """Pose ``[x, y, yaw]`` a mocap reports: the CoG, or the `marker_offset` body point."""
    state = np.asarray(state, dtype=float)
    x, y, psi = state[..., IX], state[..., IY], state[..., IPSI]
    if effects.forward_m or effects.left_m:
        c, s = np.cos(psi), np.sin(psi)
        x = x + effects.forward_m * c - effects.left_m * s
        y = y + effects.forward_m * s + effects.left_m * c
    return np.stack([x, y, psi], axis=-1)


# --- the filters' process models ---------------------------------------------------------------

def kinematic_bicycle_step(pose, v_mps, delta_rad, dt_s: float, wheelbase_m: float) -> np.ndarray:
    """Kinematic bicycle (thesis eq. 2.1), rear-axle reference, Euler-discretised as in the
    thesis's process model: ``x += v cos(psi) dt; y += v sin(psi) dt; psi += v tan(delta)/L dt``.

    pose: (..., 3) ``[x, y, yaw]``; v, delta broadcast against pose[..., 0].
    """
    pose = np.asarray(pose, dtype=float)
    psi = pose[..., 2]
    return np.stack([pose[..., 0] + v_mps * np.cos(psi) * dt_s,
                     pose[..., 1] + v_mps * np.sin(psi) * dt_s,
                     psi + v_mps * np.tan(delta_rad) / wheelbase_m * dt_s], axis=-1)


def kinematic_circle_radius(delta_rad: float, wheelbase_m: float) -> float:
    """Turning radius of the kinematic bicycle's rear axle, L / tan(delta) (m)."""
    return wheelbase_m / math.tan(delta_rad)
