"""The thesis's filters and WoLF, on components (H = I: the mocap observes [X, Y, psi]).

All residuals wrap their yaw component to (-pi, pi]. The prediction (mean f(mu_{t-1}) and
F Sigma F^T) runs once per step; Q enters as ``P^- = F Sigma F^T + Q``.

Resolutions of the thesis pseudo-code (each pinned by a test in tests/test_filters_thesis.py):

(a) z = 1 is the nominal observation (eq. 2.48/3.17). Alg. 2 lines 18-20 and Alg. 3 lines 19-21
    swap the labels (Alg. 3 even takes q(z=1) as E[z] after putting the Gaussian term on z = 0).
    As in Wang et al. 2018 we put the Gaussian likelihood term on the z = 1 branch. From eq. 3.20,
    ln p(y | x, z) = z ln N(y; h(x), R), so that term is E[ln N] = -0.5 ln|2 pi R| - 0.5 tr(B R^-1):
    ln q(z=1) = -0.5 ln|2 pi R| - 0.5 tr(B R^-1) + E[ln pi], ln q(z=0) = E[ln(1-pi)],
    E[z] = q(z=1) / (q(z=0) + q(z=1)) = sigmoid(-0.5 ln|2 pi R| - 0.5 tr(B R^-1) + psi(alpha)
    - psi(beta)). The normaliser depends on z and cannot be dropped as eq. 3.36 does: without
    it a nominal frame (tr(B R^-1) ~ 3) gets E[z] < 0.5 unless psi(alpha0) - psi(beta0) > 1.5,
    so with Table 5.3's Gaussian-cell prior (9.17, 5.89) EKF-B would reject every frame, while
    Table 5.4 reports EKF-B = EKF there. With R = 1e-3 I it is +7.6 (R in m^2, m^2, rad^2):
    frames are flagged when tr(B R^-1) exceeds about 15 + 2 (psi(alpha) - psi(beta)), a
    chi-square-like gate. `params.gauss_norm = False` gives eq. 3.36 literally.
    alpha = alpha0 + E[z], beta = beta0 + 1 - E[z] (eq. 2.52/2.53); the first iteration uses
    the prior Beta(alpha0, beta0) (Alg. 2 lines 7-8). alpha0, beta0 are floored at 1e-3
    (`params.PARAM_FLOOR`; the tables' beta0 = 0.0 is not a Beta prior).
(b) Eq. 3.15 writes Lambda_t = B_t + nu0 Lambda_0, Alg. 3 line 41 (and eq. 2.45 for R)
    (B_t + nu0 Lambda_0) / (nu0 + 1). We use the normalised posterior mean (line 41) for the Q
    used in the prediction; the unnormalised scale matrix would grow Q by a factor nu0 + 1.
(c) E[B_t] = E[(y - h(x))(y - h(x))^T] under q(x) = N(mu_t, Sigma_t) is
    eps eps^T + H Sigma_t H^T (H = I): the covariance term is included everywhere B appears.
(d) Alg. 3 (and 4) put the prediction inside the VB loop; it depends on the loop only through
    Lambda_t, so f(mu_{t-1}) and F Sigma F^T are computed once per step and only
    P^- = F Sigma F^T + Lambda_t is refreshed in each iteration.
(e) The outlier threshold on E[z] is not given: `params.threshold`, default 0.5; E[z] <=
    threshold is an outlier (Alg. 2/3 line 25/26: keep the prediction).
(g) Alg. 2 line 9 / Alg. 3 line 7 initialise E[z] = 1 (pi_t <- 1) but the next lines set q(x) to
    the prediction, which is the posterior for E[z] = 0 (the observation ignored); the two
    starting points contradict each other. We start q(x) from the posterior for E[z] = 1 (the
    inlier KF update, as Wang et al.'s iteration does) and then run the loop as written (z and
    pi at the current q(x), then the thresholded state update). Starting from the prediction
    charges P^- twice (eps at the prior mean plus tr(P^- R^-1)), so with a large Q every frame
    looks like an outlier and the filter runs open loop.
(f) Alg. 4 line 13 takes the residual at mu_{t|t-1}; we take it at the current iterate mu_t (equal
    to mu_{t|t-1} in the first iteration), as Alg. 1 line 12, so the R update iterates as in
    Agamennoni et al.; the Q part is Alg. 3 lines 37-41.
The IW and Beta statistics restart from their priors every step (eq. 3.14: Q_t is drawn from
the same W^-1 each step); the last estimates are kept in the belief for reporting only.
"""
from __future__ import annotations

from . import _math as M
from .core import Algorithm


def _scaled(c, g):
    if g == 1.0:
        return c
    return tuple(v * g for v in c)


def _resid(y, mu):
    return (y[0] - mu[0], y[1] - mu[1], M.wrap(y[2] - mu[2]))


def _kf_r(xm, pm, e, params, r=None, xp=M.FLOAT):
    """KF update with the nominal R (or a multiple of it): the diagonal fast path if R is."""
    r = params._r6 if r is None else r
    if params._r_diag:
        return M.kf_update_diag(xm, pm, e, r)
    return M.kf_update(xm, pm, e, r, xp)


def _no_stats(b, params):
    return {}


# --- EKF (thesis 2.3.3) ------------------------------------------------------------------------

def _ekf_update(xm, pf, y, st, params, g, dt, xp):
    q = _scaled(params._q6, g)
    pm = M.sym_add(pf, q)
    x, p, _ = _kf_r(xm, pm, _resid(y, xm), params, xp=xp)
    return x, p, st, 1.0, params._qnorm * g


def _fixed_q_coast(xm, pf, st, params, g, dt, xp):
    return M.sym_add(pf, _scaled(params._q6, g)), st, params._qnorm * g


EKF = Algorithm(_ekf_update, _fixed_q_coast, _no_stats)


# --- WoLF (Duran-Martin et al. 2024), IMQ weight on the S-whitened residual --------------------

def _wolf_update(xm, pf, y, st, params, g, dt, xp):
    """w^2 = c^2 / (c^2 + e^T S^-1 e), S = P^- + R; then the KF update with R / w^2."""
    pm = M.sym_add(pf, _scaled(params._q6, g))
    e = _resid(y, xm)
    si, _ = M.sym_inv(M.sym_add(pm, params._r6))
    c2 = params.imq_c * params.imq_c
    q = M.quad(si, *e)
    w2 = c2 / (c2 + q)
    # 1 / w^2 written without the division by w^2: a residual so large that w^2 underflows to 0
    # gives R / w^2 = inf (the observation ignored) instead of a ZeroDivisionError
    inv = (c2 + q) / c2
    r = tuple(v * inv for v in params._r6)
    x, p, _ = _kf_r(xm, pm, e, params, r, xp)
    return x, p, st, w2, params._qnorm * g


WOLF = Algorithm(_wolf_update, _fixed_q_coast, _no_stats)


# --- EKF-IW (Alg. 1, Agamennoni et al. 2012) ---------------------------------------------------

def _iw_weight(params, lam, xp):
    r = params._r6
    w = (r[0] + r[3] + r[5]) / (lam[0] + lam[3] + lam[5])
    return xp.minimum(w, 1.0)


def _ekf_iw_update(xm, pf, y, st, params, g, dt, xp):
    """Iterate: B = eps eps^T + Sigma_t; Lambda = (B + nu0 R)/(nu0 + 1); KF with R := Lambda."""
    pm = M.sym_add(pf, _scaled(params._q6, g))
    e0 = _resid(y, xm)
    nu = params.nu0
    a, b_ = nu / (nu + 1.0), 1.0 / (nu + 1.0)
    r = params._r6
    mu, sig = xm, pm
    lam = r
    for _ in range(params.n_iter):
        bm = M.outer_plus(*_resid(y, mu), sig)
        lam = tuple(b_ * bi + a * ri for bi, ri in zip(bm, r))
        mu, sig, _ = M.kf_update(xm, pm, e0, lam, xp)
    st = {"R": lam}
    return mu, sig, st, _iw_weight(params, lam, xp), params._qnorm * g


def _ekf_iw_coast(xm, pf, st, params, g, dt, xp):
    return M.sym_add(pf, _scaled(params._q6, g)), {"R": params._r6}, params._qnorm * g


EKF_IW = Algorithm(_ekf_iw_update, _ekf_iw_coast, _no_stats, ("R",))


# --- EKF-B (Alg. 2, Wang et al. 2018) and EKF-B-adp (Alg. 3) -----------------------------------

def _inlier_expectation(y, mu, sig, a, b, params, xp):
    """E[z] of eq. 3.39 with resolution (a); returns (E[z], alpha, beta)."""
    e0, e1, e2 = _resid(y, mu)
    ri = params._rinv6
    if params._r_diag:
        tr = (ri[0] * (e0 * e0 + sig[0]) + ri[3] * (e1 * e1 + sig[3])
              + ri[5] * (e2 * e2 + sig[5]))
    else:
        tr = M.quad(ri, e0, e1, e2) + M.trace_prod(sig, ri)
    logit = params._log_norm_r - 0.5 * tr + xp.digamma(a) - xp.digamma(b)
    ez = 0.5 * (1.0 + xp.tanh(0.5 * logit))
    return ez, params._alpha0 + ez, params._beta0 + 1.0 - ez


def _ekf_b_update(xm, pf, y, st, params, g, dt, xp):
    """Alg. 2: iterate E[z] / Beta; outlier (E[z] <= threshold) keeps the prediction, an inlier
    takes the plain KF update with R. q(x) takes only these two values, so tr(B R^-1) is
    computed once for each and the iterations only move E[z], alpha, beta."""
    pm = M.sym_add(pf, _scaled(params._q6, g))
    e0 = _resid(y, xm)
    xu, pu, _ = _kf_r(xm, pm, e0, params, xp=xp)
    ri = params._rinv6
    tr_out = M.quad(ri, *e0) + M.trace_prod(pm, ri)
    tr_in = M.quad(ri, *_resid(y, xu)) + M.trace_prod(pu, ri)
    a, b = params._alpha0, params._beta0
    tr = tr_in  # (g): q(x) starts from E[z] = 1
    out = False
    ez = 1.0
    for _ in range(params.n_iter):
        logit = params._log_norm_r - 0.5 * tr + xp.digamma(a) - xp.digamma(b)
        ez = 0.5 * (1.0 + xp.tanh(0.5 * logit))
        a, b = params._alpha0 + ez, params._beta0 + 1.0 - ez
        out = ez <= params.threshold
        tr = xp.where(out, tr_out, tr_in)
    mu = M.sym_where(out, xm, xu, xp)
    sig = M.sym_where(out, pm, pu, xp)
    return mu, sig, {"alpha": a, "beta": b}, ez, params._qnorm * g


def _ekf_b_coast(xm, pf, st, params, g, dt, xp):
    p, _, qn = _fixed_q_coast(xm, pf, st, params, g, dt, xp)
    return p, {"alpha": params._alpha0, "beta": params._beta0}, qn


def _beta_stats(b, params):
    import numpy as np

    return {"alpha": np.full(b, params._alpha0), "beta": np.full(b, params._beta0)}


EKF_B = Algorithm(_ekf_b_update, _ekf_b_coast, _beta_stats, ("alpha", "beta"))


def _ekf_b_adp_update(xm, pf, y, st, params, g, dt, xp):
    """Alg. 3 with resolutions (a)-(e): per iteration P^- = F Sigma F^T + Lambda_t, E[z] and the
    Beta update, the thresholded update, then Lambda_t = (B_t + nu0 Lambda_0)/(nu0 + 1)."""
    q0 = _scaled(params._q6, g)
    e0 = _resid(y, xm)
    nu = params.nu0
    wa, wb = nu / (nu + 1.0), 1.0 / (nu + 1.0)
    lam = q0
    a, b = params._alpha0, params._beta0
    pm = M.sym_add(pf, lam)
    mu, sig, _ = _kf_r(xm, pm, e0, params, xp=xp)  # (g): q(x) starts from E[z] = 1
    ez = 1.0
    for _ in range(params.n_iter):
        pm = M.sym_add(pf, lam)
        ez, a, b = _inlier_expectation(y, mu, sig, a, b, params, xp)
        out = ez <= params.threshold
        xu, pu, _ = _kf_r(xm, pm, e0, params, xp=xp)
        mu = M.sym_where(out, xm, xu, xp)
        sig = M.sym_where(out, pm, pu, xp)
        bm = M.outer_plus(*_resid(y, mu), sig)
        lam = tuple(wb * bi + wa * qi for bi, qi in zip(bm, q0))
    return mu, sig, {"Q": lam, "alpha": a, "beta": b}, ez, M.sym_eigmax(lam, xp)


def _ekf_b_adp_coast(xm, pf, st, params, g, dt, xp):
    q0 = _scaled(params._q6, g)
    return (M.sym_add(pf, q0), {"Q": q0, "alpha": params._alpha0, "beta": params._beta0},
            params._qnorm * g)


EKF_B_ADP = Algorithm(_ekf_b_adp_update, _ekf_b_adp_coast, _beta_stats, ("Q", "alpha", "beta"))


# --- EKF-IW-adp (Alg. 4, appendix A) -----------------------------------------------------------

def _ekf_iw_adp_update(xm, pf, y, st, params, g, dt, xp):
    """Alg. 4 with (b)-(d), (f): per iteration P^- = F Sigma F^T + Lambda_Q,
    Lambda_R = (B + nuR0 R)/(nuR0 + 1) at the current iterate, the KF update with Lambda_R, then
    Lambda_Q = (B + nuQ0 Q)/(nuQ0 + 1) at the updated iterate."""
    q0 = _scaled(params._q6, g)
    r0 = params._r6
    e0 = _resid(y, xm)
    nq, nr = params.nuQ0, params.nuR0
    qa, qb = nq / (nq + 1.0), 1.0 / (nq + 1.0)
    ra, rb = nr / (nr + 1.0), 1.0 / (nr + 1.0)
    lam_q, lam_r = q0, r0
    mu, sig = xm, M.sym_add(pf, q0)
    for _ in range(params.n_iter):
        pm = M.sym_add(pf, lam_q)
        bm = M.outer_plus(*_resid(y, mu), sig)
        lam_r = tuple(rb * bi + ra * ri for bi, ri in zip(bm, r0))
        mu, sig, _ = M.kf_update(xm, pm, e0, lam_r, xp)
        bm = M.outer_plus(*_resid(y, mu), sig)
        lam_q = tuple(qb * bi + qa * qi for bi, qi in zip(bm, q0))
    return (mu, sig, {"Q": lam_q, "R": lam_r}, _iw_weight(params, lam_r, xp),
            M.sym_eigmax(lam_q, xp))


def _ekf_iw_adp_coast(xm, pf, st, params, g, dt, xp):
    q0 = _scaled(params._q6, g)
    return M.sym_add(pf, q0), {"Q": q0, "R": params._r6}, params._qnorm * g


EKF_IW_ADP = Algorithm(_ekf_iw_adp_update, _ekf_iw_adp_coast, _no_stats, ("Q", "R"))
