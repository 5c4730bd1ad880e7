"""The DART authors' published model (`gcs.diagnose.dart_reference`): its parameters load from
`dart_authors.yaml`, it moves like the car it describes, its integration has converged, and on a
log it generated itself the diagnosis's held-out scoring finds no error (sub-second to a few
seconds)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import brentq

from gcs.diagnose import bench_dart as B
from gcs.diagnose import dart_reference as R
from gcs.diagnose.data import prepare
from rover_common.config import ConfigError


@pytest.fixture(scope="module")
def p() -> R.ReferenceParams:
    return B.reference_params(B.load_authors())


def _run(p, steer, throttle, duration_s, dt_s=0.01, x0=None, n_sub=R.SUBSTEPS):
    n = int(round(duration_s / dt_s))
    u = np.column_stack([np.broadcast_to(steer, n), np.broadcast_to(throttle, n)]).astype(float)
    lag = R.lagged_commands(u, dt_s, p, n_sub)
    s0 = np.zeros((1, 6)) if x0 is None else np.asarray(x0, float)[None]
    return R.simulate(s0, np.array([0]), n, lag, dt_s, p, n_sub)[0]


def test_params_load_and_bad_keys_are_named(p):
    assert p.motor_gain_n == pytest.approx(25.358, abs=1e-3) and p.throttle_deadband == pytest.approx(0.1638, abs=1e-4)
    assert p.marker_ahead_of_cog_m == pytest.approx(0.0220, abs=5e-4)   # the authors' l_COM
    a = B.load_authors()
    with pytest.raises(ConfigError, match="unknown key 'motor_gain'"):
        B.reference_params({**a, "model": {**a["model"], "motor_gain": 1.0}})
    with pytest.raises(ConfigError, match="missing required key 'steer_lag_s'"):
        B.reference_params({**a, "model": {k: v for k, v in a["model"].items() if k != "steer_lag_s"}})
    with pytest.raises(ConfigError, match="throttle_lag_s: must be > 0"):
        B.reference_params({**a, "model": {**a["model"], "throttle_lag_s": 0.0}})


def test_straight_run_settles_where_the_motor_meets_the_friction(p):
    # steering at the map's zero: the car runs straight and settles where the forces balance
    s = _run(p, -p.steer_offset, 0.4, 20.0, dt_s=0.05)
    v_eq = brentq(lambda v: float(R.longitudinal_force_n(np.array(v), 0.4, 0.0, p)), 0.01, 10.0)
    assert 1.0 < v_eq < 5.0
    assert s[-1, 3] == pytest.approx(v_eq, rel=1e-3)
    assert abs(s[-1, 4]) < 1e-6 and abs(s[-1, 5]) < 1e-6
    # below the dead band the car stays at rest (within the few mm/s the smoothed switches of the
    # motor and of the friction leave)
    assert abs(_run(p, -p.steer_offset, 0.9 * p.throttle_deadband, 5.0, dt_s=0.05)[-1, 3]) < 5e-3


def test_positive_steering_turns_left_and_the_map_is_asymmetric(p):
    left = _run(p, 0.5, 0.35, 6.0, dt_s=0.05)
    right = _run(p, -0.5, 0.35, 6.0, dt_s=0.05)
    assert left[-1, 5] > 0.3 and right[-1, 5] < -0.3
    big = R.steering_angle_rad(np.array([5.0, -5.0]), p)
    assert big[0] == pytest.approx(p.steer_limit_left_rad, rel=1e-3)
    assert big[1] == pytest.approx(-p.steer_limit_right_rad, rel=1e-3)


def test_halving_the_substep_moves_a_two_second_turn_by_under_a_millimetre(p):
    x0 = [0.0, 0.0, 0.0, 1.5, 0.0, 0.0]
    a = _run(p, 0.6, 0.5, 2.0, dt_s=0.05, x0=x0)
    b = _run(p, 0.6, 0.5, 2.0, dt_s=0.05, x0=x0, n_sub=2 * R.SUBSTEPS)
    assert np.abs(a[:, :2] - b[:, :2]).max() < 1e-3


def test_pose_and_state_transforms_invert(p):
    rng = np.random.default_rng(3)
    s = rng.normal(size=(20, 6))
    pose = R.to_pose(s, p)
    f, l_ = p.marker_ahead_of_cog_m, p.marker_left_m
    # the marker's velocity in the body frame: v + r x (f, l)
    est = np.column_stack([pose, s[:, 3] - s[:, 5] * l_, s[:, 4] + s[:, 5] * f, s[:, 5]])
    np.testing.assert_allclose(R.from_pose_state(est, p), s, atol=1e-12)


def _self_log(p, duration_s=24.0, dt_s=0.01, seed=0):
    """Poses of the model's own Vicon point under 10 Hz held commands (a throttle ramp and
    steering steps), with 1 mm of pose noise."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_s))
    t = np.arange(n + 1) * dt_s
    k = np.arange(n) // 10
    steer = np.where((k // 20) % 2 == 0, 0.4, -0.5) * (k > 10)
    throttle = 0.2 + 0.2 * (1 + np.sin(0.05 * k)) / 2
    u = np.column_stack([steer, throttle])
    lag = R.lagged_commands(u, dt_s, p)
    s = R.simulate(np.zeros((1, 6)), np.array([0]), n, lag, dt_s, p)[0]
    pose = R.to_pose(s, p)
    pose[:, :2] += rng.normal(0.0, 1e-3, (n + 1, 2))
    return prepare(t, pose, np.vstack([u, u[-1:]]), units="normalized")


@pytest.mark.heavy
def test_a_log_of_the_model_itself_scores_near_zero_and_an_ablation_does_not(p):
    g = _self_log(p)
    r = R.score_log(g, p, ablations=("steering_drag", "motor_falloff"))
    assert r["windows"] >= 60
    assert r["rmse_xy"] < 0.005, r
    assert r["ablations"]["steering_drag"]["rmse_xy"] > 3 * r["rmse_xy"]
    assert r["ablations"]["motor_falloff"]["rmse_xy"] > 3 * r["rmse_xy"]


def test_every_ablation_changes_the_model(p):
    for name in R.ABLATIONS:
        q = R.ablated(p, name)
        assert q != p, name
        assert dataclasses.replace(q) == q


def test_reference_rows_put_the_authors_model_beside_our_pairs():
    refs = [{"log": "free", "rmse_xy": 0.3, "ablations": {"marker": {"rmse_xy": 0.31}}},
            {"log": "steering", "rmse_xy": 0.15, "ablations": {"marker": {"rmse_xy": 0.16}}}]
    pairs = [{"ident": "steering", "validate": "free", "before_rmse_xy": 0.6, "after_rmse_xy": 0.5},
             {"ident": "free", "validate": "steering", "before_rmse_xy": 0.3, "after_rmse_xy": 0.3}]
    rows = B.reference_rows(refs, pairs)
    assert [(r["log"], r["ident"]) for r in rows] == [("free", "steering"), ("steering", "free")]
    assert [r["authors_model_shrink_pct"] for r in rows] == [pytest.approx(50.0), pytest.approx(50.0)]
    s = B.reference_summary(rows)
    assert s["median_shrink_pct"] == pytest.approx(50.0) and "not a target" in s["text"]
    assert B.reference_summary([]) is None
    assert B.reference_rows(refs, [])[0]["ident"] is None
    ab = B.reference_ablations(refs)
    assert ab == [{"term": "marker", "what": R.ABLATIONS["marker"][0], "free": 0.31, "steering": 0.16}]


def test_catalogue_entries_reproduce_the_authors_steering_map_tyre_slopes_and_motor(p):
    # the mapping is what `bench dart` holds in our integrator; each entry must act like the
    # authors' term it stands for, through our own model functions
    from rover_model.dynamics_ref import actuator_targets, axle_stiffness
    from rover_model.effects import effects_from_mapping
    from rover_model.vehicle import load_vehicle

    cat = R.catalogue_effects(p)
    eff = effects_from_mapping(cat)
    slope = p.steer_map_slope_rad
    veh = dataclasses.replace(load_vehicle("dart_jetracer"), K_delta=slope, steer_trim=0.0)
    s = np.concatenate([np.linspace(-1.0, -0.1, 50), np.linspace(0.1, 1.0, 50)])
    ours, _ = actuator_targets(s, np.zeros_like(s), veh, eff)
    theirs = R.steering_angle_rad(s, p)
    # one K_delta serves the two sides' slightly different slopes; without the trim offset, or
    # with it turned the wrong way, the maps differ by two to four times this bound
    assert np.max(np.abs(ours - theirs)) < 0.008
    assert ours.max() < p.steer_limit_left_rad and ours.min() > -p.steer_limit_right_rad
    # the axles' zero-slip slopes from one C_alpha and rear_bias
    kf, kr = R.axle_stiffness_n_per_rad(p)
    assert axle_stiffness(0.5 * (kf + kr), cat["tire_balance"]["rear_bias"]) == pytest.approx((kf, kr))
    # each axle's whole magic-formula curve, its own shape factor too, through our tyre function
    from rover_model.dynamics_ref import _pacejka

    cat_veh = R.catalogue_vehicle(load_vehicle("dart_jetracer"), p)
    alpha = np.linspace(-0.6, 0.6, 121)
    f_yf, f_yr = _pacejka(alpha, alpha, None, None, cat_veh, eff, np)
    want_f = -R._axle_force(alpha, p.mass_front_kg, p.front_peak, p.front_shape, p.front_stiffness_per_rad, False)
    want_r = -R._axle_force(alpha, p.mass_rear_kg, p.rear_peak, p.rear_shape, p.rear_stiffness_per_rad, False)
    np.testing.assert_allclose(f_yf, want_f, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(f_yr, want_r, rtol=1e-3, atol=1e-3)
    # the motor force (their a_m - b_m vx) vanishes at the fall-off speed; the dead band is theirs
    v_free = cat["drivetrain"]["v_free_mps"]
    assert p.motor_gain_n - p.motor_falloff_n_s_per_m * v_free == pytest.approx(0.0, abs=1e-9)
    assert cat["throttle_deadband"]["deadband_us"] == p.throttle_deadband
    assert cat["marker_offset"] == {"forward_m": p.marker_ahead_of_cog_m, "left_m": p.marker_left_m}
