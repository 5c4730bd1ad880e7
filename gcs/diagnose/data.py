"""The diagnosis's view of a prepared log: a regular grid with data-derived initial states.

The cleaning, the grid, the command averages and the data-derived states are
`gcs.ident.prepare` (the one preparation shared with `gcs.sysid`); this module picks the
diagnosis's grid step (`GRID_STEP_S`, or the log's own step if coarser) and names the arrays
the k-step windows read. Pure numpy (no I/O).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.ident.prepare import HELD_GAP_MAX_S, STATE_HALF_WINDOW_S, PreparedLog
from gcs.ident.prepare import prepare as prepare_shared

__all__ = ["GridLog", "prepare", "prepare_log", "GRID_STEP_S", "HELD_GAP_MAX_S",
           "STATE_HALF_WINDOW_S"]

GRID_STEP_S = 0.05
"""Grid step of the diagnosis (s): its windows are 0.5-2 s long, and a finer grid only costs
simulation steps."""


def grid_step(native_dt_s: float) -> float:
    """The diagnosis's grid step for a log of native step `native_dt_s`."""
    return max(GRID_STEP_S, round(native_dt_s, 4))


@dataclass(frozen=True)
class GridLog:
    """A prepared log. All arrays on the grid ``t`` (N,), seconds from the log's first row.

    pose: (N, 3) measured pose (NaN missing or rejected), yaw unwrapped; u: (N, 2) commands
    averaged over each step; est: (N, 6) data-derived ``[x, y, yaw, vx, vy, yaw_rate]`` (NaN where
    too little data); noise_std: (3,) robust noise std of the pose rows (m, m, rad).
    """

    t: np.ndarray
    pose: np.ndarray
    u: np.ndarray
    est: np.ndarray
    dt: float
    units: str
    noise_std: np.ndarray
    source: str = ""
    counts: dict = field(default_factory=dict)
    row_t: np.ndarray | None = None
    """Stamps of the log's kept pose rows (same origin as `t`), for noise twins."""
    row_noise_std: np.ndarray | None = None
    """(3,) robust noise std of the kept pose rows (m, m, rad), for noise twins."""
    u_known: np.ndarray | None = None
    """(N,) False where the step lies in a gap of the log's rows longer than the pose gap
    threshold and across a command change: the commands there are a guess (the change at the
    gap's middle), not a record (a writer that drops the rows of lost frames also drops the
    command changes during the loss)."""
    throttle_changed_unseen: np.ndarray | None = None
    """(N,) True on the `u_known` gaps across which the throttle changed (the model's wheel
    speed history is in doubt after them)."""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) > 1 else 0.0


def view(lg: PreparedLog) -> GridLog:
    """The `GridLog` view of a shared preparation."""
    return GridLog(lg.t, lg.pose, lg.u, lg.est, lg.dt_s, lg.units, lg.noise_std, lg.source,
                   lg.counts, lg.row_t, lg.noise_std, lg.u_known, lg.throttle_changed_unseen)


def prepare(t, pose, u, units: str = "pwm", dt_s: float | None = None, max_gap_s: float | None = None,
            source: str = "") -> GridLog:
    """Prepare raw log arrays (t (M,), pose (M, 3), u (M, 2)) for the diagnosis."""
    return view(prepare_shared(t, pose, u, units, dt_s=dt_s or grid_step, source=source,
                               max_gap_s=max_gap_s))


def prepare_log(log, dt_s: float | None = None) -> GridLog:
    """`prepare` on a `rover_common.pose_log.PoseLog`."""
    return prepare(log.t, log.pose, log.u, log.units, dt_s=dt_s, source=getattr(log, "source", ""))
