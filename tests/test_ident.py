"""Unit tests of the shared identification layer `gcs.ident` (each well under a second)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse

from gcs.ident import intervals, losses, signals, solvers, transform
from gcs.ident.losses import LOSSES, get_loss
from rover_common.angles import wrap_pi


# --- transform ---------------------------------------------------------------------------------

def test_log_transform_round_trip_and_bounds():
    t = transform.from_value_bounds("C_alpha", 5.0, 0.005, 5000.0, "vehicle")
    assert t.log and t.group == "vehicle"
    z = t.z_of(5.0, clip=False)
    assert t.value(z) == pytest.approx(5.0, rel=1e-15)
    assert t.value(t.lo) == pytest.approx(0.005) and t.value(t.hi) == pytest.approx(5000.0)
    assert t.z_of(1e9) == t.hi            # clipped to the bound


def test_linear_transform_for_signed_parameters():
    t = transform.from_value_bounds("offset_rad", 0.0, -0.3, 0.3, "effect")
    assert not t.log and t.value(0.2) == pytest.approx(0.2)
    assert t.step == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="outside"):
        transform.from_value_bounds("offset_rad", 0.5, -0.3, 0.3)


def test_reference_scaled_transform_matches_the_diagnosis_convention():
    t = transform.ParamTransform("delay_s", "lin", 0.1, 0.0, 4.0, 0.03)
    assert t.value(1.5) == pytest.approx(0.15)
    assert t.z_of(0.15) == pytest.approx(1.5)
    lg = transform.ParamTransform("tau_omega", "log", 1.0, math.log(0.1), math.log(5.0))
    assert lg.value(lg.z_of(2.0)) == pytest.approx(2.0)


# --- losses ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(LOSSES))
def test_loss_weight_is_the_derivative_of_rho(name):
    loss = get_loss(name)
    q = np.linspace(0.01, 20.0, 50)
    h = 1e-6
    d = (loss.rho(q + h) - loss.rho(q - h)) / (2 * h)
    assert np.allclose(loss.weight(q), d, rtol=1e-5, atol=1e-8)
    assert loss.rho(np.zeros(1))[0] == 0.0


def test_robust_losses_agree_with_scipy_least_squares():
    # a robust line fit with one outlier: IRLS with the registry's weights reaches scipy's optimum
    rng = np.random.default_rng(0)
    x = np.linspace(0, 1, 40)
    y = 2.0 * x + 1.0 + 0.01 * rng.normal(size=x.size)
    y[7] += 3.0
    A = np.stack([x, np.ones_like(x)], axis=1)
    for name in ("soft_l1", "huber", "cauchy"):
        ref = solvers.scipy.optimize.least_squares(lambda p: A @ p - y, [0.0, 0.0], loss=name,
                                                    f_scale=0.05).x
        p = np.linalg.lstsq(A, y, rcond=None)[0]
        for _ in range(200):
            w = get_loss(name).weights(A @ p - y, 0.05)
            p = np.linalg.solve(A.T @ (w[:, None] * A), A.T @ (w * y))
        assert np.allclose(p, ref, atol=1e-4), name
    with pytest.raises(ValueError, match="unknown loss"):
        losses.get_loss("l3")


# --- signals -----------------------------------------------------------------------------------

def test_robust_unwrap_ignores_a_wild_sample():
    t = np.linspace(0, 10, 500)
    yaw = 1.5 * t
    wild = yaw.copy()
    wild[200] += 3.5    # one outlier: plain np.unwrap would shift the rest
    un = signals.robust_unwrap(wrap_pi(wild))
    keep = np.arange(t.size) != 200
    assert np.allclose(un[keep], yaw[keep], atol=1e-9)


def test_mad_std_of_gaussian():
    r = np.random.default_rng(1).normal(0, 0.3, (20000, 2))
    r[:100] = np.nan
    assert np.allclose(signals.mad_std(r), 0.3, rtol=0.03)


def test_throttle_effects():
    e = np.array([-50.0, -10.0, 0.0, 10.0, 50.0])
    assert np.allclose(signals.throttle_effective(e, 20.0), [-30, 0, 0, 0, 30])
    assert np.allclose(signals.throttle_effective(e, None, 0.01, 50.0), 0.5 * e)
    assert signals.throttle_effective(e) is e


def _integrate(f, y0, t_end, n=2000):
    y, h = y0, t_end / n
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def test_first_order_zoh_is_exact_with_a_delay_split():
    tau, dt, h1 = 0.3, 0.05, 0.02
    tgt = np.array([1.0, 2.0, -1.0])
    prev = np.array([0.0, 1.0, 2.0])
    y = signals.first_order_zoh(tgt, prev, tau, h1, dt - h1, 0.5, gain=2.0)
    ref = [0.5]
    for k in range(3):
        a = _integrate(lambda v: (2.0 * prev[k] - v) / tau, ref[-1], h1, 2000)
        ref.append(_integrate(lambda v: (2.0 * tgt[k] - v) / tau, a, dt - h1, 2000))
    assert np.allclose(y, ref, atol=1e-10)


def test_slew_matches_the_clipped_ode():
    tau, rate = 0.05, 2.0
    for y0, tgt, h in ((0.0, 0.5, 0.1), (0.0, 0.5, 0.4), (0.3, -0.2, 0.02), (0.1, 0.12, 0.3)):
        ref = _integrate(lambda v: np.clip((tgt - v) / tau, -rate, rate), y0, h, 4000)
        assert float(signals.slew(y0, tgt, tau, rate, h)) == pytest.approx(ref, abs=2e-4)


# --- solvers and intervals on a linear problem with the ShootingProblem protocol ---------------

class LinearProblem:
    """r = (A th - y) / sigma with the problem-object protocol the solvers use."""

    def __init__(self, A, y, sigma, lb, ub, fs=1e6):
        self.A, self.y, self.sigma = np.asarray(A, float), np.asarray(y, float), sigma
        self.G = self.nv = self.A.shape[1]
        self.lb, self.ub = np.asarray(lb, float), np.asarray(ub, float)
        self.prec = np.zeros(self.G)
        self.prior_mean = np.zeros(self.G)
        self.fs = fs
        self.loss = LOSSES["linear"]
        self.trs = [transform.ParamTransform(f"p{i}", "lin", 1.0, lb[i], ub[i]) for i in range(self.G)]
        self.sg = None

    def _r(self, th):
        return (self.A @ th - self.y) / self.sigma

    def eval(self, th, with_globals=True):
        return self._r(th), scipy.sparse.csr_matrix(self.A / self.sigma)

    def eval_many(self, ths, with_globals=True, n_sub=None):
        return [self.eval(t) for t in ths]

    def eval_substeps(self, ths, with_globals=True):
        return None

    def resid_many(self, ths, n_sub=None):
        return [self._r(t) for t in ths]

    def weights(self, r):
        return np.ones_like(r)

    def rho(self, r):
        return self.loss.cost(r, self.fs)

    def total_cost(self, th, r):
        return float(np.sum(self.rho(r)) + np.sum(self.prec * (th - self.prior_mean) ** 2) / self.fs ** 2)


def _line(n=50, slope=0.5, icpt=1.0, sigma=0.1, seed=3, x0=10.0):
    rng = np.random.default_rng(seed)
    x = x0 + np.linspace(-1, 1, n)
    return np.stack([x, np.ones(n)], axis=1), slope * x + icpt + sigma * rng.normal(size=n)


def test_levenberg_marquardt_solves_a_linear_problem():
    A, y = _line()
    pb = LinearProblem(A, y, 0.1, [-10, -100], [10, 100])
    th, r, msg, ok = solvers.levenberg_marquardt(pb, np.zeros(2), iters=50, freeze=False)
    assert ok
    assert np.allclose(th, np.linalg.lstsq(A, y, rcond=None)[0], atol=1e-6)


def test_profile_interval_of_a_linear_model_is_the_wald_interval():
    A, y = _line()
    pb = LinearProblem(A, y, 0.1, [-10, -100], [10, 100])
    th = np.linalg.lstsq(A, y, rcond=None)[0]
    cov = np.linalg.inv(A.T @ A) * 0.01
    sd = np.sqrt(np.diag(cov))
    ci = intervals.profile_intervals(pb, th, sd, cov, resid_scale=1.0)
    for i in range(2):
        lo, hi, _ = ci[i]
        assert lo == pytest.approx(th[i] - 1.96 * sd[i], rel=1e-3)
        assert hi == pytest.approx(th[i] + 1.96 * sd[i], rel=1e-3)


def test_profile_interval_widens_beyond_a_conditional_error_bar():
    # x far from 0: slope and intercept strongly correlated. The error bar of the slope with the
    # intercept held (what a prior pinning it gives) is far too narrow; the profile frees it.
    A, y = _line(x0=30.0)
    pb = LinearProblem(A, y, 0.1, [-10, -100], [10, 100])
    th = np.linalg.lstsq(A, y, rcond=None)[0]
    H = A.T @ A / 0.01
    sd_cond = 1.0 / math.sqrt(H[0, 0])
    cov_cond = np.diag([sd_cond ** 2, 1.0 / H[1, 1]])
    ci = intervals.profile_intervals(pb, th, np.sqrt(np.diag(cov_cond)), cov_cond, 1.0, which=[0])
    lo, hi, _ = ci[0]
    sd_marg = math.sqrt(np.linalg.inv(H)[0, 0])
    assert hi - lo > 3 * (2 * 1.96 * sd_cond)
    assert lo == pytest.approx(th[0] - 1.96 * sd_marg, abs=0.1 * sd_marg)
    assert hi == pytest.approx(th[0] + 1.96 * sd_marg, abs=0.1 * sd_marg)


def test_profile_interval_of_an_unpinned_parameter_reaches_its_bounds():
    # the second column is (almost) a copy of the first: neither parameter is identifiable
    rng = np.random.default_rng(4)
    x = rng.normal(size=60)
    A = np.stack([x, x * (1 + 1e-9)], axis=1)
    y = 2.0 * x + 0.05 * rng.normal(size=60)
    pb = LinearProblem(A, y, 0.05, [-5, -5], [5, 5])
    th = np.array([1.0, 1.0])
    cov = np.diag([1e-6, 1e-6])     # a confidently wrong linearised error bar
    ci = intervals.profile_intervals(pb, th, np.sqrt(np.diag(cov)), cov, 1.0)
    lo, hi, _ = ci[0]
    assert hi - lo > 100 * 2 * 1.96 * 1e-3


# --- the multiple-shooting problem on a short noise-free log -----------------------------------

@pytest.fixture(scope="module")
def short_log():
    from gcs.ident.shooting import w_steady
    from gcs.sysid.preprocess import prepare_arrays
    from gcs.sysid.synthetic import manoeuvre
    from rover_model.dynamics import observe_pose, simulate_grid
    from rover_model.vehicle import load_vehicle

    p = load_vehicle("dcsc_rover")
    rng = np.random.default_rng(5)
    dt, n = 0.02, 300
    u = manoeuvre(rng, n, dt, p)
    u[:, 1] = np.maximum(u[:, 1], p.throttle_trim + 60)      # keep moving: no standstill
    x0 = np.zeros(8)
    x0[3] = 0.8
    x0[6] = float(w_steady(0.8, p))      # the wheel speed the fit assumes at the start
    states = simulate_grid(x0, u[:-1], dt, p)
    pose = observe_pose(states) + 1e-4 * rng.normal(size=(n, 3))
    return p, prepare_arrays(np.arange(n) * dt, pose, u)


def _problem(p, prep, k_delta):
    from gcs.ident.shooting import ShootingProblem, build_segments, data_states

    sg = build_segments(prep, 2.0)
    tr = transform.from_value_bounds("K_delta", k_delta, k_delta / 10, k_delta * 10, "vehicle")
    from rover_model.effects import NO_EFFECTS
    return ShootingProblem(sg, p, NO_EFFECTS, [tr], np.array([math.log(k_delta)]),
                           data_states(prep, sg.starts), get_loss("soft_l1"), 3.0, np.zeros(1))


def test_shooting_jacobian_matches_finite_differences(short_log):
    p, prep = short_log
    pb = _problem(p, prep, p.K_delta)
    th = pb.th0.copy()
    r, J = pb.eval(th)
    assert r.shape == (3 * pb.M,) and J.shape == (3 * pb.M, th.size)
    h = 1e-5
    for col in (0, 1 + 3, 1 + 6 + 5):          # K_delta, a start vx, a start yaw rate
        e = np.zeros_like(th)
        e[col] = h
        fd = (pb.eval(th + e)[0] - pb.eval(th - e)[0]) / (2 * h)
        Jc = J[:, col].toarray().ravel()
        assert np.linalg.norm(fd - Jc) <= 0.02 * np.linalg.norm(fd) + 1e-6


def test_start_states_then_lm_recover_the_truth(short_log):
    p, prep = short_log
    pb = _problem(p, prep, 1.1 * p.K_delta)
    st, r = solvers.fit_starts(pb, pb.th0[:1], pb.th0[1:].copy(), iters=4)
    th, r, _, _ = solvers.levenberg_marquardt(pb, np.concatenate([pb.th0[:1], st]), iters=15,
                                              freeze=False)
    assert math.exp(th[0]) == pytest.approx(p.K_delta, rel=2e-3)
    assert np.sqrt(np.mean((r * pb.sg.sigma[np.arange(r.size) % 3]) ** 2)) < 1e-3


# --- the one log preparation -------------------------------------------------------------------

def _curve_log(n=600, dt=0.01, seed=1, sd=1e-3):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    clean = np.stack([0.5 * t, 0.2 * np.sin(t), 0.3 * t], axis=1)
    return t, clean, clean + rng.normal(0, sd, clean.shape), np.tile([1500.0, 1600.0], (n, 1))


def test_prepare_rejects_a_spike_but_keeps_its_neighbours():
    from gcs.ident import prepare as P
    t, clean, pose, u = _curve_log()
    pose[300] += [0.05, -0.04, 0.3]
    lg = P.prepare(t, pose, u, dt_s=0.02)
    assert lg.counts["outlier"] == 1
    assert not np.any(np.isclose(lg.row_t, t[300]))
    assert np.all([np.any(np.isclose(lg.row_t, t[k])) for k in (296, 299, 301, 304)])
    # noise std from the rows' third differences
    assert lg.noise_std[0] == pytest.approx(1e-3, rel=0.15)


def test_prepare_grid_starts_at_the_first_kept_row_and_states_follow_the_curve():
    from gcs.ident import prepare as P
    t, clean, pose, u = _curve_log()
    pose[0] += [0.2, 0.2, 0.0]              # an outlier at the very start: the grid starts after it
    lg = P.prepare(t, pose, u, dt_s=0.05)
    assert lg.counts["outlier"] == 1
    assert lg.t[0] == pytest.approx(t[1]) and lg.row_t[0] == lg.t[0]
    assert np.allclose(np.diff(lg.t), 0.05)
    ok = np.isfinite(lg.est).all(axis=1)
    assert ok.mean() > 0.8
    speed = np.hypot(lg.est[ok, 3], lg.est[ok, 4])
    true = np.hypot(0.5, 0.2 * np.cos(lg.t[ok]))
    assert np.median(np.abs(speed - true)) < 0.01
    assert np.median(np.abs(lg.est[ok, 5] - 0.3)) < 0.01


def test_sysid_and_diagnosis_views_share_one_preparation():
    from gcs.diagnose.data import prepare as prepare_grid
    from gcs.sysid.preprocess import prepare_arrays
    t, clean, pose, u = _curve_log()
    pose[200] += [0.1, 0.0, 0.0]
    a = prepare_arrays(t, pose, u, dt_s=0.05)
    b = prepare_grid(t, pose, u, "pwm", dt_s=0.05)
    np.testing.assert_array_equal(a.t_meas, b.row_t)
    np.testing.assert_array_equal(a.u_grid, b.u)
    np.testing.assert_array_equal(a.t_grid, b.t)
    assert a.counts == b.counts


def test_the_identification_core_reads_no_clock():
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    files = sorted((root / "gcs" / "ident").glob("*.py")) + [root / "gcs" / "sysid" / "core.py",
                                                          root / "gcs" / "sysid" / "preprocess.py"]
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(n.split(".")[0] == "time" for n in names), f"{f.name} imports time"


# --- the one k-step predictor ------------------------------------------------------------------

def _grid_commands(n=200, dt=0.05, seed=2):
    from rover_model.vehicle import load_vehicle
    p = load_vehicle("dcsc_rover")
    rng = np.random.default_rng(seed)
    k = np.repeat(np.arange(n // 5 + 1), 5)[:n]
    u = np.stack([1500 + rng.uniform(-300, 300, k.max() + 1)[k],
                  1500 + rng.uniform(80, 300, k.max() + 1)[k]], axis=1)
    return p, np.arange(n) * dt, u, dt


def test_applied_commands_give_the_effects_targets():
    from gcs.ident.predict import EffectSet, applied_commands
    from rover_model.dynamics import actuator_targets
    from rover_model.effects import Effects
    p, t, u, dt = _grid_commands()
    e = Effects(delta_max_rad=0.2, offset_rad=0.03, deadband_us=40.0, rate_per_s=0.01)
    ua, rest = applied_commands(t, u, dt, p, EffectSet.of(e))
    d0, w0 = actuator_targets(ua[0, :, 0], ua[0, :, 1], p)
    d1, w1 = actuator_targets(u[:, 0], u[:, 1], p, e, t)
    np.testing.assert_allclose(d0, d1, atol=1e-12)
    np.testing.assert_allclose(w0, w1, atol=1e-9)
    e = Effects(delta_left_max_rad=0.15, delta_right_max_rad=0.25, trim_offset_rad=-0.02)
    ua, _ = applied_commands(t, u, dt, p, EffectSet.of(e))
    d0, _ = actuator_targets(ua[0, :, 0], ua[0, :, 1], p)
    d1, _ = actuator_targets(u[:, 0], u[:, 1], p, e, t)
    np.testing.assert_allclose(d0, d1, atol=1e-12)
    # the latency: whole steps shift the commands, the rest stays with the integrator
    ua, rest = applied_commands(t, u, dt, p, EffectSet(delay_s=0.12))
    np.testing.assert_array_equal(ua[0, 10], u[8])
    assert rest == pytest.approx(0.02)
    # an early pose stream shifts the commands the other way (the delays add)
    ua, rest = applied_commands(t, u, dt, p, EffectSet(delay_s=0.12, pose_lag_s=-0.2))
    np.testing.assert_array_equal(ua[0, 8], u[10])
    assert rest == pytest.approx(0.02)
    # the body effects go to the integrator, the throttle lag stays in the commands
    e = Effects(mu_front=0.5, mu_rear=0.4, shape_c=1.5, v_free_mps=2.0, lag_s=0.1, force_n=1.2)
    st = EffectSet.of(e).structural(0.0)
    assert (st.mu_front, st.mu_rear, st.shape_c, st.v_free_mps, st.lag_s, st.force_n) == \
        (0.5, 0.4, 1.5, 2.0, 0.0, 1.2)


@pytest.mark.parametrize("rate", [0.0, 0.8])
def test_predictor_windows_follow_a_full_run_and_batch_like_single_runs(rate):
    from gcs.ident.predict import EffectSet, actuator_history, applied_commands, predict_windows
    from rover_model.dynamics import simulate_grid
    p, t, u, dt = _grid_commands()
    eff = EffectSet(delay_s=0.07, offset_rad=0.02, rate_rad_s=rate)
    ua, rest = applied_commands(t, u, dt, p, eff)
    _, st0 = actuator_history(ua, dt, p, eff, rest, np.zeros(1), [0])
    x0 = np.zeros(8)
    x0[7] = st0[0, 0]
    full = simulate_grid(x0, ua[0], dt, p, eff.structural(rest), 0.0, n_substeps=4,
                         command_transients=True)
    starts = np.array([40, 120])
    pred = predict_windows(t, u, dt, p, eff, starts, 30, full[starts, :6][None], np.zeros(1))[0]
    for i, s in enumerate(starts):
        assert np.abs(pred[i] - full[s:s + 31, :3]).max() < 1e-3
        # the actuators at the window start are the full run's (the slew remembers its start)
        _, st = actuator_history(ua, dt, p, eff, rest, np.zeros(1), [s])
        assert st[0, 0] == pytest.approx(full[s, 7], abs=1e-9)
    # three parameter sets in one call equal three calls
    k = np.array([[0.0008], [0.0009], [0.00075]])
    off = np.array([[0.0], [0.02], [-0.01]])
    body = np.broadcast_to(full[starts, :6], (3, 2, 6))
    batch = predict_windows(t, u, dt, p.replace(K_delta=k), EffectSet(offset_rad=off), starts, 30,
                            body, np.zeros(3))
    for b in range(3):
        one = predict_windows(t, u, dt, p.replace(K_delta=float(k[b, 0])),
                              EffectSet(offset_rad=float(off[b, 0])), starts, 30, body[b:b + 1],
                              np.zeros(1))[0]
        np.testing.assert_allclose(batch[b], one, atol=1e-9)

