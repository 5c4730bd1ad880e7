"""The diagnosis's batched window predictor against the core integrator (rover_model.dynamics)."""
import math

import numpy as np
import pytest

from gcs.diagnose import data, model
from gcs.diagnose.data import GridLog
from rover_model.dynamics import observe_pose, simulate_grid
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import load_vehicle

P = load_vehicle()
DT = 0.05


def _commands(n, rng):
    k = np.repeat(np.arange(n // 4 + 1), 4)[:n]
    steer = 1500 + rng.uniform(-380, 380, size=k.max() + 1)[k]
    thr = 1500 + rng.uniform(60, 300, size=k.max() + 1)[k]
    return np.stack([steer, thr], axis=1)


def _truth_grid(effects, n=160, seed=0):
    rng = np.random.default_rng(seed)
    u = _commands(n, rng)
    states = simulate_grid(np.zeros(8), u, DT, P, effects, 0.0)
    k = int(round(-effects.pose_lag_s / DT))  # early stamps by whole steps: row j shows j + k
    states = states[k:]
    pose = observe_pose(states, effects)[:n]
    est = np.concatenate([pose, states[:n, 3:6]], axis=1)
    if effects.forward_m or effects.left_m:
        # the data-derived state is that of the measured point
        f, l_ = effects.forward_m, effects.left_m
        est[:, 3] = states[:n, 3] - states[:n, 5] * l_
        est[:, 4] = states[:n, 4] + states[:n, 5] * f
    g = GridLog(np.arange(n) * DT, pose, u, est, DT, "pwm", np.zeros(3))
    return g, states


def _values(effects):
    v = {}
    if effects.delay_s:
        v["delay_s"] = effects.delay_s
    if effects.rate_rad_s:
        v["inv_rate"] = 1 / effects.rate_rad_s
    if effects.delta_max_rad:
        v["inv_dmax"] = 1 / effects.delta_max_rad
    if effects.offset_rad:
        v["offset_rad"] = effects.offset_rad
    if effects.deadband_us:
        v["deadband"] = effects.deadband_us
    if effects.rate_per_s:
        v["sag_per_s"] = effects.rate_per_s
    if effects.force_max_n:
        v["inv_fmax"] = 1 / effects.force_max_n
    if effects.forward_m or effects.left_m:
        v["forward_m"], v["left_m"] = effects.forward_m, effects.left_m
    inv = {"delta_left_max_rad": "inv_left", "delta_right_max_rad": "inv_right",
           "mu_front": "inv_mu_front", "mu_rear": "inv_mu_rear", "v_free_mps": "inv_vfree"}
    for k, ki in inv.items():
        if getattr(effects, k):
            v[ki] = 1 / getattr(effects, k)
    for k in ("trim_offset_rad", "lag_s", "pose_lag_s", "force_n"):
        if getattr(effects, k):
            v[k] = getattr(effects, k)
    if effects.mu_front or effects.mu_rear:   # a held magic formula's own shape factors
        for k, ki in model.HELD_INTERNAL["tire_pacejka"].items():
            v[ki] = getattr(effects, k)
    return {k: np.array([x]) for k, x in v.items()}


@pytest.mark.parametrize("kw", [
    {}, {"delay_s": 0.13}, {"rate_rad_s": 0.9}, {"delta_max_rad": 0.2}, {"offset_rad": 0.04},
    {"deadband_us": 50.0}, {"rate_per_s": 0.01}, {"force_max_n": 0.3},
    {"forward_m": 0.1, "left_m": -0.03}, {"delay_s": 0.07, "rate_rad_s": 1.5},
    {"delta_left_max_rad": 0.15, "delta_right_max_rad": 0.25, "trim_offset_rad": -0.02},
    {"mu_front": 0.015, "mu_rear": 0.008, "shape_c": model.PACEJKA_SHAPE_C},
    {"mu_front": 0.015, "mu_rear": 0.008, "shape_c": 0.85, "curvature_e": -0.3, "shape_c_rear": 1.2},
    {"lag_s": 0.15}, {"v_free_mps": 0.5}, {"lag_s": 0.1, "delay_s": 0.1},
    {"pose_lag_s": -0.1}, {"force_n": 3.0},
])
def test_windows_match_core_integrator(kw):
    eff = NO_EFFECTS.replace(**kw)
    g, states = _truth_grid(eff)
    starts = np.array([60, 100])  # past the latency
    pred = model.predict_windows(P, _values(eff), g, starts, 40)[0]
    for i, s in enumerate(starts):
        ref = observe_pose(states[s:s + 41], eff)
        err = np.hypot(pred[i, :, 0] - ref[:, 0], pred[i, :, 1] - ref[:, 1])
        # wheel speed and steering start from the command history: same model, so ~exact
        assert err.max() < 2e-3, (kw, err.max())
        assert np.abs(pred[i, :, 2] - ref[:, 2]).max() < 5e-3


def test_batched_parameter_sets_equal_single_runs():
    g, _ = _truth_grid(NO_EFFECTS, seed=3)
    starts = np.array([50, 90])
    vals = {"C_alpha": np.array([5.1, 6.0, 4.0]), "K_omega": np.array([0.16, 0.17, 0.15]),
            "delay_s": np.array([0.0, 0.0, 0.1])}
    batch = model.predict_windows(P, vals, g, starts, 20)
    for b in range(3):
        one = model.predict_windows(P, {k: v[b:b + 1] for k, v in vals.items()}, g, starts, 20)[0]
        np.testing.assert_allclose(batch[b], one, atol=1e-9)


def test_prepare_rejects_outliers_gaps_and_stale_frames():
    rng = np.random.default_rng(5)
    n = 1500
    t = np.arange(n) * 0.02
    pose = np.stack([0.4 * t, 0.1 * np.sin(t), 0.05 * t], axis=1)
    clean = pose.copy()
    pose = pose + rng.normal(0, 1e-3, size=pose.shape)
    pose[100] += [0.3, -0.2, 0.5]                  # outlier
    t = np.concatenate([t[:400], t[420:]])         # 0.4 s loss
    pose = np.concatenate([pose[:400], pose[420:]])
    clean = np.concatenate([clean[:400], clean[420:]])
    pose[400] = pose[399]                          # stale frame at reconnection
    pose[700, :] = np.nan                          # NaN row
    t = np.insert(t, 800, t[800])                  # duplicate stamp
    pose = np.insert(pose, 800, pose[800] + 5.0, axis=0)
    clean = np.insert(clean, 800, clean[800], axis=0)
    u = np.tile([1500.0, 1600.0], (t.size, 1))
    g = data.prepare(t, pose, u, "pwm")
    ok = np.isfinite(g.pose).all(axis=1)
    ref = np.stack([np.interp(g.t, t, clean[:, j]) for j in range(3)], axis=1)
    assert np.abs(g.pose[ok] - ref[ok]).max() < 0.01
    assert g.counts["outlier"] >= 1 and g.counts["stale"] >= 1 and g.counts["nan"] == 1
    assert g.counts["duplicate"] == 1
    assert 5e-4 < g.noise_std[0] < 2e-3
    # speed estimate from the local fits
    okk = np.isfinite(g.est).all(axis=1)
    speed = np.hypot(g.est[okk, 3], g.est[okk, 4])
    true = np.hypot(0.4, 0.1 * np.cos(g.t[okk]))
    assert np.median(np.abs(speed - true)) < 0.005


def test_step_average_commands_have_no_half_step_delay():
    t = np.arange(0, 10, 0.02)
    steer = np.where(t >= 3.01, 1600.0, 1500.0)
    u = np.stack([steer, np.full_like(t, 1550.0)], axis=1)
    pose = np.stack([t * 0.1, t * 0, t * 0], axis=1)
    g = data.prepare(t, pose, u, "pwm", dt_s=0.05)
    # integral of the steering command is preserved by the step averages
    np.testing.assert_allclose(np.sum(g.u[:, 0] - 1500) * 0.05, 100 * (g.t[-1] + 0.05 - t[steer > 1500][0]), rtol=1e-6)
    assert g.u[60, 0] == pytest.approx(1500 + 100 * 0.6)  # the step straddling the switch


def test_a_fit_goes_on_when_a_jacobian_step_diverges():
    """A step whose simulation diverges has no derivative: the fit holds that parameter for
    the iteration instead of failing ("array must not contain infs or NaNs")."""
    import dataclasses

    from gcs.diagnose import fit as F
    from rover_model.vehicle import SYSID_PARAMS

    g, _ = _truth_grid(NO_EFFECTS, seed=4)
    c_limit = P.C_alpha * 1.0005   # the forward step of C_alpha from the truth crosses it

    @dataclasses.dataclass
    class Diverging(F.Windows):
        def predict(self, base, vals, b):
            pred = super().predict(base, vals, b)
            pred[np.broadcast_to(vals["C_alpha"], (b,)) > c_limit] = np.nan
            return pred

    w = Diverging(g, np.array([40, 80, 110]), 30)
    specs = F.nominal_specs(P, SYSID_PARAMS)
    start = {k: float(getattr(P, k)) for k in SYSID_PARAMS}
    start["K_omega"] *= 1.05
    fr = F.fit(P, specs, [w], start, max_nfev=6)
    assert np.isfinite(fr.cost) and fr.values["C_alpha"] <= c_limit
    assert abs(fr.values["K_omega"] / P.K_omega - 1) < 0.01   # the other parameters still move (from 5 % off)


def test_cluster_covariance_covers_the_truth_where_residuals_correlate_within_windows():
    """Linear least squares with errors shared within clusters (a window's accumulated
    error): the sandwich's 95 % intervals cover the true slope about 95 % of the time, the
    s^2 (J'J)^-1 ones that take every residual for independent far less; with independent
    errors the two agree."""
    from gcs.diagnose.fit import cluster_covariance, window_clusters

    rng = np.random.default_rng(7)
    n_c, per = 60, 20
    cl = np.repeat(np.arange(n_c), per)
    hit_s = hit_n = 0
    trials = 400
    for _ in range(trials):
        x = np.c_[np.ones(n_c * per), np.repeat(rng.normal(size=n_c), per) + 0.3 * rng.normal(size=n_c * per)]
        e = np.repeat(rng.normal(size=n_c), per) + 0.3 * rng.normal(size=n_c * per)   # mostly shared
        y = x @ np.array([1.0, 2.0]) + e
        b, *_ = np.linalg.lstsq(x, y, rcond=None)
        r = y - x @ b
        se_s = np.sqrt(cluster_covariance(x, r, cl)[1, 1])
        se_n = np.sqrt(r @ r / (r.size - 2) * np.linalg.inv(x.T @ x)[1, 1])
        hit_s += abs(b[1] - 2.0) < 1.96 * se_s
        hit_n += abs(b[1] - 2.0) < 1.96 * se_n
    # (a few points below 95 % with 60 clusters: the sandwich's small-sample bias)
    assert 0.88 <= hit_s / trials <= 0.98 and hit_n / trials < 0.6
    # independent errors, one row a cluster: the plain formula's size
    x = np.c_[np.ones(2000), rng.normal(size=2000)]
    y = x @ np.array([1.0, 2.0]) + rng.normal(size=2000)
    b, *_ = np.linalg.lstsq(x, y, rcond=None)
    r = y - x @ b
    v_s = cluster_covariance(x, r, np.arange(2000))[1, 1]
    v_n = r @ r / 1998 * np.linalg.inv(x.T @ x)[1, 1]
    assert v_s == pytest.approx(v_n, rel=0.15)
    # prior rows (-1) count in J'J only; windows block by one window length of starts
    xp = np.r_[x, [[0.0, 10.0]]]
    rp = np.r_[r, 5.0]
    assert cluster_covariance(xp, rp, np.r_[np.arange(2000), -1])[1, 1] < v_s
    assert window_clusters(np.array([3, 10, 20, 24, 45]), 20).tolist() == [0, 0, 0, 1, 2]


def test_fit_result_names_the_parameters_at_a_bound_of_their_range():
    from gcs.diagnose.fit import FitResult, ParamSpec

    specs = [ParamSpec("a", "log", 1.0, -1.0, 1.0), ParamSpec("b", "lin", 1.0, 0.5, 2.0),
             ParamSpec("c", "log", 1.0, -1.0, 1.0)]
    r = FitResult({"a": math.exp(1.0), "b": 1.2, "c": math.exp(-1.0 + 1e-6)}, {}, 0.0, 1, specs)
    assert r.at_bound() == ["a", "c"]
