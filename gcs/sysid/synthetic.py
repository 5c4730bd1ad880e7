"""Synthetic identification logs from our own model (tests and `rover-gcs bench sysid`).

A random manoeuvre (steering steps and sines, throttle steps) is simulated with
`simulate_grid` under known parameters, then observed through the mocap disturbances of
contracts section 4 (`mocap_bridge.disturbances.disturb_batch`: Gaussian noise, outliers,
packet loss with stale frames at reconnection) plus occasional duplicated rows. Pure, seeded.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocap_bridge.disturbances import DisturbanceConfig, disturb_batch
from rover_model.dynamics import observe_pose, pose_stream, simulate_grid
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import VehicleParams, load_vehicle

TRUTH_OVERRIDES = {"C_alpha": 6.5, "C_sigma": 2.0, "mu": 8.0, "K_delta": 0.00075,
                   "K_omega": 0.18, "tau_delta": 0.002, "tau_omega": 0.7}
"""Non-nominal 'true' parameters (PWM profile) the tests and the bench recover."""

DISTURBANCE = DisturbanceConfig(name="sysid_synthetic", noise_var=(1e-3, 1e-3, 1e-3),
                                outlier_prob=0.01, outlier_var=(0.1, 0.1, 0.1),
                                loss_prob=0.01, loss_prob_rate_hz=10.0, loss_duration_s=0.5)


@dataclass
class SyntheticLog:
    t: np.ndarray       # (R,) stamps
    pose: np.ndarray    # (R, 3)
    u: np.ndarray       # (R, 2)
    truth_pose: np.ndarray
    params: VehicleParams
    effects: Effects
    n_outliers: int
    n_stale: int


def manoeuvre(rng: np.random.Generator, n: int, dt_s: float, params: VehicleParams) -> np.ndarray:
    """(n, 2) commands: throttle steps, steering steps and sines, in the profile's units."""
    t = np.arange(n) * dt_s
    span_s = params.steer_max - params.steer_trim
    span_t = params.throttle_max - params.throttle_trim
    u = np.empty((n, 2))
    k = 0
    while k < n:
        dur = int(rng.uniform(2.0, 6.0) / dt_s)
        kind = rng.integers(3)
        tt = t[k:k + dur] - t[k]
        if kind == 0:
            s = np.full(tt.size, rng.uniform(-0.8, 0.8) * span_s)
        elif kind == 1:
            s = rng.uniform(0.3, 0.8) * span_s * np.sin(2 * np.pi * rng.uniform(0.2, 1.0) * tt
                                                         + rng.uniform(0, 2 * np.pi))
        else:
            s = np.zeros(tt.size)
        thr = rng.choice([0.0, 0.1, 0.2, 0.3, 0.4, 0.6], p=[0.08, 0.12, 0.25, 0.25, 0.2, 0.1])
        u[k:k + dur, 0] = params.steer_trim + s
        u[k:k + dur, 1] = params.throttle_trim + thr * span_t
        k += dur
    return u


def make_log(seed: int = 0, duration_s: float = 60.0, dt_s: float = 0.02,
             params: VehicleParams | None = None, effects: Effects = NO_EFFECTS,
             disturbance: DisturbanceConfig = DISTURBANCE, dup_prob: float = 0.005,
             jitter_s: float = 0.0) -> SyntheticLog:
    """A disturbed synthetic log; the default truth is the dcsc profile with TRUTH_OVERRIDES."""
    rng = np.random.default_rng(seed)
    if params is None:
        params = load_vehicle("dcsc_rover").replace(**TRUTH_OVERRIDES)
    n = int(round(duration_s / dt_s))
    u = manoeuvre(rng, n, dt_s, params)
    x0 = np.zeros(8)
    x0[:2] = rng.uniform(-1, 1, 2)
    x0[2] = rng.uniform(-np.pi, np.pi)
    states = simulate_grid(x0, u, dt_s, params, effects)
    t = np.arange(n) * dt_s
    pose = pose_stream(t, observe_pose(states[:-1], effects), effects)
    obs = disturb_batch(pose[None], t, disturbance, rng)
    y, stamp = obs.y[0], obs.stamp[0]
    keep = np.isfinite(stamp)
    rows_t, rows_p, rows_u = stamp[keep], y[keep], u[keep]
    if jitter_s > 0:
        rows_t = rows_t + rng.uniform(0, jitter_s, rows_t.size)
        rows_t = np.maximum.accumulate(rows_t)
    # occasional duplicated rows (same stamp, same content)
    dup = rng.random(rows_t.size) < dup_prob
    rep = np.repeat(np.arange(rows_t.size), np.where(dup, 2, 1))
    return SyntheticLog(rows_t[rep], rows_p[rep], rows_u[rep], pose, params, effects,
                        int(obs.outlier[0].sum()), int(obs.stale[0].sum()))
