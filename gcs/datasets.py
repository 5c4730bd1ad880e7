"""Synthetic datasets of thesis 5.3.1 (kinematic bicycle) and 5.4.1 (identified RC model).

Each trial holds its commands for the whole run (thesis Fig. 5.2 / 5.7): a steering angle drawn
uniformly in [-0.3, 0.3] rad per trial and 0.4 m/s (Table 5.2; the thesis does not give the
speed). Table 5.2 / 5.5: dt = 0.1 s, 100 s (1000 steps), 100 trials, process noise added to
the pose [X, Y, psi] every step (1e-6 I kinematic, 1e-5 I identified), observation noise
R = 1e-3 I, 5 % outliers with R_c = 10 I (kinematic) or 0.1 I (identified), packet loss 1 % per
sample for 1.5 s (`mocap_bridge.disturbances`, thesis Table 5.1).

- ``kinematic``: `rover_model.dynamics.kinematic_bicycle_step` (L = 0.33 m) from the origin,
  psi = 0; the filter input is u = [delta_rad, v_mps].
- ``identified``: `rover_model.dynamics.rc_dynamic_step` (the identified model, eq. 3.8) batched
  over trials, from rest at the origin, with the RC commands that the eq. 3.6/3.7 maps
  (`rover_model.rc_maps.fit_rc_maps`) assign to the trial's steering angle and to 0.4 m/s:
  the vehicle has to accelerate from rest and its steady turn differs from the kinematic one,
  which is the model discrepancy of 5.4.1 (Fig. 5.8). The filter input is u = [steer_pwm,
  throttle_pwm].

Step k = 1..N: the state moves from x_{k-1} under u_k over dt, then y_k observes x_k; the filters
start from x_0 (the true initial state). Deterministic per seed: the trajectories depend on
(seed, kind), the disturbance draws on (seed, kind, disturbance), so the three disturbances of a
seed share their trajectories.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mocap_bridge.disturbances import DisturbanceConfig, Observations, disturb_batch, load_disturbance

KINDS = ("kinematic", "identified")
DISTURBANCES = ("gaussian", "outliers", "packet_loss")

DT_S = 0.1
SPEED_MPS = 0.4
STEER_RANGE_RAD = (-0.3, 0.3)
WHEELBASE_M = 0.33
PROCESS_VAR = {"kinematic": 1e-6, "identified": 1e-5}
OUTLIER_VAR = {"kinematic": 10.0, "identified": 0.1}
OBS_VAR = 1e-3
_KIND_ID = {"kinematic": 1, "identified": 2}
_DIST_ID = {"gaussian": 1, "outliers": 2, "packet_loss": 3, "clean": 4}


@dataclass(frozen=True)
class Dataset:
    """One dataset: B trials x N steps.

    t (N,) step times (s, t_k = k dt); x0 (B,3) initial pose; truth (B,N,3) true pose
    [X, Y, psi] at t_k (psi continuous); u (B,N,2) the filter input held over (t_{k-1}, t_k];
    y (B,N,3) the delivered observation at step k (NaN rows: nothing); obs: the flags of
    `mocap_bridge.disturbances.Observations`; steer_rad (B,) the trial's steering angle;
    state (B,N,8) the full RC model state (identified only).
    """

    kind: str
    disturbance: str
    seed: int
    dt_s: float
    t: np.ndarray
    x0: np.ndarray
    truth: np.ndarray
    u: np.ndarray
    y: np.ndarray
    obs: Observations
    steer_rad: np.ndarray
    config: DisturbanceConfig
    state: Optional[np.ndarray] = None

    @property
    def trials(self) -> int:
        return self.truth.shape[0]

    @property
    def steps(self) -> int:
        return self.truth.shape[1]


def disturbance_config(kind: str, disturbance: str) -> DisturbanceConfig:
    """The preset of `mocap_bridge` with the dataset's R and R_c (Table 5.2 / 5.5)."""
    cfg = load_disturbance(disturbance)
    kw = {"noise_var": (OBS_VAR,) * 3}
    if cfg.outlier_prob > 0:
        kw["outlier_var"] = (OUTLIER_VAR[kind],) * 3
    return cfg.replace(**kw)


@functools.lru_cache(maxsize=8)
def _truth(kind: str, trials: int, steps: int, seed: int):
    rng = np.random.default_rng([seed, _KIND_ID[kind], 0])
    steer = rng.uniform(*STEER_RANGE_RAD, size=trials)
    w = rng.standard_normal((trials, steps, 3)) * np.sqrt(PROCESS_VAR[kind])
    x0 = np.zeros((trials, 3))
    truth = np.empty((trials, steps, 3))
    if kind == "kinematic":
        from rover_model.dynamics import kinematic_bicycle_step

        u = np.empty((trials, steps, 2))
        u[..., 0] = steer[:, None]
        u[..., 1] = SPEED_MPS
        x = x0
        for k in range(steps):
            x = kinematic_bicycle_step(x, SPEED_MPS, steer, DT_S, WHEELBASE_M) + w[:, k]
            truth[:, k] = x
        return x0, truth, u, steer, None
    from filters.registry import rc_map_params
    from rover_model.dynamics import rc_dynamic_step
    from rover_model.vehicle import load_vehicle

    vp = load_vehicle("dcsc_rover")
    maps = rc_map_params("dcsc_rover")
    steer_pwm = (steer - maps["delta0"]) / maps["k_delta"]
    thr_pwm = (SPEED_MPS - maps["v0"]) / maps["k_v"]
    cmd = np.stack([steer_pwm, np.full(trials, thr_pwm)], axis=-1)
    u = np.broadcast_to(cmd[:, None, :], (trials, steps, 2)).copy()
    s = np.zeros((trials, 8))
    state = np.empty((trials, steps, 8))
    for k in range(steps):
        s = rc_dynamic_step(s, cmd, DT_S, vp)
        s[:, :3] += w[:, k]
        state[:, k] = s
    truth[:] = state[..., :3]
    return x0, truth, u, steer, state


def make_dataset(kind: str, disturbance: str, trials: int = 100, steps: int = 1000,
                 seed: int = 0) -> Dataset:
    """Generate a dataset in memory (batched over trials; deterministic per seed)."""
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind '{kind}' (available: {', '.join(KINDS)})")
    if disturbance not in _DIST_ID:
        raise ValueError(f"unknown disturbance '{disturbance}' (available: {', '.join(DISTURBANCES)})")
    x0, truth, u, steer, state = _truth(kind, int(trials), int(steps), int(seed))
    t = DT_S * np.arange(1, steps + 1)
    cfg = disturbance_config(kind, disturbance)
    rng = np.random.default_rng([seed, _KIND_ID[kind], _DIST_ID[disturbance]])
    obs = disturb_batch(truth, t, cfg, rng)
    return Dataset(kind, disturbance, int(seed), DT_S, t, x0.copy(), truth.copy(), u.copy(),
                   obs.y, obs, steer.copy(), cfg, None if state is None else state.copy())


def make_all(trials: int = 100, steps: int = 1000, seed: int = 0) -> tuple[dict, float]:
    """All six datasets {(kind, disturbance): Dataset} and the generation time (s)."""
    t0 = time.perf_counter()
    out = {(k, d): make_dataset(k, d, trials, steps, seed) for k in KINDS for d in DISTURBANCES}
    return out, time.perf_counter() - t0


def summary(ds: Dataset) -> dict:
    """Counts that characterise a dataset (for `rover-gcs datasets`)."""
    o = ds.obs
    return {"kind": ds.kind, "disturbance": ds.disturbance, "trials": ds.trials,
            "steps": ds.steps, "outlier_frac": float(o.outlier.mean()),
            "lost_frac": float(o.lost.mean()), "stale_frames": int(o.stale.sum()),
            "speed_mps_final_mean": float(np.mean(np.hypot(*np.diff(ds.truth[:, -2:, :2], axis=1)[:, 0].T))
                                          / ds.dt_s)}
