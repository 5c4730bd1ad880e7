"""Pre-processing of pose logs for identification: counts of what it rejects (thesis 4.1.2)."""
from __future__ import annotations

import numpy as np

from gcs.sysid.preprocess import prepare_arrays, robust_unwrap
from gcs.sysid.synthetic import make_log


def test_rejects_duplicates_stale_and_outliers():
    lg = make_log(seed=3, duration_s=40.0)
    prep = prepare_arrays(lg.t, lg.pose, lg.u)
    c = prep.counts
    assert c["rows"] == lg.t.size
    assert c["duplicate"] == int(np.sum(np.diff(lg.t) == 0))
    assert c["gaps"] >= 1
    # most drawn outliers are found (the small ones are indistinguishable from noise)
    assert c["outlier"] >= 0.7 * lg.n_outliers
    assert c["outlier"] <= lg.n_outliers + 0.002 * lg.t.size + 3
    # no kept measurement is far from the truth pose (outliers and stale frames gone)
    truth_t = np.arange(lg.truth_pose.shape[0]) * 0.02
    tx = np.interp(prep.t_meas + prep.t_origin, truth_t, lg.truth_pose[:, 0])
    ty = np.interp(prep.t_meas + prep.t_origin, truth_t, lg.truth_pose[:, 1])
    err = np.hypot(prep.pose_meas[:, 0] - tx, prep.pose_meas[:, 1] - ty)
    assert np.quantile(err, 0.999) < 0.25
    # the measured noise level is the one injected (std sqrt(1e-3) = 3.2 cm)
    assert np.allclose(prep.noise_std, np.sqrt(1e-3), rtol=0.25)
    # the grid is regular and the commands are held on it
    assert np.allclose(np.diff(prep.t_grid), prep.dt_s)
    assert prep.u_grid.shape == (prep.t_grid.size, 2)


def test_stale_frame_after_gap_is_dropped():
    t = np.arange(300) * 0.02
    pose = np.stack([0.4 * t, 0.0 * t, 0.0 * t], axis=1)
    u = np.full((300, 2), 1500.0)
    keep = np.ones(300, bool)
    keep[100:130] = False            # 0.6 s lost
    pose_obs = pose.copy()
    pose_obs[130] = pose[100]        # stored pre-loss frame delivered at reconnection
    prep = prepare_arrays(t[keep], pose_obs[keep], u[keep])
    assert prep.counts["stale_after_gap"] == 1
    assert not np.any(np.isclose(prep.t_meas, t[130] - t[0]))


def test_exact_repeats_are_stale():
    rng = np.random.default_rng(0)
    t = np.arange(200) * 0.02
    pose = np.stack([t, np.sin(t), 0.1 * t], axis=1) + rng.normal(0, 1e-3, (200, 3))
    pose[50] = pose[49]
    pose[51] = pose[49]
    prep = prepare_arrays(t, pose, np.zeros((200, 2)) + 1500)
    assert prep.counts["stale_repeat"] == 2


def test_robust_unwrap_ignores_a_wild_sample():
    yaw = np.linspace(0, 12, 400)
    wrapped = np.arctan2(np.sin(yaw), np.cos(yaw))
    wrapped[137] = wrapped[137] + 3.0   # one outlier near a half turn
    un = robust_unwrap(np.arctan2(np.sin(wrapped), np.cos(wrapped)))
    ok = np.ones(400, bool)
    ok[137] = False
    assert np.allclose(un[ok], yaw[ok], atol=1e-9)
