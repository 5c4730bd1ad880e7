"""Censored one-step predictive log-likelihood of the measurements: a tuning score without truth.

Before the filter sees y_k, its belief predicts y_k ~ N(f(x_{k-1}, u_k), S_k) with
S_k = F P F^T + g Q + R (H = I; Q and R the filter's current values, estimated ones for the
adaptive filters; g = dt / q_dt_ref_s). The score of a frame is
``-0.5 * (min(d2, cap) + ln det(2 pi S_k))`` with d2 the squared Mahalanobis distance of the
innovation (yaw wrapped): the cap (chi-square(3) 99.9 %) bounds what one outlier or the first
frame after a packet loss can cost, so the score rewards a filter whose predictions are sharp
and calibrated on the frames that are not outliers. Each y_k is scored before it is used, so
the score is held out frame by frame (prequential), and parameter sets are compared on the
same frames.
"""
from __future__ import annotations

import math

import numpy as np

from filters import registry
from filters.models import predict

CAP_D2 = 16.27
"""chi-square(3) 99.9 % quantile: the largest squared Mahalanobis distance a frame is charged."""


def _sym6(P: np.ndarray):
    return (P[:, 0, 0], P[:, 0, 1], P[:, 0, 2], P[:, 1, 1], P[:, 1, 2], P[:, 2, 2])


def predictive_loglik(name: str, params, x0: np.ndarray, y: np.ndarray, u: np.ndarray,
                      dt_s, p0: float = 1e-3, cap_d2: float = CAP_D2) -> np.ndarray:
    """Mean censored predictive log-likelihood per delivered frame, per trial (B,).

    x0 (B,3) the initial pose; y (B,N,3) measurements (NaN rows: nothing delivered); u (B,N,2)
    the filter input; dt_s a float or (N,) step lengths (s).
    """
    sp = registry.get(name)
    bel = sp.init(np.asarray(x0, float), p0, params)
    B, N = y.shape[:2]
    dts = np.broadcast_to(np.asarray(dt_s, float), (N,))
    total = np.zeros(B)
    count = np.zeros(B)
    q_par = np.broadcast_to(params.q_matrix(), (B, 3, 3))
    r_par = np.broadcast_to(params.r_matrix(), (B, 3, 3))
    log2pi3 = 3.0 * math.log(2.0 * math.pi)
    for k in range(N):
        dt = float(dts[k])
        xb = np.asarray(bel.x)
        xs = (xb[:, 0], xb[:, 1], xb[:, 2])
        xm, pf = predict(xs, _sym6(np.asarray(bel.P)), u[:, k, 0], u[:, k, 1], dt, params, np)
        g = dt / params.q_dt_ref_s if params.q_dt_ref_s else 1.0
        Q = q_par if bel.Q is None else np.asarray(bel.Q)
        R = r_par if bel.R is None else np.asarray(bel.R)
        p00, p01, p02, p11, p12, p22 = pf
        Pf = np.stack([np.stack([p00, p01, p02], -1), np.stack([p01, p11, p12], -1),
                       np.stack([p02, p12, p22], -1)], -2)
        S = Pf + g * Q + R
        e = y[:, k] - np.stack(xm, -1)
        e[:, 2] = (e[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        ok = np.all(np.isfinite(e), axis=1)
        if ok.any():
            sign, logdet = np.linalg.slogdet(S[ok])
            d2 = np.einsum("bi,bi->b", e[ok], np.linalg.solve(S[ok], e[ok][..., None])[..., 0])
            d2 = np.where(np.isfinite(d2) & (sign > 0), d2, np.inf)
            ll = -0.5 * (np.minimum(d2, cap_d2) + logdet + log2pi3)
            ll = np.where(sign > 0, ll, -np.inf)
            total[ok] += ll
            count[ok] += 1
        bel, _ = sp.step(bel, y[:, k], u[:, k], dt, params)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)
