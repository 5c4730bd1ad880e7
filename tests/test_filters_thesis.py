"""The thesis filters: the pseudo-code resolutions (a)-(g) of `filters.algorithms`, pinned against
independent matrix computations, plus NEES consistency and EKF-B outlier flagging."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import digamma
from scipy.stats import chi2

from filters import registry
from filters.params import params_from_dict
from rover_common.angles import wrap_pi


def _setup(name, **kw):
    base = {"model": "linear", "Q": [2e-3, 1e-3, 3e-3], "R": [1e-3, 2e-3, 1.5e-3],
            "q_dt_ref_s": None, "i": 1}
    base.update(kw)
    p = params_from_dict(base)
    sp = registry.get(name)
    x0 = np.array([0.1, -0.2, 0.3])
    p0 = np.array([[2e-3, 3e-4, 0], [3e-4, 1e-3, 1e-4], [0, 1e-4, 4e-3]])
    return sp, p, sp.init(x0, p0, p), x0, p0


def _kf(xm, pm, y, r):
    s = pm + r
    k = pm @ np.linalg.inv(s)
    return xm + k @ (y - xm), pm - k @ s @ k.T


def _ez(y, mu, sig, a, b, r, norm=True):
    """E[z] by resolution (a): Gaussian term (with its normaliser) on the z = 1 branch."""
    ri = np.linalg.inv(r)
    e = y - mu
    tr = e @ ri @ e + np.trace(sig @ ri)
    l1 = (-0.5 * math.log(np.linalg.det(2 * np.pi * r)) if norm else 0.0) - 0.5 * tr \
        + digamma(a) - digamma(a + b)
    l0 = digamma(b) - digamma(a + b)
    return math.exp(l1) / (math.exp(l0) + math.exp(l1))


def test_a_inlier_expectation_is_the_nominal_branch_with_the_gaussian_term():
    sp, p, bel, x0, p0 = _setup("ekf_b", alpha0=6.0, beta0=2.0)
    y = x0 + np.array([0.02, -0.01, 0.03])
    new, info = sp.step(bel, y[None], np.zeros(2), 0.1, p)
    pm = p0 + p.q_matrix()
    xu, pu = _kf(x0, pm, y, p.r_matrix())
    ez = _ez(y, xu, pu, 6.0, 2.0, p.r_matrix())  # (g): evaluated at the E[z] = 1 posterior
    assert info.inlier_prob[0] == pytest.approx(ez, rel=1e-9)
    assert new.alpha[0] == pytest.approx(6.0 + ez, rel=1e-12)  # eq. 2.52: alpha counts inliers
    assert new.beta[0] == pytest.approx(2.0 + 1 - ez, rel=1e-12)
    assert ez > 0.5  # a nominal frame is an inlier ...
    _, far = sp.step(bel, (x0 + 1.0)[None], np.zeros(2), 0.1, p)
    assert far.inlier_prob[0] < 1e-6  # ... a 1 m jump is not
    # eq. 3.36 literally (no normaliser), with Table 5.3's Gaussian-cell prior: the same nominal
    # frame looks like an outlier (EKF-B would reject every frame, unlike Table 5.4)
    q = p.replace(gauss_norm=False, alpha0=9.17, beta0=5.89)
    _, lit = sp.step(bel, y[None], np.zeros(2), 0.1, q)
    assert lit.inlier_prob[0] == pytest.approx(_ez(y, xu, pu, 9.17, 5.89, p.r_matrix(), False),
                                               rel=1e-9)
    assert lit.inlier_prob[0] < 0.5
    _, lit_n = sp.step(bel, y[None], np.zeros(2), 0.1, q.replace(gauss_norm=True))
    assert lit_n.inlier_prob[0] > 0.99


FULL_R = [1e-3, 2e-4, 0.0, 2e-4, 2e-3, 1e-4, 0.0, 1e-4, 1.5e-3]


@pytest.mark.parametrize("i", [1, 2, 5])
@pytest.mark.parametrize("full_r", [False, True])
def test_b_c_d_ekf_b_adp_q_estimate_is_the_normalised_mean_with_covariance_term(i, full_r):
    nu0 = 4.0
    extra = {"R": FULL_R} if full_r else {}
    sp, p, bel, x0, p0 = _setup("ekf_b_adp", alpha0=9.0, beta0=0.5, nu0=nu0, i=i, **extra)
    assert p._r_diag is not full_r
    y = x0 + np.array([0.05, 0.02, -0.04])
    new, info = sp.step(bel, y[None], np.zeros(2), 0.1, p)
    q0, r = p.q_matrix(), p.r_matrix()
    pf = p0  # F = I
    lam = q0
    a, b = 9.0, 0.5
    mu, sig = _kf(x0, pf + q0, y, r)  # (g)
    for _ in range(i):
        pm = pf + lam  # (d): only the Q term of the prediction changes inside the loop
        ez = _ez(y, mu, sig, a, b, r)
        a, b = 9.0 + ez, 0.5 + 1 - ez
        if ez <= 0.5:
            mu, sig = x0.copy(), pm
        else:
            mu, sig = _kf(x0, pm, y, r)
        e = y - mu
        bmat = np.outer(e, e) + sig  # (c): E[B] includes H Sigma H^T
        lam = (bmat + nu0 * q0) / (nu0 + 1)  # (b): normalised, not B + nu0 Lambda0
    np.testing.assert_allclose(new.x[0], mu, rtol=0, atol=1e-13)
    np.testing.assert_allclose(new.P[0], sig, rtol=1e-9, atol=1e-16)
    np.testing.assert_allclose(new.Q[0], lam, rtol=1e-9, atol=1e-16)
    assert info.q_norm[0] == pytest.approx(np.linalg.eigvalsh(lam).max(), rel=1e-9)
    e = y - mu
    assert not np.allclose(new.Q[0], (np.outer(e, e) + nu0 * q0) / (nu0 + 1))  # (c) matters
    assert not np.allclose(new.Q[0], np.outer(e, e) + sig + nu0 * q0)  # (b) matters


def test_d_prediction_mean_is_computed_once_whatever_the_iterations():
    # An outlier keeps the prediction: the mean is f(mu_{t-1}) for any i (no re-prediction).
    for i in (1, 3, 8):
        sp, p, bel, x0, p0 = _setup("ekf_b_adp", alpha0=9.0, beta0=0.5, nu0=4.0, i=i)
        new, info = sp.step(bel, (x0 + 5.0)[None], np.zeros(2), 0.1, p)
        assert info.inlier_prob[0] <= 0.5
        np.testing.assert_array_equal(new.x[0], x0)


def test_e_threshold_default_and_effect():
    sp, p, bel, x0, p0 = _setup("ekf_b", alpha0=9.0, beta0=1.0)
    assert p.threshold == 0.5
    y = (x0 + np.array([0.07, 0.0, 0.0]))[None]
    _, info = sp.step(bel, y, np.zeros(2), 0.1, p)
    ez = float(info.inlier_prob[0])
    assert 0.0 < ez < 1.0
    above = p.replace(threshold=min(ez + 1e-3, 1.0))
    below = p.replace(threshold=max(ez - 1e-3, 0.0))
    n_above, _ = sp.step(bel, y, np.zeros(2), 0.1, above)
    n_below, _ = sp.step(bel, y, np.zeros(2), 0.1, below)
    np.testing.assert_array_equal(n_above.x[0], x0)  # E[z] <= threshold: prediction kept
    assert not np.allclose(n_below.x[0], x0)


def test_g_large_prior_covariance_does_not_turn_nominal_frames_into_outliers():
    # With P^- >> R, starting q(x) at the prediction would charge P^- twice (thesis Alg. 2
    # lines 10-11); starting from E[z] = 1 accepts the nominal frame.
    sp, p, bel, x0, p0 = _setup("ekf_b", alpha0=9.17, beta0=5.89, i=4, Q=[2e-2] * 3)
    y = x0 + np.array([0.03, -0.02, 0.01])
    new, info = sp.step(bel, y[None], np.zeros(2), 0.1, p)
    assert info.inlier_prob[0] > 0.5 and not np.allclose(new.x[0], x0)
    pm = p0 + p.q_matrix()
    assert _ez(y, x0, pm, 9.17, 5.89, p.r_matrix()) < 0.5  # what the literal start would give


def test_iw_and_iw_adp_match_the_matrix_algorithms():
    sp, p, bel, x0, p0 = _setup("ekf_iw", nu0=3.0, i=4)
    y = x0 + np.array([0.3, -0.1, 0.05])
    new, _ = sp.step(bel, y[None], np.zeros(2), 0.1, p)
    r, pm = p.r_matrix(), p0 + p.q_matrix()
    mu, sig = x0, pm
    for _ in range(4):  # Alg. 1
        e = y - mu
        lam = (np.outer(e, e) + sig + 3.0 * r) / 4.0
        mu, sig = _kf(x0, pm, y, lam)
    np.testing.assert_allclose(new.x[0], mu, atol=1e-13)
    np.testing.assert_allclose(new.P[0], sig, rtol=1e-9, atol=1e-16)
    np.testing.assert_allclose(new.R[0], lam, rtol=1e-9, atol=1e-16)
    sp, p, bel, x0, p0 = _setup("ekf_iw_adp", nuQ0=5.0, nuR0=2.0, i=3)
    new, _ = sp.step(bel, y[None], np.zeros(2), 0.1, p)
    q0, r = p.q_matrix(), p.r_matrix()
    lq, mu, sig = q0, x0, p0 + q0
    for _ in range(3):  # Alg. 4 with (f): R residual at the current iterate
        pm = p0 + lq
        e = y - mu
        lr = (np.outer(e, e) + sig + 2.0 * r) / 3.0
        mu, sig = _kf(x0, pm, y, lr)
        e = y - mu
        lq = (np.outer(e, e) + sig + 5.0 * q0) / 6.0
    np.testing.assert_allclose(new.x[0], mu, atol=1e-13)
    np.testing.assert_allclose(new.P[0], sig, rtol=1e-9, atol=1e-16)
    np.testing.assert_allclose(new.Q[0], lq, rtol=1e-9, atol=1e-16)
    np.testing.assert_allclose(new.R[0], lr, rtol=1e-9, atol=1e-16)


def test_beta_zero_from_the_tables_is_floored():
    p = registry.default_params("ekf_b", "kinematic", "outliers")
    assert p.beta0 == 0.0 and p._beta0 == pytest.approx(1e-3)
    sp = registry.get("ekf_b")
    bel = sp.init(np.zeros(3), 1e-3, p)
    new, info = sp.step(bel, np.array([[0.01, 0.0, 0.0]]), np.array([0.1, 0.4]), 0.1, p)
    assert np.all(np.isfinite(new.x)) and np.isfinite(info.inlier_prob[0])


def _run(name, ds, params):
    sp = registry.get(name)
    bel = sp.init(ds.x0, 1e-3, params)
    xs, ps, inl = [], [], []
    for k in range(ds.steps):
        bel, info = sp.step(bel, ds.y[:, k], ds.u[:, k], ds.dt_s, params)
        xs.append(bel.x)
        ps.append(bel.P)
        inl.append(info.inlier_prob)
    return np.stack(xs, 1), np.stack(ps, 1), np.stack(inl, 1)


def test_ekf_nees_inside_the_95_percent_chi_square_band():
    from gcs.datasets import make_dataset

    ds = make_dataset("kinematic", "gaussian", trials=100, steps=400, seed=5)
    p = registry.default_params("ekf", "kinematic", "gaussian")
    x, P, _ = _run("ekf", ds, p)
    e = ds.truth - x
    e[..., 2] = wrap_pi(e[..., 2])
    nees = np.einsum("bki,bkij,bkj->bk", e, np.linalg.inv(P), e)
    n = ds.trials
    lo, hi = chi2.ppf([0.025, 0.975], n * 3) / n
    avg = nees[:, 50:].mean(axis=0)  # after the P0 = 1e-3 I transient
    inside = np.mean((avg >= lo) & (avg <= hi))
    assert inside >= 0.9, (inside, lo, hi, avg.mean())
    assert lo <= avg.mean() <= hi


def test_ekf_b_flags_30_sigma_outliers_and_few_nominal_frames():
    from gcs.datasets import make_dataset

    ds = make_dataset("kinematic", "gaussian", trials=50, steps=600, seed=9)
    rng = np.random.default_rng(1)
    inj = rng.random(ds.y.shape[:2]) < 0.05
    inj[:, :20] = False
    d = rng.standard_normal(ds.y.shape)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    y = ds.y + np.where(inj[..., None], 30 * math.sqrt(1e-3) * d, 0.0)
    from dataclasses import replace

    p = registry.default_params("ekf_b", "kinematic", "gaussian")
    _, _, inl = _run("ekf_b", replace(ds, y=y), p)
    flagged = inl <= p.threshold
    assert flagged[inj].mean() >= 0.95, flagged[inj].mean()
    assert flagged[:, 20:][~inj[:, 20:]].mean() < 0.02
