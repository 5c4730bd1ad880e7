"""Log preparation for the diagnosis: a regular grid, cleaned poses, data-derived initial states.

Pure numpy (no I/O). The steps, in order:

- rows with a non-finite stamp or pose are dropped, duplicate stamps keep their first row; yaw is
  unwrapped against a running median so one outlier cannot shift the rest by 2 pi
  (`gcs.ident.signals.robust_unwrap`, shared with `gcs.sysid`);
- the grid has step `dt_s` (default: 0.05 s, or the log's own step if coarser); the command of a
  grid step is the time average of the zero-order-held log commands over ``[t_k, t_k + dt)``
  (sampling the ZOH at ``t_k`` instead would add a systematic delay of about dt/2, which the
  `latency` candidate would then "find");
- poses are linearly interpolated to the grid between rows at most `max_gap_s` apart (NaN
  across packet losses);
- outliers (and the stale frame delivered at a reconnection) are rejected against a
  leave-one-out local quadratic fit, more than `OUTLIER_SIGMA` robust standard deviations off;
- at every grid point a local quadratic fit over +-`STATE_HALF_WINDOW_S` gives the initial body
  state ``[x, y, yaw, vx, vy, yaw_rate]`` the k-step predictions start from (the velocities in
  the body frame of the measured point).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.ident.signals import OUTLIER_SIGMA, mad_std, robust_unwrap

STATE_HALF_WINDOW_S = 0.3
LOO_HALF_WINDOW = 4
HELD_GAP_MAX_S = 1.0
"""A gap of the log's rows up to this long with the same command on both sides counts as a
hold of that command (recorded); longer ones, or ones across a command change, do not."""


@dataclass(frozen=True)
class GridLog:
    """A prepared log. All arrays on the grid ``t`` (N,), seconds from the log's first row.

    pose: (N, 3) measured pose (NaN missing or rejected), yaw unwrapped; u: (N, 2) commands
    averaged over each step; est: (N, 6) data-derived ``[x, y, yaw, vx, vy, yaw_rate]`` (NaN where
    too little data); noise_std: (3,) robust noise std (m, m, rad).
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
    """Stamps of the log's valid pose rows (same origin as `t`), for noise twins."""
    row_noise_std: np.ndarray | None = None
    """(3,) robust noise std of the raw pose rows (third differences), m, m, rad."""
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


def _step_average(t_rows: np.ndarray, u_rows: np.ndarray, grid: np.ndarray, dt: float) -> np.ndarray:
    """Average over [t_k, t_k+dt) of the zero-order hold of (t_rows, u_rows) (first row before)."""
    # cumulative integral of the ZOH signal at arbitrary times
    seg = np.diff(t_rows)
    cum = np.concatenate([np.zeros((1, u_rows.shape[1])), np.cumsum(u_rows[:-1] * seg[:, None], axis=0)])

    def integral(tq):
        i = np.clip(np.searchsorted(t_rows, tq, side="right") - 1, 0, len(t_rows) - 1)
        before = tq < t_rows[0]
        val = cum[i] + u_rows[i] * (tq - t_rows[i])[:, None]
        val[before] = (u_rows[0] * (tq[before] - t_rows[0])[:, None])
        return val

    return (integral(grid + dt) - integral(grid)) / dt


def _local_poly(y: np.ndarray, half: int, exclude_centre: bool, deg: int = 2):
    """Masked local polynomial fit at every index. y (N, C) with NaN; returns coef (N, C, deg+1)
    in units of samples (value, first, second derivative/2 ...) and the number of points used."""
    n, c = y.shape
    offs = np.arange(-half, half + 1)
    if exclude_centre:
        offs = offs[offs != 0]
    pad = np.full((half, c), np.nan)
    yp = np.concatenate([pad, y, pad])
    idx = np.arange(n)[:, None] + half + offs[None, :]
    ys = yp[idx]                                  # (N, W, C)
    w = np.isfinite(ys).astype(float)
    ys = np.where(w > 0, ys, 0.0)
    v = np.stack([offs.astype(float) ** p for p in range(deg + 1)], axis=-1)  # (W, P)
    coef = np.full((n, c, deg + 1), np.nan)
    cnt = w.sum(axis=1)                           # (N, C)
    for ch in range(c):
        a = np.einsum("nw,wp,wq->npq", w[:, :, ch], v, v)
        b = np.einsum("nw,wp,nw->np", w[:, :, ch], v, ys[:, :, ch])
        ok = cnt[:, ch] >= deg + 3
        # spread check: need points on both sides
        a_ok = a[ok] + 1e-9 * np.eye(deg + 1)
        coef[ok, ch] = np.linalg.solve(a_ok, b[ok][..., None])[..., 0]
    return coef, cnt


def _mad_std(r: np.ndarray) -> float:
    r = r[np.isfinite(r)]
    if r.size < 5:
        return float("nan")
    return float(mad_std(r))


def _row_noise(tp: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """Robust pose noise std of the raw rows from third differences of consecutive rows of
    (nearly) equal spacing: var(d3) = 20 sigma^2 for white noise, the motion's jerk term is
    negligible at mocap rates."""
    if tp.size < 10:
        return np.full(3, np.nan)
    d = np.diff(tp)
    med = float(np.median(d))
    ok = np.all(np.abs(np.stack([d[:-2], d[1:-1], d[2:]]) - med) < 0.25 * med, axis=0)
    d3 = pp[3:] - 3 * pp[2:-1] + 3 * pp[1:-2] - pp[:-3]
    d3 = d3[ok]
    if d3.shape[0] < 10:
        return np.full(3, np.nan)
    mad = 1.4826 * np.median(np.abs(d3 - np.median(d3, axis=0)), axis=0) / np.sqrt(20.0)
    sxy = float(np.sqrt(0.5 * (mad[0] ** 2 + mad[1] ** 2)))
    return np.array([sxy, sxy, float(mad[2])])


def prepare(t, pose, u, units: str = "pwm", dt_s: float | None = None, max_gap_s: float | None = None,
            source: str = "") -> GridLog:
    """Prepare raw log arrays (t (M,), pose (M, 3), u (M, 2)) for the diagnosis."""
    t = np.asarray(t, float)
    pose = np.asarray(pose, float)
    u = np.asarray(u, float)
    counts: dict[str, int] = {"rows": int(t.size)}
    ok_t = np.isfinite(t)
    order = np.argsort(np.where(ok_t, t, np.inf), kind="stable")[: int(ok_t.sum())]
    t, pose, u = t[order], pose[order], u[order]
    t_start = float(t[0]) if t.size else 0.0
    # commands: rows with finite commands, duplicate stamps keep the first
    cu = np.all(np.isfinite(u), axis=1)
    tc, uc = t[cu], u[cu]
    if tc.size == 0:
        raise ValueError(f"{source or 'log'}: no finite command rows")
    keep = np.concatenate([[True], np.diff(tc) > 0])
    tc, uc = tc[keep], uc[keep]
    # poses
    fp = np.all(np.isfinite(pose), axis=1)
    counts["nan"] = int((~fp).sum())
    tp, pp = t[fp], pose[fp]
    keep = np.concatenate([[True], np.diff(tp) > 0]) if tp.size else np.zeros(0, bool)
    counts["duplicate"] = int((~keep).sum())
    tp, pp = tp[keep], pp[keep].copy()
    if tp.size < 20:
        raise ValueError(f"{source or 'log'}: only {tp.size} valid pose rows (need at least 20)")
    # exact repeats of the previous pose are stale frames (a live mocap always has noise)
    rep = np.concatenate([[False], np.all(np.diff(pp, axis=0) == 0, axis=1)])
    native = float(np.median(np.diff(tp)))
    gap = float(max_gap_s) if max_gap_s else max(2.5 * native, 0.075)
    # the first frame after a gap may be the stale frame stored at the loss (contracts 4)
    after_gap = np.concatenate([[False], np.diff(tp) > gap])
    drop = rep | after_gap
    counts["stale"] = int(drop.sum())
    tp, pp = tp[~drop], pp[~drop]
    pp[:, 2] = robust_unwrap(pp[:, 2])
    row_noise = _row_noise(tp, pp)
    dt = float(dt_s) if dt_s else max(0.05, round(native, 4))
    gap = max(gap, 1.5 * dt)
    grid = np.arange(tp[0], tp[-1] - 1e-9, dt)
    # pose interpolation between neighbouring rows not further apart than `gap`
    j = np.clip(np.searchsorted(tp, grid, side="right"), 1, len(tp) - 1)
    ta, tb = tp[j - 1], tp[j]
    a = np.clip((grid - ta) / np.maximum(tb - ta, 1e-12), 0.0, 1.0)
    gp = pp[j - 1] + (pp[j] - pp[j - 1]) * a[:, None]
    bad = (tb - ta) > gap
    gp[bad] = np.nan
    counts["grid_missing"] = int(bad.sum())
    # command record gaps: a step overlapping a gap of the command rows longer than `gap`
    u_known = np.ones(grid.size, bool)
    thr_unseen = np.zeros(grid.size, bool)
    dc = np.diff(tc)
    mids = []
    for i in np.flatnonzero(dc > gap):
        # the same command on both sides of a short gap was held through it (a change and a
        # change back inside a loss is rare); a differing one changed at an unknown time
        if dc[i] <= HELD_GAP_MAX_S and np.all(uc[i] == uc[i + 1]):
            continue
        in_gap = (grid < tc[i + 1]) & (grid + dt > tc[i])
        u_known[in_gap] = False
        if uc[i, 1] != uc[i + 1, 1]:
            thr_unseen[in_gap] = True
        mids.append(i)
    if mids:
        # the model still runs through the gap (the wheel speed carries the throttle history):
        # switch at the gap's middle, which halves the expected error of holding the last row
        mids = np.asarray(mids)
        tc = np.insert(tc, mids + 1, 0.5 * (tc[mids] + tc[mids + 1]))
        uc = np.insert(uc, mids + 1, uc[mids + 1], axis=0)
    ug = _step_average(tc, uc, grid, dt)
    u_known[grid > tc[-1] + gap] = False
    counts["command_gap_steps"] = int((~u_known).sum())
    # outliers: leave-one-out local quadratic prediction
    n_out = 0
    noise = np.full(3, np.nan)
    for _ in range(2):
        coef, _cnt = _local_poly(gp, LOO_HALF_WINDOW, exclude_centre=True)
        res = gp - coef[:, :, 0]
        unverified = np.isfinite(gp).all(axis=1) & ~np.isfinite(res).all(axis=1)
        gp[unverified] = np.nan
        sx = _mad_std(np.concatenate([res[:, 0], res[:, 1]]))
        sy = _mad_std(res[:, 2])
        rx = np.hypot(res[:, 0], res[:, 1])
        # absolute floors: a local quadratic cannot follow fast manoeuvres of a precise mocap
        out = (rx > max(OUTLIER_SIGMA * sx * 1.2, 0.005)) | (np.abs(res[:, 2]) > max(OUTLIER_SIGMA * sy, 0.02))
        out &= np.isfinite(res).all(axis=1)
        n_out += int(out.sum())
        gp[out] = np.nan
        noise = np.array([sx, sx, sy])
        if not out.any():
            break
    # LOO prediction variance inflation (~1.3 for a quadratic over 8 points): report pose noise
    noise = noise / 1.35
    counts["outliers"] = n_out
    half = max(3, int(round(STATE_HALF_WINDOW_S / dt)))
    coef, _cnt = _local_poly(gp, half, exclude_centre=False)
    # both sides of the window must hold data, or the derivatives are extrapolations
    fin = np.isfinite(gp).all(axis=1).astype(float)
    ker = np.ones(half)
    left = np.convolve(np.concatenate([np.zeros(half), fin]), ker, "valid")[:-1]
    right = np.convolve(np.concatenate([fin, np.zeros(half)]), ker, "valid")[1:]
    two_sided = (left >= half // 2 + 1) & (right >= half // 2 + 1) & (fin > 0)
    coef[~two_sided] = np.nan
    est = np.full((grid.size, 6), np.nan)
    est[:, 0:3] = coef[:, :, 0]
    xd, yd, psid = coef[:, 0, 1] / dt, coef[:, 1, 1] / dt, coef[:, 2, 1] / dt
    psi = est[:, 2]
    c, s = np.cos(psi), np.sin(psi)
    est[:, 3] = c * xd + s * yd
    est[:, 4] = -s * xd + c * yd
    est[:, 5] = psid
    return GridLog(grid - t_start, gp, ug, est, dt, units, noise, source, counts, tp - t_start, row_noise,
                   u_known, thr_unseen)


def prepare_log(log, dt_s: float | None = None) -> GridLog:
    """`prepare` on a `rover_common.pose_log.PoseLog`."""
    return prepare(log.t, log.pose, log.u, log.units, dt_s=dt_s, source=getattr(log, "source", ""))
