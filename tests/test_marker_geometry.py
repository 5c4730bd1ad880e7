"""`gcs.ident.marker_geometry`: the mocap point's distance ahead of the rear axle and the pose
heading's offset, from the poses of our own simulator with known geometry."""
import numpy as np
import pytest

from gcs.diagnose.synth import generate
from gcs.ident.marker_geometry import marker_geometry
from gcs.ident.prepare import prepare
from mocap_bridge.disturbances import DisturbanceConfig
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import load_vehicle

VEHICLE = load_vehicle("dart_jetracer").replace(C_alpha=40.0)   # tyres nearer the real car's (about 70 N/rad)
MOCAP = DisturbanceConfig(noise_var=(1e-6, 1e-6, 1e-6), outlier_prob=0.005, outlier_var=(1e-2, 1e-2, 1e-2))


def _logs(rng, forward_m, left_m, yaw_offset_rad, n_logs=2, duration_s=60.0, vehicle=VEHICLE):
    """Prepared random drives of the DART car whose pose is a point `forward_m` ahead of
    the CoG and `left_m` to its left, heading turned by `yaw_offset_rad` (pose = car - offset)."""
    eff = NO_EFFECTS.replace(forward_m=forward_m, left_m=left_m)
    out = []
    for _ in range(n_logs):
        lg = generate(vehicle, eff, duration_s, rng, log_rate_hz=100.0, disturbance=MOCAP, nominal_spread=0.0)
        pose = lg.pose.copy()
        pose[:, 2] -= yaw_offset_rad
        out.append(prepare(lg.t, pose, lg.u, "normalized", dt_s=0.02))
    return out


@pytest.mark.heavy
def test_the_intervals_cover_the_point_and_the_heading_offset():
    hits_a = hits_e = 0
    err_a, err_e = [], []
    n = 12
    for seed in range(n):
        rng = np.random.default_rng(500 + seed)
        fwd, left, eps = rng.uniform(-0.05, 0.08), rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)
        g = marker_geometry(_logs(rng, fwd, left, eps), np.random.default_rng(seed))
        ahead = VEHICLE.l_r + fwd
        hits_a += g.ahead_lo_m <= ahead <= g.ahead_hi_m
        hits_e += g.yaw_offset_lo_rad <= eps <= g.yaw_offset_hi_rad
        err_a.append(g.ahead_m - ahead)
        err_e.append(g.yaw_offset_rad - eps)
    assert hits_a >= 0.8 * n and hits_e >= 0.8 * n, (hits_a, hits_e, err_a, err_e)
    assert np.max(np.abs(err_a)) < 3e-3 and np.max(np.abs(err_e)) < 1e-3, (err_a, err_e)


def test_the_rear_slip_coefficient_is_the_linear_tyres():
    # steady state: the rear axle carries m l_f / L of the centripetal force, slipping by it over C_alpha
    g = marker_geometry(_logs(np.random.default_rng(3), 0.02, 0.0, 0.0), np.random.default_rng(0))
    k = VEHICLE.m * VEHICLE.l_f / ((VEHICLE.l_f + VEHICLE.l_r) * VEHICLE.C_alpha)
    assert g.rear_slip_lo_s2_per_m <= k <= g.rear_slip_hi_s2_per_m
    assert g.n_logs == 2 and g.n_blocks >= 20


def test_soft_tyres_that_slip_are_refused_not_estimated():
    # the thesis rover's tyres (C_alpha 5 N/rad for 3.7 kg) slip so far in every turn that the
    # kinematics no longer pin the point: an error, not a biased estimate with a narrow interval
    soft = load_vehicle("dcsc_rover")
    logs = []
    for j in range(2):
        lg = generate(soft, NO_EFFECTS, 50.0, np.random.default_rng(140 + j), disturbance=MOCAP, nominal_spread=0.0)
        logs.append(prepare(lg.t, lg.pose, lg.u, "pwm", dt_s=0.02))
    with pytest.raises(ValueError, match="the rear tyres slip too much"):
        marker_geometry(logs, np.random.default_rng(0))


def _circle(speed_mps, yaw_rate_rad_s, duration_s=40.0, rate_hz=100.0):
    t = np.arange(0, duration_s, 1 / rate_hz)
    yaw = yaw_rate_rad_s * t
    rad = speed_mps / yaw_rate_rad_s
    pose = np.stack([rad * np.sin(yaw), rad * (1 - np.cos(yaw)), yaw], axis=1)
    pose += 1e-3 * np.random.default_rng(0).standard_normal(pose.shape)
    return prepare(t, pose, np.zeros((t.size, 2)), "normalized", dt_s=0.02)


def test_one_circle_cannot_separate_the_point_from_the_heading_offset():
    with pytest.raises(ValueError, match="does not vary independently of the speed"):
        marker_geometry([_circle(0.5, 0.5)], np.random.default_rng(0))


def test_too_little_driving_is_a_clear_error():
    with pytest.raises(ValueError, match="blocks"):
        marker_geometry([_circle(0.5, 0.5, duration_s=8.0)], np.random.default_rng(0))
    with pytest.raises(ValueError, match="blocks"):
        marker_geometry([_circle(0.1, 0.5)], np.random.default_rng(0))  # below the speed floor


def test_logs_that_disagree_widen_the_interval_to_their_spread():
    # three drives of one car, the third with its mocap object turned by 20 mrad more: the
    # jackknife over logs widens the pooled interval to the logs' spread
    rng = np.random.default_rng(11)
    same = _logs(rng, 0.02, 0.0, 0.0, n_logs=3)
    turned = same[:2] + _logs(rng, 0.02, 0.0, 0.02, n_logs=1)
    g_same = marker_geometry(same, np.random.default_rng(0))
    g = marker_geometry(turned, np.random.default_rng(0))
    assert g_same.yaw_offset_lo_rad <= 0.0 <= g_same.yaw_offset_hi_rad
    assert g.yaw_offset_hi_rad - g.yaw_offset_lo_rad > 5 * (g_same.yaw_offset_hi_rad - g_same.yaw_offset_lo_rad)
    assert g.yaw_offset_lo_rad <= 0.02 / 3 <= g.yaw_offset_hi_rad
