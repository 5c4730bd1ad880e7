"""Filter protocol and numerical core: textbook-KF limits, filterpy, float/batched paths, SPD."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from filters import registry
from filters.params import FilterParams, params_from_dict

ALL = registry.names()


def _spd(rng, scale):
    a = rng.standard_normal((3, 3))
    return scale * (a @ a.T + 0.5 * np.eye(3))


def _linear_problem(seed=0, n=200):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((3, 3))
    f = np.eye(3) + 0.1 * a  # mildly unstable/stable, fine for 200 steps
    q = _spd(rng, 1e-2)
    r = _spd(rng, 1e-1)
    x = rng.standard_normal(3)
    ys = []
    for _ in range(n):
        x = f @ x + rng.multivariate_normal(np.zeros(3), q)
        ys.append(x + rng.multivariate_normal(np.zeros(3), r))
    return f, q, r, np.array(ys)


def _textbook_kf(f, q, r, ys, x0, p0):
    x, p = x0.copy(), p0.copy()
    out = []
    for y in ys:
        x = f @ x
        p = f @ p @ f.T + q
        s = p + r
        k = p @ np.linalg.inv(s)
        x = x + k @ (y - x)
        p = p - k @ s @ k.T
        out.append((x.copy(), p.copy()))
    return out


LIMITS = {
    "ekf": {},
    "ekf_iw": {"nu0": 1e13, "i": 3},
    "ekf_b": {"threshold": -1.0, "i": 3},
    "ekf_b_adp": {"threshold": -1.0, "nu0": 1e13, "i": 3},
    "ekf_iw_adp": {"nuQ0": 1e13, "nuR0": 1e13, "i": 3},
    "wolf": {"imq_c": 1e12},
    "ekf_aqr": {"gate": 1e12, "lam": 1 - 1e-12, "stale_gap_s": 1e9},
}


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("batch", [1, 4])
def test_linear_gaussian_limit_equals_textbook_kf_and_filterpy(name, batch):
    from filterpy.kalman import KalmanFilter

    f, q, r, ys = _linear_problem()
    x0, p0 = np.zeros(3), 0.5 * np.eye(3)
    ref = _textbook_kf(f, q, r, ys, x0, p0)
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.F, kf.H, kf.Q, kf.R, kf.x, kf.P = f, np.eye(3), q, r, x0.copy(), p0.copy()
    p = params_from_dict({"model": "linear", "F": f.tolist(), "Q": q.tolist(), "R": r.tolist(),
                          "q_dt_ref_s": None, **LIMITS[name]})
    sp = registry.get(name)
    bel = sp.init(np.tile(x0, (batch, 1)), p0, p)
    for k, y in enumerate(ys):
        bel, info = sp.step(bel, np.tile(y, (batch, 1)), np.zeros(2), 0.1, p)
        kf.predict()
        kf.update(y)
        xr, pr = ref[k]
        for b in range(batch):
            np.testing.assert_allclose(bel.x[b], xr, rtol=0, atol=1e-9)
            np.testing.assert_allclose(bel.P[b], pr, rtol=0, atol=1e-9)
        np.testing.assert_allclose(bel.x[0], kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(bel.P[0], kf.P, rtol=0, atol=1e-9)


def test_ekf_matches_filterpy_extended_kalman_filter_on_the_bicycle():
    from gcs.bench.speed import FilterpyBicycleEKF

    rng = np.random.default_rng(3)
    p = registry.default_params("ekf", "kinematic")
    sp = registry.get("ekf")
    bel = sp.init(np.zeros(3), 1e-3, p)
    ref = FilterpyBicycleEKF(p, np.zeros(3), 1e-3 * np.eye(3))
    truth = np.zeros(3)
    for k in range(300):
        u = np.array([0.25, 0.4])
        dt = 0.05 + 0.1 * rng.random()  # variable dt
        truth = truth + dt * np.array([0.4 * math.cos(truth[2]), 0.4 * math.sin(truth[2]),
                                       0.4 * math.tan(0.25) / 0.33])
        y = truth + rng.normal(0, 0.03, 3)
        y[2] = math.remainder(y[2], 2 * math.pi)  # wrapped yaw observation
        bel, _ = sp.step(bel, y[None], u, dt, p)
        ref.step(y, u, dt)
        np.testing.assert_allclose(bel.x[0], ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(bel.P[0], ref.P, rtol=0, atol=1e-9)


def _random_run(name, seed, steps, batch=6, scenario="identified_small_q"):
    rng = np.random.default_rng(seed)
    p = registry.default_params(name, scenario, "outliers")
    sp = registry.get(name)
    bel = sp.init(np.zeros((batch, 3)), 1e-3, p)
    truth = np.zeros((batch, 3))
    hist = []
    for k in range(steps):
        u = np.stack([1500 + 300 * rng.uniform(-1, 1, batch), 1550 + 100 * rng.random(batch)], 1)
        dt = float(rng.choice([0.0, 0.01, 0.1, 0.3]))
        truth = truth + dt * 0.4 * np.stack([np.cos(truth[:, 2]), np.sin(truth[:, 2]),
                                             rng.uniform(-1, 1, batch)], 1)
        y = truth + rng.normal(0, 0.03, (batch, 3))
        out = rng.random(batch) < 0.1
        y[out] += rng.normal(0, 3.0, (int(out.sum()), 3))
        y[rng.random(batch) < 0.1] = np.nan
        bel, info = sp.step(bel, y, u, dt, p)
        hist.append((bel, info))
    return hist


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), name=st.sampled_from(ALL))
def test_covariance_stays_symmetric_positive_definite(seed, name):
    for bel, info in _random_run(name, seed, 400):
        p = bel.P
        assert np.all(np.isfinite(p)) and np.all(np.isfinite(bel.x))
        np.testing.assert_array_equal(p, np.swapaxes(p, 1, 2))
        assert np.linalg.eigvalsh(p).min() > 0
        assert info.inlier_prob.shape == (p.shape[0],) and info.q_norm.shape == (p.shape[0],)
        assert np.all(info.q_norm >= 0)


@pytest.mark.parametrize("name", ALL)
def test_scalar_path_equals_batched_path(name):
    rng = np.random.default_rng(11)
    p = registry.default_params(name, "identified_small_q", "packet_loss")
    sp = registry.get(name)
    b1 = sp.init(np.zeros(3), 1e-3, p)
    bb = sp.init(np.zeros((5, 3)), 1e-3, p)
    for k in range(200):
        y = rng.normal(0, 0.05, (5, 3)) + [0.04 * k, 0.0, 0.0]
        if k % 13 == 0:
            y[:] = np.nan
        elif k % 7 == 0:
            y[0] = np.nan
        u = np.array([1480.0, 1600.0])
        dt = 0.1 if k % 20 else 0.8
        b1, i1 = sp.step(b1, y[:1], u, dt, p)
        bb, ib = sp.step(bb, y, u, dt, p)
        for f in b1._fields:
            a, c = getattr(b1, f), getattr(bb, f)
            if a is not None:
                np.testing.assert_allclose(a[0], c[0], rtol=1e-9, atol=1e-12, err_msg=f)
        np.testing.assert_allclose(i1.inlier_prob[0], ib.inlier_prob[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(i1.q_norm[0], ib.q_norm[0], rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("name", ALL)
def test_nan_observation_predicts_only(name):
    p = registry.default_params(name, "kinematic", "gaussian")
    sp = registry.get(name)
    bel = sp.init(np.array([[1.0, 2.0, 0.3], [0.0, 0.0, 0.0]]), 1e-3, p)
    new, info = sp.step(bel, np.full((2, 3), np.nan), np.array([0.2, 0.4]), 0.1, p)
    from rover_model.dynamics import kinematic_bicycle_step

    np.testing.assert_allclose(new.x, kinematic_bicycle_step(bel.x, 0.4, 0.2, 0.1, 0.33),
                               atol=1e-15)
    a = 0.04
    for b in range(2):
        fm = np.eye(3)
        fm[0, 2] = -a * math.sin(bel.x[b, 2])
        fm[1, 2] = a * math.cos(bel.x[b, 2])
        np.testing.assert_allclose(new.P[b], fm @ bel.P[b] @ fm.T + p.q_matrix(), atol=1e-15)
    assert np.all(np.isnan(info.inlier_prob))


def test_yaw_residual_is_wrapped():
    p = registry.default_params("ekf", "kinematic")
    sp = registry.get("ekf")
    bel = sp.init(np.array([0.0, 0.0, math.pi - 0.01]), 1e-3, p)
    y = np.array([[0.0, 0.0, -math.pi + 0.01]])  # 0.02 rad away through +-pi
    new, _ = sp.step(bel, y, np.array([0.0, 0.0]), 0.1, p)
    assert abs(new.x[0, 2] - (math.pi - 0.01)) < 0.02  # moved towards +pi, not across the circle


def test_integer_part_of_i_and_params_from_dict():
    p = params_from_dict({"i": 7.03, "Q": 1e-5, "R": [1e-3, 2e-3, 3e-3]})
    assert p.n_iter == 7
    assert p.Q == (1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5)
    assert p.R[4] == 2e-3
    q = params_from_dict({"i": 2.99}, base=p)
    assert q.n_iter == 2 and q.R == p.R
    from rover_common.config import ConfigError

    with pytest.raises(ConfigError, match="unknown key 'nope'"):
        params_from_dict({"nope": 1})
    with pytest.raises(ConfigError, match="positive definite"):
        params_from_dict({"R": [1e-3, -1.0, 1e-3]})
    with pytest.raises(ConfigError, match="rc_kinematic"):
        FilterParams(model="rc_kinematic")


def test_registry_defaults_and_thesis_cells():
    p = registry.default_params("ekf_b_adp", "identified_small_q", "outliers")
    assert (p.alpha0, p.beta0, p.n_iter, p.nu0) == (6.28, 0.1, 2, 3.0)
    assert p.model == "rc_kinematic" and p.Q[0] == 1e-5 and p.k_v > 0
    k = registry.default_params("ekf_iw", "kinematic", "outliers")
    assert (k.nu0, k.n_iter, k.model, k.Q[0]) == (6.04, 2, "kinematic", 1e-6)
    ours = {registry.default_params("ekf_aqr", s, d) for s in ("identified_small_q",)
            for d in ("gaussian", "outliers", "packet_loss")}
    assert len(ours) == 1  # one parameter set for every disturbance
    live = registry.params_for("ekf_iw", {"i": 4})
    assert live.n_iter == 4 and live.nu0 == 14.9  # Table 6.2 otherwise
    with pytest.raises(KeyError):
        registry.get("kf")


def test_filter_yaml_configs(tmp_path):
    from rover_common.config import ConfigError

    name, p = registry.load_filter_config("ekf_aqr")
    assert name == "ekf_aqr" and p.model == "rc_kinematic" and p.k_v > 0 and p.lam == 0.98
    name, p = registry.load_filter_config("ekf_b_adp")
    assert (p.alpha0, p.beta0, p.nu0, p.n_iter) == (10.0, 4.83, 3.0, 2)
    bad = tmp_path / "bad.yaml"
    bad.write_text("filter:\n  name: ekf\n  params:\n    Q: 1.0e-3\n    gamma: 2\n")
    with pytest.raises(ConfigError, match="gamma"):
        registry.load_filter_config(str(bad))
    bad.write_text("filter:\n  name: kf\n")
    with pytest.raises(ConfigError, match="unknown filter"):
        registry.load_filter_config(str(bad))


def test_rc_speed_map_stands_still_at_neutral():
    """Eq. 3.6 extrapolated to neutral predicts motion; the ramp below the fit range does not."""
    from filters import _math as M
    from filters import registry
    from filters.models import predict

    p = registry.default_params("ekf")
    assert p.model == "rc_kinematic" and p.throttle_trim is not None
    pose, cov = (0.0, 0.0, 0.0), (1e-3, 0.0, 0.0, 1e-3, 0.0, 1e-3)

    def speed(u, params):
        return predict(pose, cov, 1500.0, u, 1.0, params, M._Float)[0][0]
    assert speed(1500.0, p) == 0.0
    assert speed(1450.0, p) < 0.0 < speed(1520.0, p) < speed(p.throttle_lin_lo, p)
    # inside the fitted range it is exactly eq. 3.6
    u = 1650.0
    assert speed(u, p) == pytest.approx(p.k_v * u + p.v0, rel=1e-12)
    assert speed(1500.0, p.replace(throttle_trim=None)) == pytest.approx(p.k_v * 1500 + p.v0)
