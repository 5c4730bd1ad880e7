"""Process models of the filters, on components (see `filters._math`).

`predict(x, p, u0, u1, dt, params, xp)` returns the predicted mean ``f(x, u)`` (3 comps) and the
propagated covariance ``F P F^T`` (6 comps, without Q). State ``[X, Y, psi]`` (m, m, rad).

- ``kinematic``: thesis eq. 2.1, Euler-discretised exactly as
  `rover_model.dynamics.kinematic_bicycle_step`; u = ``[delta_rad, v_mps]`` (steering first, the
  order of the controllers' command and of ``[steer_pwm, throttle_pwm]``).
- ``rc_kinematic``: thesis eq. 3.9, the same bicycle with v = k_v*throttle_pwm + v0 and
  delta = k_delta*steer_pwm + delta0 (eq. 3.6/3.7); u = ``[steer_pwm, throttle_pwm]``.
- ``linear``: x <- F x with a dense F (tests against the textbook KF).

Jacobian of the bicycle: F = I except F[0,2] = -v dt sin(psi), F[1,2] = v dt cos(psi); the
covariance is propagated in closed form for that structure.
"""
from __future__ import annotations


def predict(x, p, u0, u1, dt, params, xp):
    if params.model == "linear":
        return _predict_linear(x, p, params.F)
    if params.model == "rc_kinematic":
        delta = params.k_delta * u0 + params.delta0
        v = params.k_v * u1 + params.v0
        if params.throttle_trim is not None and params.throttle_lin_lo is not None:
            v = _ramp_to_trim(u1, v, params, xp)
    else:
        delta, v = u0, u1
    x0, x1, x2 = x
    a = v * dt
    c, s = xp.cos(x2), xp.sin(x2)
    xm = (x0 + a * c, x1 + a * s, x2 + a * xp.tan(delta) / params.wheelbase_m)
    f02 = -a * s
    f12 = a * c
    p00, p01, p02, p11, p12, p22 = p
    t02 = f02 * p22
    t12 = f12 * p22
    pf = (p00 + 2.0 * f02 * p02 + f02 * t02,
          p01 + f02 * p12 + f12 * p02 + f02 * t12,
          p02 + t02,
          p11 + 2.0 * f12 * p12 + f12 * t12,
          p12 + t12,
          p22)
    return xm, pf


def _ramp_to_trim(u1, v_lin, params, xp):
    """Eq. 3.6 inside its fitted range; a straight ramp to 0 at trim below it (mirrored)."""
    trim, lo = params.throttle_trim, params.throttle_lin_lo
    v_lo = params.k_v * lo + params.v0
    ramp = v_lo * (u1 - trim) / (lo - trim)
    mirror = -(params.k_v * (2.0 * trim - u1) + params.v0)
    return xp.where(u1 >= lo, v_lin, xp.where(u1 <= 2.0 * trim - lo, mirror, ramp))


def _predict_linear(x, p, f):
    f00, f01, f02, f10, f11, f12, f20, f21, f22 = f
    x0, x1, x2 = x
    xm = (f00 * x0 + f01 * x1 + f02 * x2, f10 * x0 + f11 * x1 + f12 * x2,
          f20 * x0 + f21 * x1 + f22 * x2)
    p00, p01, p02, p11, p12, p22 = p
    # T = F P (rows of F times the symmetric P)
    t00 = f00 * p00 + f01 * p01 + f02 * p02
    t01 = f00 * p01 + f01 * p11 + f02 * p12
    t02 = f00 * p02 + f01 * p12 + f02 * p22
    t10 = f10 * p00 + f11 * p01 + f12 * p02
    t11 = f10 * p01 + f11 * p11 + f12 * p12
    t12 = f10 * p02 + f11 * p12 + f12 * p22
    t20 = f20 * p00 + f21 * p01 + f22 * p02
    t21 = f20 * p01 + f21 * p11 + f22 * p12
    t22 = f20 * p02 + f21 * p12 + f22 * p22
    pf = (t00 * f00 + t01 * f01 + t02 * f02,
          t00 * f10 + t01 * f11 + t02 * f12,
          t00 * f20 + t01 * f21 + t02 * f22,
          t10 * f10 + t11 * f11 + t12 * f12,
          t10 * f20 + t11 * f21 + t12 * f22,
          t20 * f20 + t21 * f21 + t22 * f22)
    return xm, pf
