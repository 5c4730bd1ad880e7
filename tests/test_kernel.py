"""The compiled kernel (`rover_model.dynamics`) against the numpy reference (`dynamics_ref`).

The kernel gives every vehicle of a batch its own substep schedule, which is what the
reference does for a batch of one: so each batched kernel result is compared with the
reference run on each vehicle alone, on random manoeuvres with every effect on.
"""
from __future__ import annotations

import numpy as np
import pytest

from rover_model import dynamics as D
from rover_model import dynamics_ref as R
from rover_model.effects import Effects
from rover_model.vehicle import load_vehicle

TOL = 1e-9
ALL = Effects(rate_rad_s=0.8, delta_max_rad=0.3, offset_rad=0.02, deadband_us=20.0,
              rate_per_s=0.01, force_max_n=0.5, delta_left_max_rad=0.25,
              delta_right_max_rad=0.35, trim_offset_rad=-0.015, mu_front=0.03, mu_rear=0.04,
              shape_c=1.5, curvature_e=-0.4, shape_c_rear=1.2, lag_s=0.09, v_free_mps=0.8, force_n=0.5,
              force_n_per_rad=2.0, coeff_n_s_per_m=1.0, rear_bias=0.25)
MOTOR = ALL.replace(gain_n_per_unit=1.5)  # the motor force in place of the slip force


def _profiles():
    return [load_vehicle("dcsc_rover"), load_vehicle("dart_jetracer")]


def _commands(p, rng, shape):
    span_s = p.steer_max - p.steer_trim
    span_t = p.throttle_max - p.throttle_trim
    steer = p.steer_trim + span_s * rng.uniform(-1, 1, shape)
    thr = p.throttle_trim + span_t * rng.uniform(-0.2, 1.0, shape)
    return np.stack([steer, thr], -1)


def _effects(p, eff):
    # dead band in the profile's command units; tyre peaks and free speed of the profile's size
    big = p.input_units == "normalized"
    return eff.replace(deadband_us=eff.deadband_us * (p.throttle_max - p.throttle_trim) / 400,
                       mu_front=eff.mu_front * (15 if big else 1),
                       mu_rear=eff.mu_rear * (15 if big else 1),
                       v_free_mps=eff.v_free_mps * (4 if big else 1),
                       gain_n_per_unit=eff.gain_n_per_unit * p.C_sigma / (p.throttle_max - p.throttle_trim))


def _start_states(rng, v):
    x = np.zeros((v, 8))
    x[:, 2] = rng.uniform(-3, 3, v)
    x[:, 3] = rng.choice([0.0, 0.01, 0.03, 0.3, 1.0], v) * rng.uniform(0.5, 1.5, v)
    x[:, 4] = rng.normal(0, 0.05, v)
    x[:, 5] = rng.normal(0, 0.5, v)
    x[:, 6] = rng.uniform(0, 20, v)
    return x


@pytest.mark.parametrize("eff", [Effects(), ALL, MOTOR], ids=["nominal", "all_effects", "motor"])
@pytest.mark.parametrize("pi", [0, 1], ids=["dcsc", "dart"])
def test_step_matches_reference_per_vehicle(pi, eff):
    p = _profiles()[pi]
    eff = _effects(p, eff)
    rng = np.random.default_rng(pi)
    v = 7
    x = _start_states(rng, v)
    xr = [x[i].copy() for i in range(v)]
    for k in range(40):
        u = _commands(p, rng, (v,))
        dt = 0.05 if k % 3 else 0.013
        x = D.rc_dynamic_step(x, u, dt, p, eff, k * dt)
        xr = [R.rc_dynamic_step(xr[i], u[i], dt, p, eff, k * dt) for i in range(v)]
    np.testing.assert_allclose(x, np.array(xr), rtol=TOL, atol=TOL)
    assert np.all(np.isfinite(x))


@pytest.mark.parametrize("pi", [0, 1], ids=["dcsc", "dart"])
def test_scalar_matches_reference(pi):
    p = _profiles()[pi]
    eff = _effects(p, ALL)
    rng = np.random.default_rng(10 + pi)
    s = sr = tuple(_start_states(rng, 1)[0])
    for k in range(300):
        us, ut = _commands(p, rng, ())
        s = D.rc_dynamic_step_scalar(s, us, ut, 1 / 240, p, eff, k / 240)
        sr = R.rc_dynamic_step_scalar(sr, us, ut, 1 / 240, p, eff, k / 240)
    assert isinstance(s, tuple) and len(s) == 8
    np.testing.assert_allclose(s, sr, rtol=TOL, atol=TOL)


def test_step_from_targets_fixed_and_per_vehicle_schedules():
    p = _profiles()[1]
    rng = np.random.default_rng(3)
    v = 5
    x = _start_states(rng, v)
    d = rng.uniform(-0.4, 0.4, v)
    w = rng.uniform(0, 60, v)
    for n, tr in ((None, None), (4, True), (2, False)):
        out = D.step_from_targets(x, d, w, 0.05, p, ALL, n, tr)
        ref = np.array([R.step_from_targets(x[i], d[i], w[i], 0.05, p, ALL, n, tr)
                        for i in range(v)])
        np.testing.assert_allclose(out, ref, rtol=TOL, atol=TOL)
    # one count per vehicle
    ns = np.array([1, 2, 3, 5, 8])
    out = D.step_from_targets(x, d, w, 0.05, p, ALL, ns, True)
    ref = np.array([R.step_from_targets(x[i], d[i], w[i], 0.05, p, ALL, int(ns[i]), True)
                    for i in range(v)])
    np.testing.assert_allclose(out, ref, rtol=TOL, atol=TOL)


@pytest.mark.parametrize("delay", [0.0, 0.1, 0.13])
def test_simulate_grid_matches_reference(delay):
    p = _profiles()[0]
    eff = ALL.replace(delay_s=delay)
    rng = np.random.default_rng(4)
    v, n = 4, 30
    x0 = _start_states(rng, v)
    u = _commands(p, rng, (v, n))
    u[:, 5:9] = u[:, 4:5]  # held commands: no transient there
    ub = _commands(p, rng, (v,))
    for ns, ct in ((None, False), (3, True)):
        g = D.simulate_grid(x0, u, 0.05, p, eff, 1.0, ub, ns, ct)
        ref = np.array([R.simulate_grid(x0[i], u[i], 0.05, p, eff, 1.0, ub[i], ns, ct)
                        for i in range(v)])
        np.testing.assert_allclose(g, ref, rtol=TOL, atol=TOL)


def test_batched_parameters_broadcast_like_the_reference():
    p = _profiles()[0]
    ca = np.array([[4.0], [6.0]])
    td = np.array([[0.001], [0.003]])
    pp = p.replace(C_alpha=ca, tau_delta=td)
    rng = np.random.default_rng(5)
    x0 = _start_states(rng, 3)
    u = _commands(p, rng, (3, 20))
    g = D.simulate_grid(x0, u, 0.05, pp, ALL, 0.0, None, 3, True)
    assert g.shape == (2, 3, 21, 8)
    for i in range(2):
        pi = p.replace(C_alpha=float(ca[i, 0]), tau_delta=float(td[i, 0]))
        for j in range(3):
            ref = R.simulate_grid(x0[j], u[j], 0.05, pi, ALL, 0.0, None, 3, True)
            np.testing.assert_allclose(g[i, j], ref, rtol=TOL, atol=TOL)
    s = D.rc_dynamic_step(x0, u[:, 0], 0.05, pp, ALL)
    assert s.shape == (2, 3, 8)
    np.testing.assert_allclose(
        s[1, 2], R.rc_dynamic_step(x0[2], u[2, 0], 0.05, p.replace(C_alpha=6.0, tau_delta=0.003),
                                   ALL), rtol=TOL, atol=TOL)


def test_simulate_log_matches_reference():
    p = _profiles()[0]
    rng = np.random.default_rng(6)
    t = np.cumsum(rng.uniform(0.004, 0.03, 200))
    u = _commands(p, rng, (200,))
    eff = ALL.replace(delay_s=0.07)
    np.testing.assert_allclose(D.simulate_log(t, u, p, eff), R.simulate_log(t, u, p, eff),
                               rtol=TOL, atol=TOL)


@pytest.fixture
def all_kernel_threads():
    """numba's full thread count for this test (an xdist worker runs on its share,
    tests/conftest.py), so the threaded entry points really run threaded."""
    if D.BACKEND != "numba":
        yield
        return
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    yield
    numba.set_num_threads(old)


def test_large_batch_parallel_path_matches_serial(all_kernel_threads):
    p = _profiles()[1]
    rng = np.random.default_rng(7)
    v = D.PARALLEL_MIN_VEHICLES + 3
    x = _start_states(rng, v)
    u = _commands(p, rng, (v,))
    a = D.rc_dynamic_step(x, u, 0.05, p, ALL)
    old = D.PARALLEL_MIN_VEHICLES
    try:
        D.PARALLEL_MIN_VEHICLES = 10 ** 9
        b = D.rc_dynamic_step(x, u, 0.05, p, ALL)
    finally:
        D.PARALLEL_MIN_VEHICLES = old
    np.testing.assert_array_equal(a, b)
    # a grid run with enough vehicle-steps runs threaded too
    x0, uu = x[:64], np.repeat(u[:64, None], 50, axis=1)
    old = D.PARALLEL_MIN_VEHICLES, D.PARALLEL_MIN_WORK
    try:
        D.PARALLEL_MIN_VEHICLES, D.PARALLEL_MIN_WORK = 64, 1000
        g = D.simulate_grid(x0, uu, 0.05, p, ALL, 0.0, None, 2, True)
        D.PARALLEL_MIN_WORK = 10 ** 12
        h = D.simulate_grid(x0, uu, 0.05, p, ALL, 0.0, None, 2, True)
    finally:
        D.PARALLEL_MIN_VEHICLES, D.PARALLEL_MIN_WORK = old
    np.testing.assert_array_equal(g, h)


def test_numpy_backend_serves_the_same_interface():
    p = _profiles()[0]
    x = np.zeros((2, 8))
    u = np.array([[1600.0, 1650.0], [1400.0, 1700.0]])
    a = D.rc_dynamic_step(x, u, 0.05, p, ALL)
    old = D.BACKEND
    try:
        D.BACKEND = "numpy"
        b = D.rc_dynamic_step(x, u, 0.05, p, ALL)
        s = D.rc_dynamic_step_scalar((0.0,) * 8, 1600.0, 1650.0, 0.05, p, ALL)
    finally:
        D.BACKEND = old
    np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL)
    np.testing.assert_allclose(s, a[0], rtol=TOL, atol=TOL)


def test_per_vehicle_substep_counts_on_a_grid():
    p = _profiles()[1]
    rng = np.random.default_rng(8)
    v = 4
    x0 = _start_states(rng, v)
    u = _commands(p, rng, (v, 12))
    ns = D.substeps_each(0.05, x0[:, 3], p.r_wheel * x0[:, 6], p)
    assert ns.shape == (v,) and ns.min() >= 1
    assert int(ns.max()) == D.substeps_for(0.05, x0[:, 3], p.r_wheel * x0[:, 6], p)
    g = D.simulate_grid(x0, u, 0.05, p, ALL, 0.0, None, ns, True)
    for i in range(v):
        ref = R.simulate_grid(x0[i], u[i], 0.05, p, ALL, 0.0, None, int(ns[i]), True)
        np.testing.assert_allclose(g[i], ref, rtol=TOL, atol=TOL)


def _phi_reference(m):
    """e^M and phi_1..3(M) of a 2x2 M from one 8x8 matrix exponential (scipy)."""
    import scipy.linalg
    b = np.zeros((8, 8))
    b[:2, :2] = m
    b[:2, 2:4] = b[2:4, 4:6] = b[4:6, 6:8] = np.eye(2)
    ex = scipy.linalg.expm(b)
    return ex[:2, :2], ex[:2, 2:4], ex[:2, 4:6], ex[:2, 6:8]


def test_exponential_substep_matrices_match_a_matrix_exponential():
    from rover_common.mathns import FLOAT
    rng = np.random.default_rng(9)
    h = 0.02
    for scale in (1e-3, 1.0, 30.0, 1e3, 1e5):
        for _ in range(20):
            lm = rng.normal(size=(2, 2)) * scale
            lm -= np.eye(2) * np.abs(lm).sum()      # dissipative, as the tyre modes are
            e, p1, p2, p3 = _phi_reference(h * lm)
            eh, ph1, _, _ = _phi_reference(0.5 * h * lm)
            want = [e, eh, 0.5 * h * ph1, h * (p1 - 3 * p2 + 4 * p3), h * (p2 - 2 * p3),
                    h * (4 * p3 - p2)]
            got = R._etd_matrices(tuple(lm.ravel()), h, FLOAT)
            batched = R._etd_matrices(tuple(np.array([v, 0.0]) for v in lm.ravel()), h, np)
            compiled = D._kernel()._etd_matrices(*lm.ravel(), h)
            for w, g, b, c in zip(want, got, batched, compiled):
                sc = np.abs(w).max()
                np.testing.assert_allclose(np.reshape(g, (2, 2)), w, rtol=0, atol=1e-9 * sc)
                np.testing.assert_allclose(np.array(b)[:, 0], np.ravel(g), rtol=1e-13, atol=0)
                np.testing.assert_allclose(np.ravel(c), np.ravel(g), rtol=1e-13, atol=1e-300)


def test_warm_up_names_an_unknown_group():
    with pytest.raises(ValueError, match="unknown groups \\['rowz'\\].*'rows'"):
        D.warm_up(("rowz",))


@pytest.mark.skipif(D.BACKEND != "numba", reason="numba is not installed")
def test_compiled_slew_history_is_the_scalar_recursion_to_the_last_digit():
    from gcs.ident.signals import slew_history

    rng = np.random.default_rng(0)
    for _ in range(20):
        b, n = int(rng.integers(1, 4)), int(rng.integers(2, 600))
        d = np.cumsum(rng.normal(0.0, 0.05, (b, n)), axis=1) * rng.uniform(0.1, 3.0)
        tau = rng.uniform(1e-3, 0.5, b)
        rate, h2 = rng.uniform(0.05, 5.0), rng.uniform(1e-3, 0.05)
        h1 = 0.0 if rng.random() < 0.3 else rng.uniform(0.0, 0.05)
        ref = np.stack([slew_history(d[i], tau[i], rate, h1, h2) for i in range(b)])
        assert np.array_equal(D.slew_histories(d, tau, rate, h1, h2), ref)
