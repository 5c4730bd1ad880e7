"""Observation disturbances of the lab's mocap link (contracts section 4, thesis section 5.2).

Pure and seeded: every function takes an explicit `numpy.random.Generator`. The same code runs
offline (`disturb_batch`, batched over trials on a common time grid) and in `mocap-bridge`
(`stream_step`, one frame at a time), so the benchmarks and the live stream see one model.

- Gaussian noise ``y = h(x) + v, v ~ N(0, R)``, `noise_var` the diagonal of R (m^2, m^2, rad^2).
- Outliers: with probability `outlier_prob` the noise is replaced by ``c ~ N(0, R_c)``
  (thesis 5.2.2: the Bernoulli variable selects v or c).
- Packet loss, the finite-state machine of thesis Table 5.1: in `Connect`, each sample starts
  a loss with probability `loss_prob` (per sample at `loss_prob_rate_hz`, rescaled to the actual
  rate so a stream at 120 Hz loses as often per second as the thesis's 10 Hz data); the
  observation of that sample is stored and nothing is delivered while
  ``t < t_corrupt + loss_duration_s``; the first sample at or after that instant is the
  reconnection: the stored, stale observation is delivered in its place, stamped with the
  reconnection time; then `Connect` again.
- Latency: every delivery is due (and stamped) `latency_s` after its sample.
- Streaming extras: output decimation to `rate_hz` and independent frame drops `drop_prob`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from rover_common.angles import wrap_pi
from rover_common.config import field_range, load_dataclass, resolve_named

PRESETS = ("clean", "gaussian", "outliers", "packet_loss")


@dataclass(frozen=True)
class DisturbanceConfig:
    """One disturbance pipeline. Variances in m^2, m^2, rad^2; probabilities per sample."""

    name: str = "custom"
    noise_var: tuple[float, float, float] = field_range(0.0, None, default=(0.0, 0.0, 0.0))
    outlier_prob: float = field_range(0.0, 1.0, default=0.0)
    outlier_var: tuple[float, float, float] = field_range(0.0, None, default=(0.0, 0.0, 0.0))
    loss_prob: float = field_range(0.0, 1.0, default=0.0)
    loss_prob_rate_hz: Optional[float] = field_range(0.0, None, lo_open=True, default=10.0)
    """Sample rate `loss_prob` refers to (Hz); None: per sample whatever the rate."""
    loss_duration_s: float = field_range(0.0, None, default=0.0)
    latency_s: float = field_range(0.0, 10.0, default=0.0)
    rate_hz: Optional[float] = field_range(0.0, None, lo_open=True, default=None)
    """Streaming only: decimate the output to at most this rate (Hz); None keeps every frame."""
    drop_prob: float = field_range(0.0, 1.0, default=0.0)
    """Streaming only: independent probability that a frame is silently dropped."""

    def replace(self, **kw) -> "DisturbanceConfig":
        return dataclasses.replace(self, **kw)

    def loss_prob_at(self, sample_dt_s: float) -> float:
        """Per-sample loss-start probability at sample spacing `sample_dt_s`."""
        if self.loss_prob <= 0 or self.loss_duration_s <= 0:
            return 0.0
        if self.loss_prob_rate_hz is None:
            return self.loss_prob
        if sample_dt_s <= 0:
            return 0.0  # a repeated stamp is no new chance to lose the link
        return 1.0 - (1.0 - self.loss_prob) ** (sample_dt_s * self.loss_prob_rate_hz)


def load_disturbance(name_or_path: str | Path = "clean") -> DisturbanceConfig:
    """Load a preset (`clean`, `gaussian`, `outliers`, `packet_loss`) or a YAML file."""
    path = resolve_named("disturbances", name_or_path)
    return load_dataclass(DisturbanceConfig, path, section="disturbance")


wrap_angle = wrap_pi


def _noise(rng: np.random.Generator, shape, cfg: DisturbanceConfig):
    """Additive noise (..., 3) and the outlier flags (...)."""
    std = np.sqrt(np.asarray(cfg.noise_var, float))
    v = rng.standard_normal(tuple(shape) + (3,)) * std
    outlier = np.zeros(shape, dtype=bool)
    if cfg.outlier_prob > 0:
        outlier = rng.random(shape) < cfg.outlier_prob
        c = rng.standard_normal(tuple(shape) + (3,)) * np.sqrt(np.asarray(cfg.outlier_var, float))
        v = np.where(outlier[..., None], c, v)
    return v, outlier


def _noise_one(rng: np.random.Generator, pose, cfg: DisturbanceConfig):
    """One noisy pose (plain floats, yaw wrapped only when it leaves (-pi, pi]) and its flag."""
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
    outlier = bool(cfg.outlier_prob > 0 and rng.random() < cfg.outlier_prob)
    var = cfg.outlier_var if outlier else cfg.noise_var
    if var[0] or var[1] or var[2]:
        n = rng.standard_normal(3)
        x += float(n[0]) * math.sqrt(var[0])
        y += float(n[1]) * math.sqrt(var[1])
        yaw += float(n[2]) * math.sqrt(var[2])
    if not -math.pi < yaw <= math.pi:
        yaw = wrap_pi(yaw)
        if yaw > math.pi:
            yaw -= 2 * math.pi
        elif yaw <= -math.pi:
            yaw += 2 * math.pi
    return (x, y, yaw), outlier


class Observations(NamedTuple):
    """Offline observations on the sample grid (B trials x N samples).

    y: (B, N, 3) with NaN rows where nothing is delivered; stamp: (B, N) delivery stamps (s,
    NaN where nothing); outlier: replacement noise drawn; stale: the delayed frame delivered at
    reconnection; lost: nothing delivered (loss period). `src_index` (B, N): index of the sample
    whose pose was delivered (-1 where nothing).
    """

    y: np.ndarray
    stamp: np.ndarray
    outlier: np.ndarray
    stale: np.ndarray
    lost: np.ndarray
    src_index: np.ndarray


def disturb_batch(pose, t_s, cfg: DisturbanceConfig, rng: np.random.Generator) -> Observations:
    """Apply `cfg` to true poses ``pose`` (B, N, 3) sampled at ``t_s`` (N,), batched.

    Latency shifts each delivery to the sample grid point at or after ``t + latency_s`` (the
    filter sees at step k the frame captured `latency_s` earlier); the grid spacing bounds its
    resolution. `rate_hz` and `drop_prob` are streaming options and ignored here.
    """
    pose = np.asarray(pose, dtype=float)
    t = np.asarray(t_s, dtype=float)
    b, n = pose.shape[0], pose.shape[1]
    v, outlier = _noise(rng, (b, n), cfg)
    y_all = pose + v
    y_all[..., 2] = wrap_angle(y_all[..., 2])
    src = np.broadcast_to(np.arange(n), (b, n)).copy()
    stale = np.zeros((b, n), dtype=bool)
    lost = np.zeros((b, n), dtype=bool)
    dt = float(np.median(np.diff(t))) if n > 1 else 0.0
    p_loss = cfg.loss_prob_at(dt)
    if p_loss > 0:
        starts = rng.random((b, n)) < p_loss
        in_loss = np.zeros(b, dtype=bool)
        t_corrupt = np.zeros(b)
        stored = np.zeros(b, dtype=int)
        for k in range(n):
            reconnect = in_loss & (t[k] >= t_corrupt + cfg.loss_duration_s - 1e-9)
            still = in_loss & ~reconnect
            begin = ~in_loss & starts[:, k]
            src[reconnect, k] = stored[reconnect]
            stale[reconnect, k] = True
            lost[still | begin, k] = True
            stored[begin] = k
            t_corrupt[begin] = t[k]
            in_loss = (in_loss & ~reconnect) | begin
    y = np.take_along_axis(y_all, src[..., None], axis=1)
    out_flag = np.take_along_axis(outlier, src, axis=1)
    stamp = np.broadcast_to(t, (b, n)).copy()
    if cfg.latency_s > 0 and n > 1:
        shift = int(math.ceil(cfg.latency_s / dt - 1e-9))
        y = np.concatenate([np.full((b, shift, 3), np.nan), y[:, :n - shift]], axis=1)
        out_flag = np.concatenate([np.zeros((b, shift), bool), out_flag[:, :n - shift]], axis=1)
        stale = np.concatenate([np.zeros((b, shift), bool), stale[:, :n - shift]], axis=1)
        lost = np.concatenate([np.ones((b, shift), bool), lost[:, :n - shift]], axis=1)
        src = np.concatenate([np.full((b, shift), -1), src[:, :n - shift]], axis=1)
    y = np.where(lost[..., None], np.nan, y)
    stamp = np.where(lost, np.nan, stamp)
    src = np.where(lost, -1, src)
    out_flag = out_flag & ~lost
    return Observations(y, stamp, out_flag, stale, lost, src)


# --- streaming (mocap-bridge) ------------------------------------------------------------------

@dataclass(frozen=True)
class StreamState:
    """Per-rover state of the streaming pipeline (immutable; `stream_step` returns a new one)."""

    in_loss: bool = False
    t_corrupt: float = 0.0
    stored_pose: tuple[float, float, float] | None = None
    stored_t: float = 0.0
    stored_outlier: bool = False
    last_t: float | None = None
    next_out_t: float | None = None
    losses: int = 0


class Delivery(NamedTuple):
    """A frame to publish at `due_t` (source clock) with stamp `stamp` (= due_t)."""

    due_t: float
    stamp: float
    pose: tuple[float, float, float]
    outlier: bool
    stale: bool
    src_t: float


def stream_init() -> StreamState:
    return StreamState()


def stream_step(state: StreamState, t_s: float, pose, cfg: DisturbanceConfig,
                rng: np.random.Generator) -> tuple[StreamState, list[Delivery]]:
    """Feed one true pose sampled at `t_s`; return the new state and the frames to publish.

    Non-finite poses are the caller's to reject before this point. The packet-loss machine is the
    one of `disturb_batch`; its per-sample probability is rescaled to the actual sample spacing.
    """
    if state.next_out_t is not None and t_s < state.next_out_t - 1e-9:
        return state, []  # decimated away
    nxt = None
    if cfg.rate_hz:
        period = 1.0 / cfg.rate_hz
        base = state.next_out_t if state.next_out_t is not None else t_s
        nxt = base + period * max(1, math.floor((t_s - base) / period + 1e-9) + 1)
    if state.last_t is not None:
        dt = t_s - state.last_t
    else:  # first sample: one reference period
        dt = 1.0 / cfg.loss_prob_rate_hz if cfg.loss_prob_rate_hz else 0.0
    yt, outlier = _noise_one(rng, pose, cfg)
    p_loss = cfg.loss_prob_at(dt)
    lat = cfg.latency_s
    new = dataclasses.replace(state, last_t=t_s, next_out_t=nxt)
    if state.in_loss:
        if t_s >= state.t_corrupt + cfg.loss_duration_s - 1e-9:
            out = [Delivery(t_s + lat, t_s + lat, state.stored_pose, state.stored_outlier, True,
                            state.stored_t)]
            return dataclasses.replace(new, in_loss=False, stored_pose=None), out
        return new, []
    if p_loss > 0 and rng.random() < p_loss:
        return dataclasses.replace(new, in_loss=True, t_corrupt=t_s, stored_pose=yt, stored_t=t_s,
                                   stored_outlier=bool(outlier), losses=state.losses + 1), []
    if cfg.drop_prob > 0 and rng.random() < cfg.drop_prob:
        return new, []
    return new, [Delivery(t_s + lat, t_s + lat, yt, bool(outlier), False, t_s)]
