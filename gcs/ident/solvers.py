"""Solver functions on a `shooting.ShootingProblem`.

- `fit_starts`: damped Gauss-Newton over the segment start unknowns with the parameters held
  (IRLS weights for the robust loss), accepted segment by segment;
- `levenberg_marquardt`: parameters and start unknowns jointly, sparse exact steps, batched
  damping trials, geodesic acceleration;
- `trust_region_reflective`: scipy's `least_squares(method="trf")` on the same problem.

`solve` is the default: Levenberg-Marquardt then a short TRF polish. Evidence for the
choice: the seven Table 4.1 parameters from the thesis guesses, `max_nfev=60`. On clean 90 s,
100 Hz logs of the independent simulator (`tests/indep_sim.py` `make_log({}, seed)`,
parameters drawn 10 % around nominal) LM ended at a clearly lower cost (seed 101: 1405
against 1806 for TRF alone; seed 102: 1286 against 1639) and lower fit residuals (3.35 vs
4.29 mm, 2.75 vs 3.46 mm): TRF stops at its evaluation limit inside the curved C_sigma/mu
valley. On 30 s synthetic logs of our own model (`gcs.sysid.synthetic.make_log`, 3 cm
noise) both reach the same cost (seed 31: 219.20 and 219.16; seed 32: 198.76 and 198.76). So LM is the default, and TRF the
polish and the alternative (`method="trf"`).
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg

from .losses import get_loss

LM_BATCH_TRIALS = 2
"""Levenberg-Marquardt damping trials (lambda, 10 lambda, ...) whose residuals come from one
batched run."""
GEODESIC_ALPHA = 0.75
"""Levenberg-Marquardt steps get the geodesic-acceleration correction where
2 |a| <= GEODESIC_ALPHA |v| in the Marquardt-scaled norm (Transtrum & Sethna's rule)."""
FREEZE_REL = 1e-3
"""The substep schedule is frozen once an iteration gains less than this fraction of the
cost: the schedule follows the parameters (C_alpha sets the stiffness), and a count that
flips between iterations makes the cost jump by more than the last iterations gain."""
DENSE_MAX = 1_500_000
"""Largest dense Jacobian (entries) solved with exact trust-region steps; LSMR beyond."""

Say = Optional[Callable[[str], None]]


class Timed(str):
    """A progress line the shell stamps with its own elapsed time (", 12.3 s"): the solvers
    read no clock, and a plain `print` callback still shows the line."""


def _say(say: Say, msg: str) -> None:
    if say is not None:
        say(msg)


def fit_starts(pb, z, st, iters: int = 8, tol: float = 1e-7):
    """Segment start unknowns for fixed parameters z: damped Gauss-Newton (IRLS weights),
    accepted segment by segment (the segments are independent). Returns (st, residual)."""
    G = pb.G
    th = np.concatenate([z, st])
    r, J = pb.eval(th, with_globals=False)
    Js = J[:, G:].tocsr()
    c = pb.seg_cost(r, th[G:])
    lam = np.full(pb.S, 1e-4)
    col_seg, row_seg = pb.col_seg, pb.row_seg
    for _ in range(iters):
        wv_ = pb.weights(r)
        A = (Js.T @ scipy.sparse.diags(wv_) @ Js).tocsc() + scipy.sparse.diags(pb.start_prec)
        g = Js.T @ (wv_ * r) + pb.start_prec * (th[G:] - pb.start_prior)
        dg = A.diagonal()
        A2 = A + scipy.sparse.diags(lam[col_seg] * (dg + 1e-9) + 1e-12)
        step = -scipy.sparse.linalg.spsolve(A2.tocsc(), g)
        th_new = th.copy()
        th_new[G:] += step
        # the trial's residuals and state Jacobian from one batched run; the segments are
        # independent, so the rows of accepted segments come from the trial
        r_new, J_new = pb.eval(th_new, with_globals=False)
        c_new = pb.seg_cost(r_new, th_new[G:])
        acc = c_new < c
        th[G:] = np.where(acc[col_seg], th_new[G:], th[G:])
        r = np.where(acc[row_seg], r_new, r)
        ra = acc[row_seg].astype(float)
        Js = (scipy.sparse.diags(ra) @ J_new[:, G:].tocsr()
              + scipy.sparse.diags(1.0 - ra) @ Js).tocsr()
        gain = np.sum(np.where(acc, c - c_new, 0.0))
        c = np.where(acc, c_new, c)
        lam = np.where(acc, np.maximum(lam / 5, 1e-7), lam * 10)
        if gain < tol * max(np.sum(c), 1e-12):
            break
    return th[G:], r


def _geodesic(pb, th, r, J, w_, lus, vels, cand, sd, lb, ub):
    """Geodesic acceleration (Transtrum & Sethna 2012): second-order correction of each LM
    step along the curved valleys of the cost, from one residual run per step at a tenth of
    it (batched). Kept where the correction is small against the step."""
    hh = 0.1
    probe = [np.clip(th + hh * v, lb, ub) for v in vels]
    rp = pb.resid_many(probe)
    out = []
    Jd = J.tocsr()
    for v, lu, c0, r_h in zip(vels, lus, cand, rp):
        rvv = (2.0 / hh) * ((r_h - r) / hh - Jd @ v)
        a = -lu.solve(Jd.T @ (w_ * rvv))
        if np.all(np.isfinite(a)) and \
                2.0 * np.linalg.norm(sd * a) <= GEODESIC_ALPHA * np.linalg.norm(sd * v):
            out.append(np.clip(th + v + 0.5 * a, lb, ub))
        else:
            out.append(c0)
    return out


def levenberg_marquardt(pb, th, lb=None, ub=None, iters: int = 200, tol: float = 1e-6,
                        say: Say = None, freeze: bool = True):
    """Levenberg-Marquardt on parameters and start unknowns jointly with IRLS weights for
    the robust loss; the normal equations are sparse (arrow-shaped: dense in the parameters,
    block-diagonal in the segment starts), so each step is an exact solve. With `freeze`, the
    substep schedule is fixed once an iteration gains less than `FREEZE_REL`.

    Returns (th, scaled residual, message, converged).
    """
    lb = pb.lb if lb is None else lb
    ub = pb.ub if ub is None else ub
    G, nv = pb.G, pb.nv
    r, J = pb.eval(th, with_globals=True)
    c = pb.total_cost(th, r)
    lam = 1e-3
    for it in range(iters):
        J = J.tocsc()
        w_ = pb.weights(r)
        A = (J.T @ scipy.sparse.diags(w_) @ J).tocsc() + scipy.sparse.diags(pb.prec)
        b = J.T @ (w_ * r) + pb.prec * (th - pb.prior_mean)
        dg = A.diagonal()
        improved = False
        tried = 0
        while tried < 6 and not improved:
            # the next damping values in one batched run (each trial's residuals and, used if
            # it is accepted, its Jacobian); the first that decreases the cost wins, as when
            # they are tried one after the other
            k_try = min(LM_BATCH_TRIALS if G == nv else 1, 6 - tried)
            cand, lus, vels = [], [], []
            for q in range(k_try):
                lam_q = lam * 10.0 ** q
                A2 = (A + scipy.sparse.diags(lam_q * (dg + 1e-9) + 1e-12)).tocsc()
                lu = scipy.sparse.linalg.splu(A2)
                step = -lu.solve(b)
                lus.append(lu)
                vels.append(step)
                cand.append(np.clip(th + step, lb, ub))
            if G == nv:
                cand = _geodesic(pb, th, r, J, w_, lus, vels, cand, np.sqrt(dg), lb, ub)
            if len(cand) > 1:
                # the trials' residuals first, then the Jacobian of the accepted one only,
                # both on the substep schedule of one run of all the trials' Jacobians: the
                # numbers that run gives, without the other trials' Jacobian simulations
                n_sub = pb.eval_substeps(cand, with_globals=True)
                rs = pb.resid_many(cand, n_sub)
            else:
                n_sub, rs = None, [None]
            for th_q, r_q in zip(cand, rs):
                tried += 1
                if r_q is None:
                    r_q, J_q = pb.eval_many([th_q], True, n_sub)[0]
                c_q = pb.total_cost(th_q, r_q)
                if np.isfinite(c_q) and c_q < c:
                    if len(cand) > 1:
                        r_q, J_q = pb.eval_many([th_q], True, n_sub)[0]
                    th_new, r_new, J_new, c_new = th_q, r_q, J_q, c_q
                    improved = True
                    break
                lam *= 10
        if not improved:
            return th, r, f"no further decrease after {it} iterations", True
        rel = (c - c_new) / max(c, 1e-12)
        th, r, c, J = th_new, r_new, c_new, J_new
        lam = max(lam / 5, 1e-8)
        _say(say, Timed(f"  [{it + 1}/{iters}] cost {c:.6g} (-{100 * rel:.3g} %)"))
        if freeze and pb.sg.n_frozen is None and rel < FREEZE_REL:
            pb.freeze_substeps(th)
            r, J = pb.eval(th, with_globals=True)
            c = pb.total_cost(th, r)
            nf = pb.sg.n_frozen
            _say(say, f"  RK4 substeps per step frozen at {int(nf.min())}-{int(nf.max())} per segment "
                      f"(by its slowest speed); cost {c:.6g}")
            continue
        if rel < tol:
            return th, r, f"relative cost decrease {rel:.2g} < {tol:g}", True
    return th, r, "iteration limit", False


def trust_region_reflective(pb, th, max_nfev: int, lb=None, ub=None):
    """scipy's bounded trust-region-reflective solver with the robust loss on the same
    residuals, the prior appended as extra rows. Exact trust-region subproblems (SVD) while
    the dense Jacobian is small (far fewer iterations than inexact LSMR steps).

    Returns an OptimizeResult with x, fun (the data residuals), cost (robust, prior
    excluded), success, message."""
    lb = pb.lb if lb is None else lb
    ub = pb.ub if ub is None else ub
    sq_prec = np.sqrt(pb.prec)
    n_data = 3 * pb.M

    def fun(t):
        # least_squares asks for the Jacobian at accepted points only after their residuals:
        # one batched run gives both (`jac` returns the cached one)
        c = pb.cached(t)
        r = c[3] if c is not None else pb.eval(t, with_globals=True)[0]
        return np.concatenate([r, (t - pb.prior_mean) * sq_prec])

    def jac(t):
        J = pb.jac(t, with_globals=True)
        return scipy.sparse.vstack([J, scipy.sparse.diags(sq_prec)]).tocsr()

    dense = (n_data + pb.n_st) * (pb.G + pb.n_st) <= DENSE_MAX
    r0 = scipy.optimize.least_squares(
        fun, th, jac=(lambda t: jac(t).toarray()) if dense else jac, bounds=(lb, ub),
        method="trf", loss=pb.loss.name, f_scale=pb.fs, x_scale="jac", max_nfev=max_nfev,
        tr_solver="exact" if dense else "lsmr", xtol=1e-8, ftol=1e-8, gtol=1e-8)
    r = r0.fun[:n_data]
    return scipy.optimize.OptimizeResult(x=r0.x, fun=r, cost=0.5 * float(np.sum(pb.rho(r))),
                                         success=bool(r0.success), message=str(r0.message))


def solve(pb, th, method: str = "lm", max_nfev: int = 200, polish: int = 3, say: Say = None):
    """The joint solve from th: "lm" (default, see the module docstring) is
    `levenberg_marquardt` followed by `polish` TRF evaluations (kept when not worse); "trf" is
    `trust_region_reflective` alone with `max_nfev` evaluations."""
    if method == "trf":
        res = trust_region_reflective(pb, th, max_nfev)
        res.message = "TRF: " + res.message
        return res
    if method != "lm":
        raise ValueError(f"unknown method '{method}' (lm or trf)")
    th, r, msg, ok = levenberg_marquardt(pb, th, iters=max_nfev, say=say)
    out = scipy.optimize.OptimizeResult(x=th, fun=r, cost=0.5 * float(np.sum(pb.rho(r))),
                                        success=ok, message="LM: " + msg)
    if polish > 0:
        # the bounded trust-region-reflective solver confirms (and polishes) the optimum
        pol = trust_region_reflective(pb, th, polish)
        if pol.cost <= out.cost * (1 + 1e-9):
            pol.message = out.message + "; TRF polish: " + pol.message
            out = pol
    return out


def least_squares_trf(fun, jac, z0, lo, hi, max_nfev: int, loss: str = "linear",
                      x_scale=1.0, f_scale: float = 1.0):
    """scipy's TRF on a dense problem given as callables (fun(z) -> r, jac(z) -> J), the
    solver of the diagnosis's window fits; `loss` is a `gcs.ident.losses` name."""
    get_loss(loss)
    return scipy.optimize.least_squares(fun, z0, jac=jac, bounds=(lo, hi), method="trf",
                                        max_nfev=max_nfev, x_scale=x_scale, loss=loss,
                                        f_scale=f_scale)
