"""The closed loop of thesis Fig. 3.1, offline and batched over trials.

map generator (`gcs.paths`) -> controller (`gcs.controllers`) -> command map (`gcs.command_map`)
-> simulator (RC dynamic model `rover_model.dynamics.rc_dynamic_step`, 0.1 s zero-order hold)
-> observation disturbances (`mocap_bridge.disturbances`, the same model `mocap-bridge` streams)
-> observer (`filters.registry`, or ground-truth feedback) -> controller.

Pure: seeded by explicit `numpy.random.Generator`s, no I/O. One call runs many trials at once:
the batch is the concatenation of `TrialGroup`s, each with its own controller (and parameters),
disturbance and optionally its own observer. The simulator runs the whole batch at once; each
filter steps over the trials that use it and each controller (name + parameters) over its
trials, so e.g. 3 controllers x 7 filters x 3 disturbances x 20 trials are one B = 1260 loop.

Timing at step k (t_k = k dt): the truth x_k is observed (y_k, possibly nothing / stale); the
observer predicts over [t_{k-1}, t_k] with the command u_{k-1} and updates with y_k; the
controller maps the estimate to u_k, held over [t_k, t_{k+1}). The first waypoint is the
initial pose (thesis 3.1.1), at rest; a trial stops when the CoG's progress reaches the path end
(errors after that are NaN) or at `max_duration_s`.

Observation noise does not depend on the state, so each group's disturbance sequence is drawn
up front with `disturb_batch` on the sample grid (noise, outlier flags, which sample each
delivery shows: stale frames after a loss) and applied to the truth as the loop reaches it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import numpy as np

from rover_model.dynamics import observe_pose, rc_dynamic_step
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import IPSI, IX, IY, VehicleParams

from . import controllers as ctl
from .command_map import CommandMap, SpeedLoopParams, SpeedLoopState, make_command_map, \
    speed_loop_step, to_pwm
from .metrics import tracking_errors
from .paths import Path, project, wrap_angle


@dataclass(frozen=True)
class TrialGroup:
    """`n_trials` trials with one controller and one disturbance (None: perfect observations).

    ctrl_params None means `controllers.controller_params(controller, vehicle)` (Table 6.2).
    observer None means the `run_closed_loop` argument (ground truth / raw observations if that
    is None too).
    """

    controller: str
    n_trials: int = 1
    ctrl_params: Any = None
    disturbance: Any = None
    label: str = ""
    observer: Any = None
    seed: Any = None
    """Seed (int or sequence) of this group's own disturbance and process-noise draws, so
    groups that differ only in filter or controller see the same noise; None: the run's rng."""


@dataclass(frozen=True)
class Observer:
    """A filter in the loop: `spec` from `filters.registry.get(name)`, its `params`, the initial
    covariance P0 (3x3), and `input_fn(steer_pwm, throttle_pwm, delta_rad, v_mps) -> u` giving the
    filter's process-model input (default: the PWM pair, the thesis's RC inputs)."""

    spec: Any
    params: Any
    P0: np.ndarray = field(default_factory=lambda: np.eye(3) * 1e-4)
    input_fn: Optional[Callable[..., np.ndarray]] = None
    name: str = "filter"


@dataclass
class ClosedLoopResult:
    """Per-trial time series; T+1 samples at t = k dt (sample k: truth, observation, estimate
    and the command chosen from that estimate). NaN after a trial has finished.

    truth (B, T+1, 8) RC-model state; pose (B, T+1, 3) reported (CoG) pose; observation
    (B, T+1, 3) NaN rows = nothing delivered; estimate (B, T+1, 3) fed to the controller;
    delta_rad, v_mps, steer_pwm, throttle_pwm (B, T+1); lateral_m, heading_rad (B, T+1) errors
    of the true CoG (eq. 6.1 on the interpolated path); finished (B,) reached the path end;
    group (B,) index into `groups`; outlier, stale (B, T+1) disturbance flags; inlier_prob,
    q_norm (B, T+1) from the observer's info (NaN without one).
    """

    t: np.ndarray
    truth: np.ndarray
    pose: np.ndarray
    observation: np.ndarray
    estimate: np.ndarray
    delta_rad: np.ndarray
    v_mps: np.ndarray
    steer_pwm: np.ndarray
    throttle_pwm: np.ndarray
    lateral_m: np.ndarray
    heading_rad: np.ndarray
    finished: np.ndarray
    group: np.ndarray
    groups: tuple
    outlier: np.ndarray
    stale: np.ndarray
    inlier_prob: np.ndarray
    q_norm: np.ndarray
    n_steps: np.ndarray

    def rmse(self, what: str = "lateral_m") -> np.ndarray:
        """Per-trial RMSE (eq. 5.1) of `lateral_m`, `heading_rad` or `estimate_xy`."""
        if what == "estimate_xy":
            e = self.estimate[..., :2] - self.pose[..., :2]
            return np.sqrt(np.nanmean(np.sum(e * e, axis=-1), axis=-1))
        e = getattr(self, what)
        return np.sqrt(np.nanmean(e * e, axis=-1))

    def group_slice(self, i: int) -> np.ndarray:
        return np.flatnonzero(self.group == i)


def _draw_disturbances(groups, n_t, dt_s, rng, process_noise_var):
    """Per-trial draws on the grid: noise (B, n_t, 3), src index (B, n_t), outlier, stale
    (B, n_t), process noise (B, n_t, 3). Perfect observation where a group's disturbance is
    None; a group with a `seed` draws from its own generator."""
    from mocap_bridge.disturbances import disturb_batch

    t = np.arange(n_t) * dt_s
    noise, src, outl, stale, proc = [], [], [], [], []
    pstd = None if process_noise_var is None else np.sqrt(np.asarray(process_noise_var, float))
    for g in groups:
        r = rng if g.seed is None else np.random.default_rng(g.seed)
        if g.disturbance is None:
            noise.append(np.zeros((g.n_trials, n_t, 3)))
            src.append(np.broadcast_to(np.arange(n_t), (g.n_trials, n_t)).copy())
            outl.append(np.zeros((g.n_trials, n_t), bool))
            stale.append(np.zeros((g.n_trials, n_t), bool))
        else:
            obs = disturb_batch(np.zeros((g.n_trials, n_t, 3)), t, g.disturbance, r)
            noise.append(np.nan_to_num(obs.y))
            src.append(obs.src_index)
            outl.append(obs.outlier)
            stale.append(obs.stale)
        proc.append(np.zeros((g.n_trials, n_t, 3)) if pstd is None else
                    r.standard_normal((g.n_trials, n_t, 3)) * pstd)
    return (np.concatenate(noise), np.concatenate(src), np.concatenate(outl),
            np.concatenate(stale), np.concatenate(proc))


def run_closed_loop(path: Path, groups: Sequence[TrialGroup], vehicle: VehicleParams,
                    observer: Optional[Observer] = None, cmap: Optional[CommandMap] = None,
                    rng: Optional[np.random.Generator] = None, dt_s: float = 0.1,
                    max_duration_s: float = 100.0, effects: Effects = NO_EFFECTS,
                    speed_loop: Optional[SpeedLoopParams] = None, v_ref_mps: float = 0.4,
                    initial_offset=None, end_margin_m: float = 0.05,
                    process_noise_var=None,
                    progress: Optional[Callable[[int, int], None]] = None) -> ClosedLoopResult:
    """Run the loop for every trial of every group at once (see module doc).

    observer None: ground-truth feedback (the controller sees the observation itself, i.e. the
    true pose when the group's disturbance is None). initial_offset (B, 3) or (3,) is added to
    the start pose (default 0). The controllers command their own `v_ref_mps`; the argument
    `v_ref_mps` is only the speed loop's reference where a controller commands 0.
    process_noise_var (3,): variance (m^2, m^2, rad^2) of Gaussian noise added to the true pose
    after each step (thesis Table 6.2 "process noise covariance" 1e-5 I); None = none.
    Returns a `ClosedLoopResult`.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    cmap = cmap if cmap is not None else make_command_map(vehicle)
    groups = tuple(groups)
    sizes = [g.n_trials for g in groups]
    b = int(sum(sizes))
    if b == 0:
        raise ValueError("no trials")
    gidx = np.repeat(np.arange(len(groups)), sizes)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    # controller blocks: one step call per (controller, params) over all its trials
    cblocks: dict = {}
    for gi, g in enumerate(groups):
        prm = g.ctrl_params if g.ctrl_params is not None else \
            ctl.controller_params(g.controller, vehicle)
        key = (g.controller, prm)
        cblocks.setdefault(key, []).append(np.arange(offsets[gi], offsets[gi + 1]))
    cblocks = {k: np.concatenate(v) for k, v in cblocks.items()}
    # observer blocks: one filter step per observer over its trials; None = feedback of y
    oblocks: dict = {}
    for gi, g in enumerate(groups):
        ob = g.observer if g.observer is not None else observer
        oblocks.setdefault(id(ob), [ob, []])[1].append(np.arange(offsets[gi], offsets[gi + 1]))
    oblocks = {k: (v[0], np.concatenate(v[1])) for k, v in oblocks.items()}
    n_t = int(math.floor(max_duration_s / dt_s + 1e-9)) + 1
    noise, src, outl, stale, proc = _draw_disturbances(groups, n_t, dt_s, rng, process_noise_var)

    x = np.zeros((b, 8))
    p0 = path.start_pose()
    x[:, IX], x[:, IY], x[:, IPSI] = p0
    if initial_offset is not None:
        x[:, :3] += np.broadcast_to(np.asarray(initial_offset, float), (b, 3))

    truth = np.full((b, n_t, 8), np.nan)
    pose_hist = np.full((b, n_t, 3), np.nan)
    obs_hist = np.full((b, n_t, 3), np.nan)
    est_hist = np.full((b, n_t, 3), np.nan)
    cmd = np.full((b, n_t, 4), np.nan)
    inl = np.full((b, n_t), np.nan)
    qn = np.full((b, n_t), np.nan)
    active = np.ones(b, dtype=bool)
    finished = np.zeros(b, dtype=bool)
    n_steps = np.zeros(b, dtype=int)
    s_truth = project(path, x[:, :2]).s_m

    beliefs: dict = {}
    last_y = None
    cstates: dict = {k: None for k in cblocks}
    spd_state = SpeedLoopState()
    u_prev = np.zeros((b, 2))
    for k in range(n_t):
        pose = observe_pose(x, effects)
        truth[active, k] = x[active]
        pose_hist[active, k] = pose[active]
        # observation delivered at step k: pose of sample src (stale after a loss) + its noise
        sk = src[:, k]
        have = sk >= 0
        y = np.full((b, 3), np.nan)
        if have.any():
            ii = np.flatnonzero(have)
            base = pose_hist[ii, sk[ii]]
            y[ii] = base + noise[ii, k]
            y[ii, 2] = wrap_angle(y[ii, 2])
        obs_hist[active, k] = y[active]
        # before any delivery the known initial pose stands in (thesis 3.1.1: w_0 is the
        # initial state)
        last_y = np.where(have[:, None], y, pose if last_y is None else last_y)
        est = np.empty((b, 3))
        for key, (ob, idx) in oblocks.items():
            if ob is None:
                # ground-truth / raw-observation feedback: the last delivered observation
                est[idx] = last_y[idx]
            elif key not in beliefs:
                beliefs[key] = ob.spec.init(pose[idx].copy(),
                                            np.broadcast_to(ob.P0, (len(idx), 3, 3)).copy(),
                                            ob.params)
                est[idx] = np.asarray(beliefs[key].x, dtype=float)[:, :3]
            else:
                beliefs[key], info = ob.spec.step(beliefs[key], y[idx], u_prev[idx], dt_s,
                                                  ob.params)
                est[idx] = np.asarray(beliefs[key].x, dtype=float)[:, :3]
                get = info.get if isinstance(info, dict) else (lambda n: getattr(info, n, None))
                if get("inlier_prob") is not None:
                    inl[idx, k] = np.asarray(get("inlier_prob"), float)
                if get("q_norm") is not None:
                    qn[idx, k] = np.asarray(get("q_norm"), float)
        est_hist[active, k] = est[active]
        delta = np.zeros(b)
        v = np.zeros(b)
        for key, idx in cblocks.items():
            (d_g, v_g), cstates[key] = ctl.get(key[0]).step(cstates[key], est[idx], path, key[1])
            delta[idx], v[idx] = d_g, v_g
        steer_u, thr_u = to_pwm(cmap, delta, v)
        if speed_loop is not None:
            thr_u, spd_state = speed_loop_step(spd_state, est, np.where(v > 0, v, v_ref_mps),
                                               dt_s, cmap, speed_loop)
        # a finished trial stops: neutral throttle, wheels straight
        steer_u = np.where(active, steer_u, vehicle.steer_trim)
        thr_u = np.where(active, thr_u, vehicle.throttle_trim)
        cmd[active, k] = np.stack([delta, v, steer_u, thr_u], axis=1)[active]
        u = np.stack([steer_u, thr_u], axis=1)
        for key, (ob, idx) in oblocks.items():
            if ob is not None:
                u_prev[idx] = (ob.input_fn(steer_u[idx], thr_u[idx], delta[idx], v[idx])
                               if ob.input_fn else u[idx])
        if progress is not None:
            progress(k + 1, n_t)
        if k == n_t - 1 or not active.any():
            break
        x = rc_dynamic_step(x, u, dt_s, vehicle, effects, k * dt_s)
        if process_noise_var is not None:
            x[:, :3] += proc[:, k]
        s_truth = project(path, x[:, :2], s_hint=s_truth, back_m=0.3, ahead_m=1.0).s_m
        n_steps[active] += 1
        if not path.closed:
            done = active & (s_truth >= path.length - end_margin_m)
            finished |= done
            active &= ~done
        if not np.all(np.isfinite(x)):
            bad = ~np.all(np.isfinite(x), axis=1)
            active &= ~bad
            x[bad] = 0.0
    te = tracking_errors(path, truth[..., :3], s0=0.0)
    return ClosedLoopResult(
        t=np.arange(n_t) * dt_s, truth=truth, pose=pose_hist, observation=obs_hist,
        estimate=est_hist, delta_rad=cmd[..., 0], v_mps=cmd[..., 1], steer_pwm=cmd[..., 2],
        throttle_pwm=cmd[..., 3], lateral_m=te.lateral_m, heading_rad=te.heading_rad,
        finished=finished, group=gidx, groups=groups, outlier=outl, stale=stale,
        inlier_prob=inl, q_norm=qn, n_steps=n_steps)
