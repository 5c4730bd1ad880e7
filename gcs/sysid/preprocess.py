"""The identification's view of a prepared pose log (thesis 4.1.2).

The cleaning, the grid and the data-derived states are `gcs.ident.prepare` (the one
preparation shared with the diagnosis); this module only picks the model step and names the
arrays the multiple-shooting fit reads: measurements at their own stamps, the commands and a
smoothed pose on the grid. Pure functions of arrays (no I/O).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.ident.prepare import PreparedLog, prepare
from gcs.ident.signals import robust_unwrap

__all__ = ["Prepared", "prepare_arrays", "prepare_log", "model_step", "robust_unwrap"]

MODEL_STEP_S = 0.02
"""The model step is the log's own step, or the multiple of it nearest this (s) when the log
is faster than 1.5 times its rate: the fit's cost grows with the step count."""


def model_step(native_dt_s: float) -> float:
    """Model step (s) for a log of native step `native_dt_s`; see `MODEL_STEP_S`."""
    if native_dt_s >= 0.75 * MODEL_STEP_S:
        return native_dt_s
    return native_dt_s * max(1, round(MODEL_STEP_S / native_dt_s))


@dataclass(frozen=True)
class Prepared:
    """A cleaned log: measurements at their stamps, commands and smoothed pose on a grid.

    Times are seconds from the log's first row (`t_origin` is its stamp). pose_meas yaw is
    unwrapped. smooth: the data-derived grid pose (`PreparedLog.est`), the rows interpolated
    where it is undefined. noise_std: robust measurement noise std (m, m, rad). `log` is the
    shared preparation this is a view of.
    """

    source: str
    units: str
    dt_s: float
    t_origin: float
    t_grid: np.ndarray            # (N,)
    u_grid: np.ndarray            # (N, 2) command averaged over [t_k, t_k + dt)
    smooth: np.ndarray            # (N, 3)
    t_meas: np.ndarray            # (M,) stamps of the kept measurements
    pose_meas: np.ndarray         # (M, 3)
    gap_after: np.ndarray         # (N,) bool: grid point k lies in a gap with no data
    noise_std: np.ndarray         # (3,)
    counts: dict = field(default_factory=dict)
    log: PreparedLog | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t_grid[-1] - self.t_grid[0]) if len(self.t_grid) else 0.0


def view(lg: PreparedLog) -> Prepared:
    """The `Prepared` view of a shared preparation."""
    smooth = lg.est[:, :3].copy()
    for c in range(3):
        bad = ~np.isfinite(smooth[:, c])
        smooth[bad, c] = np.interp(lg.t[bad], lg.row_t, lg.row_pose[:, c])
    noise = np.where(np.isfinite(lg.noise_std), np.maximum(lg.noise_std, 1e-5), 1e-3)
    return Prepared(lg.source, lg.units, lg.dt_s, lg.t_origin, lg.t, lg.u, smooth, lg.row_t,
                    lg.row_pose, lg.gap, noise, lg.counts, lg)


def prepare_arrays(t, pose, u, dt_s: float | None = None, source: str = "",
                   units: str = "pwm") -> Prepared:
    """Clean (t (R,), pose (R, 3), u (R, 2)) rows of a log (`gcs.ident.prepare`) on the
    model-step grid (`model_step` unless `dt_s`)."""
    return view(prepare(t, pose, u, units, dt_s=dt_s or model_step, source=source))


def prepare_log(log, dt_s: float | None = None) -> Prepared:
    """`prepare_arrays` on a `rover_common.pose_log.PoseLog`."""
    return prepare_arrays(log.t, log.pose, log.u, dt_s, source=log.source, units=log.units)
