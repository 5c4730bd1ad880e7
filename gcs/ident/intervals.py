"""Profile-likelihood confidence intervals of the free parameters of a `ShootingProblem`.

For parameter i the profile cost is the data cost minimised over every other unknown with
z_i held: the other parameters, including one the data cannot pin, move along the valley, so
an interval widens as far as that valley lets the cost stay low. Parameter priors are left
out of the profile (they regularise the point estimate, they are not data). The interval
holds the z_i whose profile cost rises by less than chi2_1(level) times the residual scale
(robust residual variance times the autocorrelation factor, as for the standard errors).

Each side starts at the Wald endpoint: a profile evaluation there (a few Levenberg-Marquardt
iterations from the linearised valley point) gives the cost rise delta, and the endpoint moves
by the quadratic rule d* = d sqrt(chi2 / delta) (at most `MAX_GROWTH` times d, never past the
bounds), up to `MAX_EVALS` evaluations, each warm-started from the previous profile point. A
side whose profile stays below the threshold up to the parameter's bound ends at the bound.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from .solvers import levenberg_marquardt

PROFILE_ITERS = 3
"""Levenberg-Marquardt iterations per profile point (from the linearised valley point)."""
MAX_GROWTH = 10.0
"""Largest factor by which one profile evaluation moves a side's endpoint."""
MAX_EVALS = 3
"""Profile evaluations per side at most (each moves the endpoint by the quadratic rule)."""
CRIT_TOL = 0.15
"""A side ends at a profile point whose cost rise is within this fraction of the threshold."""
PIN_PREC = 1e12
"""Prior precision that holds the profiled coordinate (removes it from the steps)."""


def profile_intervals(pb, th_hat, sd_z, cov_z, resid_scale: float, level: float = 0.95,
                      which=None, iters: int = PROFILE_ITERS, say=None) -> dict:
    """{index: (z_lo, z_hi, info)} for the parameter indices `which` (default all).

    th_hat: the fit; sd_z (G,), cov_z (G, G): its linearised standard errors and covariance in
    z; resid_scale: the residual variance factor (sigma^2 * acf) in scaled-residual units.
    """
    G = pb.G
    crit = float(chi2.ppf(level, 1))
    scale = resid_scale / pb.fs ** 2      # cost units per unit of chi2
    prec0, mean0 = pb.prec.copy(), pb.prior_mean.copy()
    prec_data = prec0.copy()
    prec_data[:G] = 0.0
    out = {}
    try:
        pb.prec = prec_data
        c_ref = pb.total_cost(th_hat, pb.eval(th_hat)[0])
        for i in (range(G) if which is None else which):
            zi = float(th_hat[i])
            lo_b, hi_b = pb.lb[i], pb.ub[i]
            sd = float(sd_z[i])
            ends, info = [], {}
            for s, bound in ((-1.0, lo_b), (1.0, hi_b)):
                room = abs(bound - zi) if np.isfinite(bound) else math.inf
                d = 1.96 * sd if np.isfinite(sd) and sd > 0 else room
                d = min(d, room)
                if not np.isfinite(d) or d <= 1e-12:
                    ends.append(zi + s * (0.0 if not np.isfinite(d) else d))
                    continue
                th_prev, z_prev = th_hat, zi
                end = zi + s * d
                for k in range(MAX_EVALS):
                    target = zi + s * d
                    th0 = th_prev.copy()
                    if np.isfinite(cov_z[i, i]) and cov_z[i, i] > 0:
                        th0[:G] += cov_z[:, i] / cov_z[i, i] * (target - z_prev)
                    th0[i] = target
                    th0 = np.clip(th0, pb.lb, pb.ub)
                    prec = prec_data.copy()
                    prec[i] = PIN_PREC
                    pm = mean0.copy()
                    pm[i] = target
                    pb.prec, pb.prior_mean = prec, pm
                    th_p, r_p, _, _ = levenberg_marquardt(pb, th0, iters=iters, freeze=False)
                    pb.prec, pb.prior_mean = prec_data, mean0
                    delta = (pb.total_cost(th_p, r_p) - c_ref) / scale
                    info[("lo" if s < 0 else "hi") + f"_{k}"] = [float(target), float(delta)]
                    th_prev, z_prev = th_p, target
                    if delta < crit and d >= room:
                        end = zi + s * room            # flat up to the bound
                        break
                    grow = MAX_GROWTH if delta <= crit / MAX_GROWTH ** 2 else math.sqrt(crit / delta)
                    end = zi + s * min(d * grow, room)
                    if abs(delta - crit) <= CRIT_TOL * crit:
                        end = target
                        break
                    d = min(d * grow, room)
                ends.append(end)
            if say is not None:
                say(f"  [{len(out) + 1}/{G if which is None else len(which)}] profile of "
                    f"{pb.trs[i].name}: {info}")
            out[i] = (min(ends), max(ends), info)
    finally:
        pb.prec, pb.prior_mean = prec0, mean0
    return out
