"""Pose-log pre-processing for identification (thesis 4.1.2), distrusting the log's rows.

Thesis: unwrap the yaw, smooth with a moving median, resample to a fixed step. Here the rows
are also checked instead of trusted, and every rejection is counted:

- NaN: a row whose pose is not finite.
- duplicate: a row whose stamp equals the previous row's (the first is kept).
- stale: a pose that repeats the previous delivered pose exactly (a real mocap never does with
  noise), or the first frame after a gap whose pose is inconsistent with the frames after it
  but close to the frames before it (the packet-loss machine of contracts section 4 delivers
  the stored pre-loss frame with the reconnection stamp).
- outlier: robust residual against a local moving-median smoother above `outlier_sigma`
  robust standard deviations (MAD) in any channel (`gcs.ident.signals.OUTLIER_SIGMA`).

Measurements stay at their own stamps; the fixed-step grid carries the commands (zero-order
hold of the last row's command at or before each grid time) and the smoothed pose.
Pure functions of arrays (no I/O).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.ident.signals import OUTLIER_SIGMA, mad_std, robust_unwrap
from rover_common.angles import wrap_pi

OUTLIER_FLOOR = np.array([0.01, 0.01, 0.02])
"""Smallest deviation from the local median called an outlier (m, m, rad)."""
MEDIAN_WINDOW_S = 0.15
"""Moving-median window (s); at least 5 samples."""


@dataclass(frozen=True)
class Prepared:
    """A cleaned log: measurements at their stamps, commands and smoothed pose on a grid.

    Times are seconds from the first kept row (`t_origin` is that row's stamp in the log).
    pose_meas yaw is unwrapped. noise_std: robust measurement noise std (m, m, rad).
    """

    source: str
    units: str
    dt_s: float
    t_origin: float
    t_grid: np.ndarray            # (N,)
    u_grid: np.ndarray            # (N, 2) command held over [t_k, t_k + dt)
    smooth: np.ndarray            # (N, 3) moving-median pose resampled to the grid
    t_meas: np.ndarray            # (M,) stamps of the kept measurements
    pose_meas: np.ndarray         # (M, 3)
    gap_after: np.ndarray         # (N,) bool: grid point k lies in/after a gap with no data
    noise_std: np.ndarray         # (3,)
    counts: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t_grid[-1] - self.t_grid[0]) if len(self.t_grid) else 0.0


def moving_median(t: np.ndarray, v: np.ndarray, window_s: float) -> np.ndarray:
    """Centered moving median of (M, C) samples over +-window_s/2 in time (by index count)."""
    m = v.shape[0]
    if m == 0:
        return v.copy()
    dt = float(np.median(np.diff(t))) if m > 1 else 1.0
    half = max(2, int(round(0.5 * window_s / max(dt, 1e-6))))
    pad = np.concatenate([np.repeat(v[:1], half, 0), v, np.repeat(v[-1:], half, 0)], axis=0)
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1, axis=0)  # (M, C, W)
    return np.median(win, axis=-1)


def noise_std_estimate(t: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Measurement-noise std per channel from second differences (robust, MAD).

    For white noise of std s on a smooth signal the second difference has std s*sqrt(6).
    """
    if pose.shape[0] < 5:
        return np.full(3, 1e-3)
    d2 = pose[2:] - 2 * pose[1:-1] + pose[:-2]
    return np.maximum(mad_std(d2) / np.sqrt(6.0), 1e-5)


def prepare_arrays(t, pose, u, dt_s: float | None = None, source: str = "", units: str = "pwm",
                   outlier_sigma: float = OUTLIER_SIGMA,
                   median_window_s: float = MEDIAN_WINDOW_S) -> Prepared:
    """Clean (t (R,), pose (R, 3), u (R, 2)) rows of a log; see the module docstring."""
    t = np.asarray(t, float)
    pose = np.asarray(pose, float).copy()
    u = np.asarray(u, float)
    rows = t.shape[0]
    counts = {"rows": int(rows)}
    # commands: every row with finite commands counts (the commands are the GCS's own)
    u_ok = np.all(np.isfinite(u), axis=1) & np.isfinite(t)
    counts["nan_command"] = int((~u_ok).sum())
    finite = np.all(np.isfinite(pose), axis=1) & np.isfinite(t)
    counts["nan"] = int((~finite).sum())
    keep = finite.copy()
    # duplicate stamps: keep the first
    dup = np.zeros(rows, bool)
    dup[1:] = np.diff(t) <= 1e-9
    dup &= keep
    counts["duplicate"] = int(dup.sum())
    keep &= ~dup
    idx = np.flatnonzero(keep)
    if idx.size < 10:
        raise ValueError(f"{source}: only {idx.size} usable pose rows (need at least 10)")
    tk, pk = t[idx], pose[idx]
    pk[:, 2] = robust_unwrap(wrap_pi(pk[:, 2]))
    # exact repeats of the previous pose: stale
    rep = np.zeros(idx.size, bool)
    rep[1:] = np.all(pk[1:] == pk[:-1], axis=1)
    dt_med = float(np.median(np.diff(tk)))
    sig = noise_std_estimate(tk[~rep], pk[~rep])
    # gap-then-inconsistent frames: stale
    gap_stale = np.zeros(idx.size, bool)
    gaps = np.flatnonzero(np.diff(tk) > 2.5 * dt_med) + 1   # first frame after each gap
    thr = np.maximum(outlier_sigma * sig, OUTLIER_FLOOR)
    for g in gaps:
        nxt = np.arange(g + 1, min(g + 6, idx.size))
        nxt = nxt[~rep[nxt]]
        if nxt.size < 3:
            continue
        # backward linear extrapolation from the frames after the gap
        A = np.stack([np.ones(nxt.size), tk[nxt] - tk[g]], axis=1)
        coef, *_ = np.linalg.lstsq(A, pk[nxt], rcond=None)
        d_post = np.abs(pk[g] - coef[0])
        d_pre = np.abs(pk[g] - pk[g - 1])
        if np.any(d_post > thr) and np.sum(d_pre) < np.sum(d_post):
            gap_stale[g] = True
    stale = rep | gap_stale
    counts["stale"] = int(stale.sum())
    counts["stale_repeat"] = int(rep.sum())
    counts["stale_after_gap"] = int((gap_stale & ~rep).sum())
    counts["gaps"] = int(gaps.size)
    ok = ~stale
    # outliers against a moving median, iterated twice (the median of a cleaner series)
    out = np.zeros(idx.size, bool)
    for _ in range(2):
        sel = ok & ~out
        med = moving_median(tk[sel], pk[sel], median_window_s)
        medi = np.stack([np.interp(tk, tk[sel], med[:, c]) for c in range(3)], axis=1)
        r = pk - medi
        s = np.maximum(mad_std(r[sel]), 1e-5)
        # floor: a moving median lags a curving trajectory by millimetres, which a sub-mm
        # mocap's MAD would otherwise call outliers
        thr_o = np.maximum(outlier_sigma * s, OUTLIER_FLOOR)
        out = ok & np.any(np.abs(r) > thr_o, axis=1)
    counts["outlier"] = int(out.sum())
    good = ok & ~out
    tm, pm = tk[good], pk[good]
    counts["kept"] = int(good.sum())
    noise = noise_std_estimate(tm, pm)
    # grid
    t0 = float(tm[0])
    if dt_s is None:
        dt_s = dt_med if dt_med >= 0.015 else dt_med * max(1, round(0.02 / dt_med))
    dt_s = float(dt_s)
    t_end = float(tm[-1])
    n = int(np.floor((t_end - t0) / dt_s + 1e-9)) + 1
    tg = t0 + dt_s * np.arange(n)
    iu = np.flatnonzero(u_ok)
    j = np.searchsorted(t[iu], tg + 1e-9, side="right") - 1
    ug = u[iu[np.maximum(j, 0)]]
    med = moving_median(tm, pm, median_window_s)
    smooth = np.stack([np.interp(tg, tm, med[:, c]) for c in range(3)], axis=1)
    # grid points with no measurement within 2.5 median steps: in a gap
    jm = np.searchsorted(tm, tg)
    dist = np.minimum(np.abs(tm[np.clip(jm, 0, tm.size - 1)] - tg),
                      np.abs(tm[np.clip(jm - 1, 0, tm.size - 1)] - tg))
    gap = dist > 2.5 * dt_med
    return Prepared(source, units, dt_s, t0, tg - t0, ug, smooth, tm - t0, pm, gap, noise, counts)


def prepare_log(log, dt_s: float | None = None, **kw) -> Prepared:
    """`prepare_arrays` on a `rover_common.pose_log.PoseLog`."""
    return prepare_arrays(log.t, log.pose, log.u, dt_s, source=log.source, units=log.units, **kw)
