"""Log-side primitives of the preparation (`prepare`) and the predictor (`predict`).

Outlier-proof yaw unwrapping (angles are wrapped by `rover_common.angles.wrap_pi`), the
robust (MAD) standard deviation, the throttle effects on commands (dead band, battery sag)
and the closed-form actuator responses (first-order lag over a zero-order-held target split at a delay switch, and the
slew-limited lag).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

MAD_TO_STD = 1.4826
"""Standard deviation of a Gaussian per unit median absolute deviation."""
UNWRAP_REF_LEN = 5
"""Yaw is unwrapped against the median of this many previous samples (`robust_unwrap`)."""
OUTLIER_SIGMA = 6.0
"""A pose sample further than this many robust standard deviations from its local smoother
is an outlier (`prepare` states its smoother and floors)."""


def robust_unwrap(yaw: np.ndarray, ref_len: int = UNWRAP_REF_LEN) -> np.ndarray:
    """Unwrap yaw against the median of the last `ref_len` unwrapped samples.

    Plain `np.unwrap` shifts everything after one wild sample by 2 pi; a median reference
    does not follow a single outlier.
    """
    yaw = np.asarray(yaw, float)
    if yaw.size == 0:
        return np.empty_like(yaw)
    # plain floats: numpy's per-call cost dominates on a five-sample median
    y = yaw.tolist()
    out = [y[0]]
    two_pi = 2 * np.pi
    for i in range(1, len(y)):
        lo = max(0, i - ref_len)
        if i - lo > 1:
            ref = _median(out[lo:i])
        else:
            ref = out[i - 1]
        out.append(y[i] + two_pi * float(np.round((ref - y[i]) / two_pi)))
    return np.array(out, dtype=float).reshape(yaw.shape)


def _median(v: list) -> float:
    """`np.median` of a short list of floats (NaN if any is NaN)."""
    w = sorted(v)
    if any(x != x for x in w):
        return math.nan
    k = len(w) // 2
    return w[k] if len(w) % 2 else (w[k - 1] + w[k]) / 2


def mad_std(r: np.ndarray, axis: int = 0) -> np.ndarray:
    """Robust std (MAD times `MAD_TO_STD`) along `axis`, NaNs ignored."""
    r = np.asarray(r, float)
    med = np.nanmedian(r, axis=axis, keepdims=True)
    return MAD_TO_STD * np.nanmedian(np.abs(r - med), axis=axis)


def throttle_effective(e, deadband=None, sag_per_s=None, t_s=None):
    """Throttle command offset from trim after the dead band and battery sag effects
    (contracts section 3): the dead band removes `deadband` around trim, the sag scales the
    rest by max(1 - rate t, 0). None leaves an effect out."""
    if deadband is not None:
        e = np.sign(e) * np.maximum(np.abs(e) - deadband, 0.0)
    if sag_per_s is not None:
        e = e * np.maximum(1.0 - sag_per_s * t_s, 0.0)
    return e


def first_order_zoh(target, target_prev, tau: float, h1: float, h2: float, y0: float,
                    gain: float = 1.0) -> np.ndarray:
    """Exact response of y' = (gain * target_k - y) / tau on a grid of steps h1 + h2.

    Over step k the input is `target_prev[k]` for h1 s (the command before a delayed
    switch), then `target[k]` for h2 s. Returns y at the N + 1 grid times from y(0) = y0.
    """
    a1 = math.exp(-h1 / tau)
    a2 = math.exp(-h2 / tau)
    b = gain * (a2 * (1 - a1) * target_prev + (1 - a2) * target)
    out = np.empty(np.shape(target)[0] + 1)
    out[0] = y0
    if out.size > 1:
        out[1:], _ = lfilter([1.0], [1.0, -a1 * a2], b, zi=[a1 * a2 * y0])
    return out


def slew(y0, target, tau, rate, h):
    """Exact solution of y' = clip((target - y) / tau, -rate, rate) after h s (elementwise)."""
    e0 = y0 - target
    a = np.abs(e0)
    tau = np.maximum(tau, 1e-9)
    band = rate * tau
    t1 = (a - band) / rate          # time on the slew ramp (<= 0 when never saturated)
    ramp = y0 - np.sign(e0) * rate * h
    lim = target + np.sign(e0) * np.minimum(a, band) * np.exp(
        -np.maximum(h - np.maximum(t1, 0.0), 0.0) / tau)
    return np.where(h < t1, ramp, lim)


def _slew1(y0: float, target: float, tau: float, rate: float, h: float) -> float:
    """`slew` for plain floats (the history's recursion runs on scalars)."""
    tau = max(tau, 1e-9)
    e0 = y0 - target
    a = abs(e0)
    band = rate * tau
    t1 = (a - band) / rate
    if h < t1:
        return y0 - math.copysign(rate * h, e0)
    return target + math.copysign(min(a, band), e0) * math.exp(-max(h - max(t1, 0.0), 0.0) / tau)


def slew_history(d_t: np.ndarray, tau: float, rate: float, h1: float, h2: float) -> np.ndarray:
    """(N,) slew-limited lag at the grid times from y(0) = d_t[0]: over step k the target is
    d_t[k - 1] for h1 s (the command before a delayed switch), then d_t[k] for h2 s. Scalar
    arithmetic: the recursion cannot be vectorised over time, and numpy's per-call cost
    dominates on scalars. The compiled kernel runs the same operations on many rows at once
    (`rover_model.dynamics.slew_histories`, which `predict.actuator_history` uses); this is
    its reference and the path without numba."""
    d = np.asarray(d_t, float).tolist()
    out = [d[0]]
    y = d[0]
    # `_slew1` inlined (the same operations in the same order), its constants hoisted
    tau = max(tau, 1e-9)
    band = rate * tau
    rh1, rh2 = rate * h1, rate * h2
    exp, copysign = math.exp, math.copysign
    for k in range(len(d) - 1):
        if h1 > 0:
            tg = d[k - 1] if k > 0 else d[0]
            e0 = y - tg
            a = abs(e0)
            t1 = (a - band) / rate
            if h1 < t1:
                y = y - copysign(rh1, e0)
            else:
                y = tg + copysign(min(a, band), e0) * exp(-max(h1 - max(t1, 0.0), 0.0) / tau)
        tg = d[k]
        e0 = y - tg
        a = abs(e0)
        t1 = (a - band) / rate
        if h2 < t1:
            y = y - copysign(rh2, e0)
        else:
            y = tg + copysign(min(a, band), e0) * exp(-max(h2 - max(t1, 0.0), 0.0) / tau)
        out.append(y)
    return np.array(out)
