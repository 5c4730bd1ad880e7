"""`gcs.ident.drive_force`: the throttle's dead band and lag and the longitudinal forces, from
poses and commands of drives with a known drive."""
import numpy as np
import pytest

from gcs.diagnose.synth import generate
from gcs.ident.drive_force import DEADBAND_GRID, KEEP_EDGE_S, TERMS, drive_force, samples
from gcs.ident.predict import lagged_command
from gcs.ident.prepare import prepare
from mocap_bridge.disturbances import DisturbanceConfig
from rover_model.dynamics_ref import lagged_throttle
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import load_vehicle

MASS_KG = 1.58


def _balance_log(rng, deadband, lag_s, gain_n=25.0, falloff_n_s_per_m=5.0, coulomb_n=1.2, viscous=0.7,
                 duration_s=90.0, steer_levels=True, coast=True):
    """A drive integrated from the balance itself at 1 kHz, logged at 100 Hz: throttle levels
    held 2-8 s (some at zero), switched on the log's rows as a logger records them; a gently
    weaving path so the yaw rate varies; the steering command changes each second (it drives
    nothing here, the fitted steering drag is zero)."""
    h = 0.001
    n = int(duration_s / h)
    thr = np.zeros(n)
    i = int(1.0 / h)
    while i < n:
        m = 10 * int(rng.uniform(2.0, 8.0) / h / 10)
        thr[i:i + m] = 0.0 if (coast and rng.random() < 0.15) else rng.uniform(0.075, 0.75)
        i += m
    steer = (np.repeat(rng.uniform(-1, 1, n // 1000 + 1), 1000)[:n] if steer_levels else np.full(n, 0.3))
    u = np.zeros(n)
    uf = 0.0
    for k in range(1, n):
        uf += h / lag_s * (thr[k - 1] - uf) if lag_s > 0 else thr[k - 1] - uf
        v = u[k - 1]
        on = max(uf - deadband, 0.0)
        f = (gain_n - falloff_n_s_per_m * v) * on - (coulomb_n * (v > 0.01) + viscous * v)
        u[k] = max(v + h * f / MASS_KG, 0.0)
    t = np.arange(n) * h
    yaw = 0.3 * np.sin(0.4 * t)
    step = 0.5 * (u[1:] + u[:-1]) * h
    x = np.concatenate([[0.0], np.cumsum(step * np.cos(yaw[1:]))])
    y = np.concatenate([[0.0], np.cumsum(step * np.sin(yaw[1:]))])
    rows = np.arange(0, n, 10)
    pose = np.stack([x, y, yaw], axis=1)[rows] + rng.normal(0.0, 1e-4, (rows.size, 3))
    return prepare(t[rows], pose, np.stack([steer, thr], axis=1)[rows], "normalized", dt_s=0.02)


def test_the_lagged_command_is_the_step_mean_of_the_integrator():
    u = np.r_[np.zeros(5), np.ones(10), 0.3 * np.ones(7)]
    # the balance's lagged command is the predictor's (one lag a row)
    got = lagged_command(u, [[0.08]], 0.02)[0]
    uf, want = 0.0, []
    for x in u:
        mean, uf = lagged_throttle(uf, x, 0.02, 0.08)
        want.append(mean)
    assert np.allclose(got, want, atol=1e-12)
    assert np.array_equal(lagged_command(u, [[0.0]], 0.02)[0], u)


@pytest.mark.parametrize("lag_s", [0.0, 0.04, 0.08])
def test_the_balance_recovers_the_dead_band_the_lag_and_the_forces(lag_s):
    # the acceleration is a smoothed derivative of the poses; the terms are smoothed alike, so
    # the blur is not read as a lag (lag 0 guards it)
    g = drive_force([_balance_log(np.random.default_rng(1), 0.16, lag_s)], np.random.default_rng(0), MASS_KG)
    assert g.deadband == pytest.approx(0.16, abs=0.003)
    assert g.lag_s == pytest.approx(lag_s, abs=0.004)
    assert g.deadband_lo <= 0.16 <= g.deadband_hi
    assert g.gain_n == pytest.approx(25.0, rel=0.03) and g.v_free_mps == pytest.approx(5.0, rel=0.03)
    assert g.coulomb_n == pytest.approx(1.2, abs=0.1)
    assert g.coefficients["viscous_n_s_per_m"] == pytest.approx(0.7, abs=0.1)
    assert abs(g.coefficients["steer_drag_n_s_per_m"]) < 0.05
    assert set(g.coefficients) == set(TERMS) and g.n_logs == 1 and g.left_out == ()


def test_a_drive_that_never_coasts_is_an_error_not_a_dead_band():
    # above the dead band its effect is a constant force like the Coulomb one: the profile is
    # flat over the dead band, which no condition number of the linear part shows
    never = _balance_log(np.random.default_rng(2), 0.0, 0.05, coast=False, duration_s=60.0)
    with pytest.raises(ValueError, match="the dead band needs coasting at speed: 0.00 s"):
        drive_force([never], np.random.default_rng(0), MASS_KG)


def test_at_one_steering_command_the_steering_drag_is_left_out_and_the_drive_still_comes_back():
    # |s| u at one steering command is the viscous term's column: the drag folds into it
    one = _balance_log(np.random.default_rng(5), 0.16, 0.04, steer_levels=False)
    g = drive_force([one], np.random.default_rng(0), MASS_KG)
    assert g.left_out == ("steer_drag_n_s_per_m",)
    assert g.coefficients["steer_drag_n_s_per_m"] == 0.0
    assert g.deadband == pytest.approx(0.16, abs=0.003) and g.lag_s == pytest.approx(0.04, abs=0.004)
    assert g.gain_n == pytest.approx(25.0, rel=0.03) and g.coulomb_n == pytest.approx(1.2, abs=0.1)
    assert g.coefficients["viscous_n_s_per_m"] == pytest.approx(0.7, abs=0.1)


def test_keep_limits_the_samples_to_its_intervals_inside_their_edges():
    log = _balance_log(np.random.default_rng(1), 0.16, 0.04, duration_s=30.0)
    every = samples(log)
    s = samples(log, keep=[(20.0, 25.0), (5.0, 10.0), (10.0, 12.0)])
    t = s["t"][s["use"]]
    assert t.size and np.all(((t >= 5.0 + KEEP_EDGE_S) & (t <= 12.0 - KEEP_EDGE_S))
                             | ((t >= 20.0 + KEEP_EDGE_S) & (t <= 25.0 - KEEP_EDGE_S)))
    # touching intervals are one: a shared edge drops nothing
    near = np.abs(every["t"] - 10.0) < 0.3
    assert np.array_equal(s["use"][near], every["use"][near])
    assert not samples(log, keep=[])["use"].any()


def test_a_dead_band_beyond_the_grid_is_refused():
    far = _balance_log(np.random.default_rng(3), DEADBAND_GRID[-1] + 0.05, 0.03, duration_s=60.0)
    with pytest.raises(ValueError, match="dead band sits at the edge of its search grid"):
        drive_force([far], np.random.default_rng(0), MASS_KG)


@pytest.mark.heavy
def test_the_intervals_cover_the_drive_of_our_simulator():
    # our integrator with the catalogue's drive (motor force above a dead band through a lag,
    # falling off with speed; Coulomb and viscous friction) and its own tyres, quadratic drag
    # and steering: the balance's nuisance terms only approximate the last two
    vehicle = load_vehicle("dart_jetracer").replace(C_alpha=60.0, tau_omega=0.005, mu=0.1)
    mocap = DisturbanceConfig(noise_var=(1e-6, 1e-6, 1e-6), outlier_prob=0.005, outlier_var=(1e-2, 1e-2, 1e-2))
    names = ("deadband", "lag_s", "gain_n", "coulomb_n", "v_free_mps")
    lo_hi = {"deadband": ("deadband_lo", "deadband_hi"), "lag_s": ("lag_lo_s", "lag_hi_s"),
             "gain_n": ("gain_lo_n", "gain_hi_n"), "coulomb_n": ("coulomb_lo_n", "coulomb_hi_n"),
             "v_free_mps": ("v_free_lo_mps", "v_free_hi_mps")}
    hits = dict.fromkeys(names, 0)
    errors = []
    n = 5
    for seed in range(n):
        rng = np.random.default_rng(100 + seed)
        truth = {"deadband": rng.uniform(0.08, 0.22), "lag_s": rng.uniform(0.02, 0.12),
                 "gain_n": rng.uniform(15.0, 30.0), "coulomb_n": rng.uniform(0.5, 1.5),
                 "v_free_mps": rng.uniform(3.5, 7.0)}
        eff = NO_EFFECTS.replace(deadband_us=truth["deadband"], lag_s=truth["lag_s"], gain_n_per_unit=truth["gain_n"],
                                 force_n=truth["coulomb_n"], v_free_mps=truth["v_free_mps"], coeff_n_s_per_m=0.7)
        preps = []
        for _ in range(3):
            lg = generate(vehicle, eff, 60.0, rng, log_rate_hz=100.0, disturbance=mocap, nominal_spread=0.0)
            preps.append(prepare(lg.t, lg.pose, lg.u, "normalized", dt_s=0.02))
        g = drive_force(preps, np.random.default_rng(seed), vehicle.m)
        for k in names:
            lo, hi = (getattr(g, a) for a in lo_hi[k])
            hits[k] += lo <= truth[k] <= hi
        errors.append({k: round(getattr(g, k) - truth[k], 4) for k in names})
    assert all(h >= n - 1 for h in hits.values()), (hits, errors)
    assert max(abs(e["deadband"]) for e in errors) < 0.015, errors
    assert max(abs(e["lag_s"]) for e in errors) < 0.025, errors
