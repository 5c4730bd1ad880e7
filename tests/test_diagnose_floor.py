"""Diagnosis pieces added for robustness: the raw-row noise estimate, the k-step noise floor of a
noise twin, the command-gap mask, and the absolute materiality rule."""
import numpy as np
import pytest

from gcs.diagnose import core, synth
from gcs.diagnose import fit as F
from gcs.diagnose.data import prepare
from mocap_bridge.disturbances import DisturbanceConfig
from sitl_rover.effects import NO_EFFECTS
from sitl_rover.vehicle import SYSID_PARAMS, load_vehicle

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


def test_kstep_floor_is_what_the_true_model_scores():
    s = _log(2, 4e-6)
    g = prepare(s.t, s.pose, s.u, "pwm")
    w = core._with_burnin(F.make_windows(g, 2.0, 0.5), 1.0)
    truth = {k: getattr(P, k) for k in SYSID_PARAMS}
    oracle = core.score(P, truth, [w]).rmse_xy
    floor = core.kstep_floor(P, truth, [w], np.random.default_rng(0))
    assert floor > np.sqrt(2) * 2e-3 * 0.9           # at least the pose noise part
    assert floor == pytest.approx(oracle, rel=0.25)


def test_kstep_floor_is_tiny_without_noise():
    # the third differences see only the motion's jerk: a floor far below a millimetre
    s = _log(3, 0.0, duration=30.0)
    g = prepare(s.t, s.pose, s.u, "pwm")
    w = core._with_burnin(F.make_windows(g, 2.0, 0.5), 1.0)
    assert core.kstep_floor(P, {k: getattr(P, k) for k in SYSID_PARAMS}, [w], np.random.default_rng(0)) < 5e-4


def test_windows_skip_gaps_of_the_command_record():
    # rows of lost frames dropped (commands too): no window may hold the last command across it
    s = _log(4, 1e-6)
    keep = ~((s.t > 10.0) & (s.t < 10.5))
    g = prepare(s.t[keep], s.pose[keep], s.u[keep], "pwm")
    assert g.counts["command_gap_steps"] >= 9
    w = F.make_windows(g, 2.0, 0.05)
    spans = [(g.t[a], g.t[a + w.k_steps]) for a in w.starts]
    assert spans and not any(a < 10.5 and b > 10.0 for a, b in spans)


def test_removed_error_and_materiality_threshold():
    z = np.zeros(4)
    ref = core.Score(np.full(4, 4e-6), z, np.ones(4), np.zeros((4, 1, 3)))
    new = core.Score(np.full(4, 3e-6), z, np.ones(4), np.zeros((4, 1, 3)))
    assert core.removed_xy(ref, new) == pytest.approx(1e-3)
    assert core.removed_xy(new, ref) == 0.0
    assert core.min_removed(0.0) == core.MIN_REMOVED_M
    assert core.min_removed(0.02) == pytest.approx(core.MIN_REMOVED_FLOOR_FRAC * 0.02)
