"""Diagnosis pieces added for robustness: the raw-row noise estimate, the k-step noise floor of a
noise twin, the command-gap mask, and the absolute materiality rule."""
import numpy as np
import pytest

from gcs.diagnose import core, synth
from gcs.diagnose import fit as F
from gcs.diagnose.data import prepare
from mocap_bridge.disturbances import DisturbanceConfig
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import SYSID_PARAMS, load_vehicle

P = load_vehicle()


def _log(seed, var, loss=0.0, duration=40.0):
    rng = np.random.default_rng(seed)
    dist = DisturbanceConfig(name="t", noise_var=(var, var, var), loss_prob=loss, loss_prob_rate_hz=10.0,
                             loss_duration_s=0.3)
    return synth.generate(P, NO_EFFECTS, duration, rng, disturbance=dist, nominal_spread=0.0)


def test_row_noise_estimate_matches_the_injected_noise():
    s = _log(1, 4e-6)
    g = prepare(s.t, s.pose, s.u, "pwm")
    assert g.row_noise_std[0] == pytest.approx(2e-3, rel=0.15)
    assert g.row_noise_std[2] == pytest.approx(2e-3, rel=0.15)


@pytest.mark.heavy
def test_kstep_floor_is_what_the_true_model_scores():
    s = _log(2, 4e-6)
    g = prepare(s.t, s.pose, s.u, "pwm")
    w = core._with_burnin(F.make_windows(g, 2.0, 0.5), 1.0)
    truth = {k: getattr(P, k) for k in SYSID_PARAMS}
    oracle = core.score(P, truth, [w]).rmse_xy
    floor = core.kstep_floor(P, truth, [w], np.random.default_rng(0))
    assert floor > np.sqrt(2) * 2e-3 * 0.9           # at least the pose noise part
    assert floor == pytest.approx(oracle, rel=0.25)


@pytest.mark.heavy
def test_kstep_floor_is_tiny_without_noise():
    # the third differences see only the motion's jerk: a floor far below a millimetre
    s = _log(3, 0.0, duration=30.0)
    g = prepare(s.t, s.pose, s.u, "pwm")
    w = core._with_burnin(F.make_windows(g, 2.0, 0.5), 1.0)
    assert core.kstep_floor(P, {k: getattr(P, k) for k in SYSID_PARAMS}, [w], np.random.default_rng(0)) < 5e-4


@pytest.mark.heavy
def test_windows_mask_what_follows_a_gap_of_the_command_record():
    # rows of lost frames dropped (commands too): no window may score a prediction that rests on
    # the last command held across the gap; it may end there (masked from the gap on)
    s = _log(4, 1e-6)
    # a loss across a command change
    i = np.flatnonzero((s.t > 10.0) & np.any(np.diff(s.u, axis=0, prepend=s.u[:1]) != 0, axis=1))[0]
    t_a, t_b = s.t[i] - 0.25, s.t[i] + 0.25
    keep = ~((s.t > t_a) & (s.t < t_b))
    g = prepare(s.t[keep], s.pose[keep], s.u[keep], "pwm")
    assert g.counts["command_gap_steps"] >= 9
    w = F.make_windows(g, 2.0, 0.05)
    meas = w.measured()
    t_pose = g.t[w.starts[:, None] + np.arange(w.k_steps + 1)[None, :]]
    crosses = (t_pose[:, 0] < t_a) & (t_pose[:, -1] > t_b)
    assert crosses.any()
    assert not np.isfinite(meas[crosses][t_pose[crosses] > t_a + g.dt]).any()
    # at least the first half of every window is recorded
    half = w.k_steps // 2
    assert not any((g.t[a] < t_b) and (g.t[a + half] > t_a + g.dt) for a in w.starts)


@pytest.mark.heavy
def test_a_short_gap_with_the_same_command_on_both_sides_is_a_hold():
    s = _log(5, 1e-6)
    t0 = 12.0
    same = np.flatnonzero((s.t > t0) & np.all(s.u == s.u[np.searchsorted(s.t, t0)], axis=1))
    t_a = s.t[same[0]]
    run = same[(s.t[same] - t_a) < 0.8]
    assert s.t[run[-1]] - t_a > 0.5, "the manoeuvre holds its command for 0.5 s here"
    keep = ~((s.t > t_a + 0.05) & (s.t < t_a + 0.45))
    g = prepare(s.t[keep], s.pose[keep], s.u[keep], "pwm")
    assert g.counts["command_gap_steps"] == 0


def test_removed_error_and_materiality_threshold():
    z = np.zeros(4)
    ref = core.Score(np.full(4, 4e-6), z, np.ones(4), np.zeros((4, 1, 3)))
    new = core.Score(np.full(4, 3e-6), z, np.ones(4), np.zeros((4, 1, 3)))
    assert core.removed_xy(ref, new) == pytest.approx(1e-3)
    assert core.removed_xy(new, ref) == 0.0
    assert core.min_removed(0.0) == core.MIN_REMOVED_M
    assert core.min_removed(0.02) == pytest.approx(core.MIN_REMOVED_FLOOR_FRAC * 0.02)


def test_a_rover_pulling_away_from_rest_is_not_taken_for_moving():
    # the first data-derived state comes 0.6 s in, at 0.26 m/s: reachable from rest, so the
    # wheels start stopped; a log cut from full drive starts in motion
    from gcs.diagnose.model import _moving_at_start

    from rover_model.dynamics import simulate_grid

    dt = 0.01
    u = np.tile([1560.0, 1750.0], (2000, 1))
    pose = simulate_grid(np.zeros(8), u, dt, P)[:2000, :3]
    pose = pose + np.random.default_rng(6).normal(0, 1e-3, pose.shape)
    t = np.arange(2000) * dt
    pose[1:30] = np.nan   # nothing measured over the first 0.3 s but the first row
    g = prepare(t, pose, u, "pwm")
    first = np.flatnonzero(np.isfinite(g.est[:, 3]))[0]
    assert g.t[first] >= 0.25 and g.est[first, 3] > 0.05
    a_max = P.C_sigma / P.m
    assert not _moving_at_start(g, a_max)
    cut = t >= 8.0   # a log that starts in full drive
    g2 = prepare(t[cut], pose[cut], u[cut], "pwm")
    assert g2.est[np.flatnonzero(np.isfinite(g2.est[:, 3]))[0], 3] > 0.2
    assert _moving_at_start(g2, a_max)


def test_the_burn_in_frees_the_wheel_speed_after_a_gap_across_a_throttle_change():
    # rows lost across a throttle change: the model's wheel-speed history is wrong after it; the
    # burn-in's seventh state (a wheel-speed offset) takes it up, so the true model still
    # predicts the next windows to the noise level
    s = _log(7, 1e-6, duration=40.0)
    dthr = np.flatnonzero((s.t > 8.0) & (np.abs(np.diff(s.u[:, 1], prepend=s.u[0, 1])) > 30))
    assert dthr.size, "the manoeuvre changes the throttle"
    t_c = s.t[dthr[0]]
    keep = ~((s.t > t_c - 0.05) & (s.t < t_c + 0.4))
    g = prepare(s.t[keep], s.pose[keep], s.u[keep], "pwm")
    assert g.counts["command_gap_steps"] > 0
    truth = {k: getattr(s.params, k) for k in SYSID_PARAMS}
    nb = int(round(1.0 / g.dt))
    sb = np.flatnonzero((g.t > t_c + 0.45) & (g.t < t_c + 1.5))[::4]
    vals = {k: np.array([v]) for k, v in truth.items()}
    x0 = core._burnin_states(P, vals, g, sb, nb)
    assert np.any(np.abs(x0[:, 6]) > 0.5)          # the offset is used
    far = np.flatnonzero(g.t > t_c + 6.0)[:3]
    assert np.all(np.abs(core._burnin_states(P, vals, g, far, nb)[:, 6]) < 1e-6)   # and held at 0 elsewhere
    w = F.Windows(g, sb + nb, int(round(2.0 / g.dt)))
    assert core.score(P, truth, [w]).rmse_xy < 0.006
