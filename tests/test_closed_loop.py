"""The closed loop of thesis Fig. 3.1: truth feedback, disturbances, observers, batching."""
import numpy as np
import pytest

from gcs.closed_loop import Observer, TrialGroup, run_closed_loop
from gcs.controllers import controller_params
from gcs.paths import make_path
from mocap_bridge.disturbances import load_disturbance
from rover_model.vehicle import load_vehicle

VEH = load_vehicle()
SHORT = make_path("sine:amplitude=0.5,wavelength=6,length=6")


@pytest.mark.parametrize("name", ["pure_pursuit", "stanley", "stanley_robust"])
def test_truth_feedback_tracks_and_stops_at_the_end(name):
    r = run_closed_loop(SHORT, [TrialGroup(name, 1)], VEH, max_duration_s=40)
    assert r.finished[0]
    n = r.n_steps[0]
    assert 6.0 / 0.45 < n * 0.1 < 30  # drove the ~7 m at about 0.4 m/s
    assert r.rmse("lateral_m")[0] < 0.02
    assert np.all(np.isnan(r.lateral_m[0, n + 1:]))
    assert np.all((r.steer_pwm[0, :n] >= 1100) & (r.steer_pwm[0, :n] <= 1900))
    # the true speed settles near v_ref
    v = r.truth[0, 30:n, 3]
    assert abs(np.median(v) - 0.4) < 0.03


def test_closed_path_runs_for_the_duration():
    c = make_path("circle:radius=1.5")
    r = run_closed_loop(c, [TrialGroup("stanley", 2)], VEH, max_duration_s=20)
    assert not r.finished.any() and np.all(r.n_steps == 200)
    assert np.all(r.rmse("lateral_m") < 0.05)


def test_batch_matches_single_runs_and_seeds_pair():
    d = load_disturbance("outliers")
    g = [TrialGroup("stanley", 3, None, d, seed=5), TrialGroup("pure_pursuit", 2, None, d, seed=6)]
    both = run_closed_loop(SHORT, g, VEH, max_duration_s=30)
    one = run_closed_loop(SHORT, g[:1], VEH, max_duration_s=30)
    assert np.allclose(both.lateral_m[:3], one.lateral_m, equal_nan=True)
    assert np.array_equal(both.group, [0, 0, 0, 1, 1])
    assert both.outlier[:3].any()  # 5 % outliers over ~200 samples x 3 trials


def test_raw_observation_feedback_sees_the_disturbance():
    d = load_disturbance("gaussian")
    r = run_closed_loop(SHORT, [TrialGroup("stanley", 2, None, d, seed=1)], VEH,
                        max_duration_s=30)
    e = r.observation[..., :2] - r.pose[..., :2]
    std = np.nanstd(e)
    assert 0.02 < std < 0.045  # R = 1e-3 -> 0.032 m
    assert np.allclose(r.estimate, r.observation, equal_nan=True)


def test_packet_loss_holds_and_delivers_stale_frames():
    d = load_disturbance("packet_loss").replace(loss_prob=0.2)
    r = run_closed_loop(SHORT, [TrialGroup("stanley", 2, None, d, seed=2)], VEH,
                        max_duration_s=30)
    lost = np.isnan(r.observation[..., 0]) & ~np.isnan(r.pose[..., 0])
    assert lost.any() and r.stale.any()
    assert np.all(np.isfinite(r.estimate[~np.isnan(r.pose[..., 0])]))


def test_process_noise_changes_the_truth():
    a = run_closed_loop(SHORT, [TrialGroup("stanley", 1, seed=3)], VEH, max_duration_s=10)
    b = run_closed_loop(SHORT, [TrialGroup("stanley", 1, seed=3)], VEH, max_duration_s=10,
                        process_noise_var=[1e-5, 1e-5, 1e-5])
    assert not np.allclose(a.truth[0, 50, :2], b.truth[0, 50, :2])


def test_with_a_registered_filter():
    registry = pytest.importorskip("filters.registry")
    obs = Observer(registry.get("ekf"), registry.default_params("ekf"), np.eye(3) * 1e-4,
                   name="ekf")
    d = load_disturbance("outliers")
    r = run_closed_loop(SHORT, [TrialGroup("stanley", 3, None, d, observer=obs, seed=4),
                                TrialGroup("stanley", 3, None, d, seed=4)], VEH,
                        max_duration_s=30, process_noise_var=[1e-5] * 3)
    assert r.finished.all()
    est_err = r.rmse("estimate_xy")
    assert np.all(np.isfinite(est_err)) and np.all(est_err < 0.2)
    assert np.isfinite(r.q_norm[:3, 1:int(r.n_steps.min())]).all()
    assert np.isnan(r.q_norm[3:]).all()  # the raw-feedback group has no observer
    assert np.all(r.rmse("lateral_m")[:3] < 0.05)


def test_custom_controller_params_and_bad_inputs():
    p = controller_params("pure_pursuit", VEH, lookahead_m=0.5)
    r = run_closed_loop(SHORT, [TrialGroup("pure_pursuit", 1, p)], VEH, max_duration_s=40)
    assert r.finished[0]
    with pytest.raises(ValueError):
        run_closed_loop(SHORT, [], VEH)
    with pytest.raises(Exception):
        run_closed_loop(SHORT, [TrialGroup("mpc", 1)], VEH)
