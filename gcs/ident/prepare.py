"""The one log preparation of both identifications (`gcs.sysid` and `gcs.diagnose`).

Pure numpy (no I/O). Rows of a pose log are checked instead of trusted, and every rejection
is counted (`PreparedLog.counts`). The rules, in order:

- rows are ordered by their (finite) stamps; a row whose pose is not finite is dropped
  (``nan``); a row whose stamp equals the previous row's keeps the first (``duplicate``);
- yaw is unwrapped against the median of the last samples (`signals.robust_unwrap`), so one
  wild sample cannot shift the rest by 2 pi;
- stale frames (``stale``): a pose that repeats the previous delivered pose exactly (a real
  mocap always has noise), and the first frame after a gap whose pose is inconsistent with
  the frames after it but close to the frames before it (the packet-loss machine of
  contracts section 4 delivers the stored pre-loss frame with the reconnection stamp);
- outliers (``outlier``): a row further than `signals.OUTLIER_SIGMA` robust standard
  deviations of the residuals (radially in x, y; absolute floors `OUTLIER_FLOOR_M`,
  `OUTLIER_FLOOR_RAD`) from the leave-one-out
  local quadratic through its `LOO_HALF` neighbours on each side (2 `LOO_HALF` on one side
  at an edge of the log or of a gap), the worst rows first; a row with fewer than five
  neighbours on either side cannot be checked and is kept (``unverified``: an isolated row
  is as likely a measurement as an outlier, and the first row of a log sets its time origin). A local
  quadratic follows a curving path where a moving median lags it by millimetres, so the
  floors can stay at the mocap's scale;
- noise: the robust std of third differences of evenly spaced kept rows (`noise_std`);
- the grid: a fixed step `dt_s` from the first kept row to the last. The command of a step
  is the time average of the zero-order-held log commands over ``[t_k, t_k + dt)``
  (sampling the hold at ``t_k`` adds a systematic delay of about dt/2). A gap of the command
  rows longer than the gap threshold across a command change marks its steps unknown
  (``u_known``) and the change is placed at the gap's middle; the same command on both sides
  of a gap up to `HELD_GAP_MAX_S` is a hold. Poses are interpolated linearly between kept
  rows at most the gap threshold apart (NaN across a loss, ``gap``);
- states: `local_states` fits a local quadratic to the kept rows around any time and gives the
  body state ``[x, y, yaw, vx, vy, yaw_rate]`` (velocities in the body frame of the fitted
  point); `PreparedLog.est` holds it at every grid point from a centred window of
  +-`STATE_HALF_WINDOW_S` with data on both sides (NaN elsewhere).

Times are seconds from the log's first row with a finite stamp (`t_origin` is its stamp).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rover_common.angles import wrap_pi

from .signals import OUTLIER_SIGMA, mad_std, robust_unwrap

LOO_HALF = 6
"""Neighbours on each side of a row in its leave-one-out outlier check: with 12 the
prediction's own error adds little to the residual (a test in units of the residual's std is
then nearly one in units of the noise), and 6 rows still span well under a manoeuvre."""
OUTLIER_FLOOR_M = 0.005
"""Smallest position deviation (m, radial) called an outlier."""
OUTLIER_FLOOR_RAD = 0.02
"""Smallest yaw deviation (rad) called an outlier."""
STATE_HALF_WINDOW_S = 0.3
"""Half width of the centred window of the grid state estimate (s)."""
HELD_GAP_MAX_S = 1.0
"""A gap of the command rows up to this long with the same command on both sides counts as a
hold of that command; longer ones, or ones across a command change, do not."""
MIN_ROWS = 20


@dataclass(frozen=True)
class PreparedLog:
    """A cleaned log: the kept rows at their stamps and the fixed-step grid.

    row_t (M,), row_pose (M, 3): kept measurements (yaw unwrapped); t (N,) grid times,
    u (N, 2) commands averaged over each step, pose (N, 3) rows interpolated to the grid (NaN
    across gaps), gap (N,) True where the grid point has no kept row within the gap
    threshold, est (N, 6) data-derived body states, u_known (N,) False where the step's
    commands are a guess (a command record gap), throttle_changed_unseen (N,) True on those
    gaps across which the throttle changed; noise_std (3,) robust noise std (m, m, rad).
    """

    source: str
    units: str
    dt_s: float
    t_origin: float
    row_t: np.ndarray
    row_pose: np.ndarray
    t: np.ndarray
    u: np.ndarray
    pose: np.ndarray
    gap: np.ndarray
    est: np.ndarray
    u_known: np.ndarray
    throttle_changed_unseen: np.ndarray
    noise_std: np.ndarray
    native_dt_s: float
    gap_s: float
    counts: dict = field(default_factory=dict)


def _design(tau: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(tau), tau, tau * tau], axis=-1)


def local_quadratic(t_rows: np.ndarray, y_rows: np.ndarray, t_c: np.ndarray, idx: np.ndarray,
                    use: np.ndarray, min_count: int = 5):
    """Weighted local quadratic fits: at each centre t_c[n] through the rows idx[n, w] where
    use[n, w]. Returns (value (N, C), derivative (N, C)); NaN with fewer than `min_count`
    rows."""
    n = t_c.size
    c = y_rows.shape[1]
    val = np.full((n, c), np.nan)
    der = np.full((n, c), np.nan)
    if n == 0:
        return val, der
    tau = t_rows[idx] - t_c[:, None]
    # scaled time keeps the normal equations well conditioned
    s = np.maximum(np.max(np.where(use, np.abs(tau), 0.0), axis=1), 1e-9)
    v = _design(tau / s[:, None])
    w = use.astype(float)
    a = np.einsum("nw,nwp,nwq->npq", w, v, v)
    b = np.einsum("nw,nwp,nwc->npc", w, v, y_rows[idx])
    ok = w.sum(axis=1) >= min_count
    if ok.any():
        coef = np.linalg.solve(a[ok] + 1e-12 * np.eye(3), b[ok])
        val[ok] = coef[:, 0]
        der[ok] = coef[:, 1] / s[ok, None]
    return val, der


def noise_std(t_rows: np.ndarray, pose_rows: np.ndarray) -> np.ndarray:
    """(3,) robust pose noise std (m, m, rad) from third differences of consecutive rows of
    (nearly) equal spacing: var(d3) = 20 sigma^2 for white noise, and the motion's jerk term is
    negligible at mocap rates. x and y share one value (a mocap's position noise is
    isotropic). NaN with too few evenly spaced rows."""
    if t_rows.size < 10:
        return np.full(3, np.nan)
    d = np.diff(t_rows)
    med = float(np.median(d))
    ok = np.all(np.abs(np.stack([d[:-2], d[1:-1], d[2:]]) - med) < 0.25 * med, axis=0)
    d3 = pose_rows[3:] - 3 * pose_rows[2:-1] + 3 * pose_rows[1:-2] - pose_rows[:-3]
    d3 = d3[ok]
    if d3.shape[0] < 10:
        return np.full(3, np.nan)
    sd = mad_std(d3) / np.sqrt(20.0)
    sxy = float(np.sqrt(0.5 * (sd[0] ** 2 + sd[1] ** 2)))
    return np.array([sxy, sxy, float(sd[2])])


def _loo_outliers(tk: np.ndarray, pk: np.ndarray, ok: np.ndarray, reach_s: float,
                  max_passes: int = 8):
    """Leave-one-out outlier test of the rows. An outlier also pulls its neighbours' fits
    off, so each pass rejects only the rows that fail worst within their neighbourhood and
    the fits are repeated without them. Returns (outlier, unverified)."""
    m = tk.size
    sides = [np.concatenate([np.arange(-LOO_HALF, 0), np.arange(1, LOO_HALF + 1)]),
             np.arange(1, 2 * LOO_HALF + 1), -np.arange(1, 2 * LOO_HALF + 1)]
    windows = []
    for offs in sides:
        raw = np.arange(m)[:, None] + offs[None, :]
        idx_s = np.clip(raw, 0, m - 1)
        windows.append((idx_s, (raw >= 0) & (raw < m) & (np.abs(tk[idx_s] - tk[:, None]) <= reach_s)))
    out = np.zeros(m, bool)
    score = np.zeros(m)
    checked = np.zeros(m, bool)
    for it in range(max_passes):
        good = ok & ~out
        # centred neighbours; at an edge of the log or of a gap, the side that has them
        idx, near = windows[0]
        cnt = [(nr & good[ix]).sum(axis=1) for ix, nr in windows]
        side = np.where(cnt[0] >= 5, 0, np.where(cnt[1] >= cnt[2], 1, 2))
        idx = np.choose(side[:, None], [w[0] for w in windows])
        near = np.choose(side[:, None], [w[1] for w in windows])
        pred, _ = local_quadratic(tk, pk, tk, idx, near & good[idx])
        r = pk - pred
        checked = np.isfinite(r).all(axis=1)
        ref = good & checked
        sx = float(mad_std(np.concatenate([r[ref, 0], r[ref, 1]])))
        sy = float(mad_std(r[ref, 2]))
        thr_xy = max(OUTLIER_SIGMA * sx, OUTLIER_FLOOR_M)
        thr_yaw = max(OUTLIER_SIGMA * sy, OUTLIER_FLOOR_RAD)
        score = np.where(checked & good, np.maximum(np.hypot(r[:, 0], r[:, 1]) / thr_xy,
                                                    np.abs(r[:, 2]) / thr_yaw), 0.0)
        cand = score > 1.0
        if not cand.any():
            break
        if it < max_passes - 1:
            # the worst failing row of each neighbourhood
            cand &= score >= np.max(np.where(near, score[idx], 0.0), axis=1)
        out |= cand
    return out, ok & ~out & ~checked


def _stale_after_gap(tk, pk, rep, gaps, thr):
    """First frames after gaps that fit the frames before better than a backward
    extrapolation of the frames after (the stored pre-loss frame)."""
    stale = np.zeros(tk.size, bool)
    for g in gaps:
        nxt = np.arange(g + 1, min(g + 6, tk.size))
        nxt = nxt[~rep[nxt]]
        if nxt.size < 3:
            continue
        a = np.stack([np.ones(nxt.size), tk[nxt] - tk[g]], axis=1)
        coef, *_ = np.linalg.lstsq(a, pk[nxt], rcond=None)
        d_post = np.abs(pk[g] - coef[0])
        d_pre = np.abs(pk[g] - pk[g - 1])
        if np.any(d_post > thr) and np.sum(d_pre) < np.sum(d_post):
            stale[g] = True
    return stale


def _step_average(t_rows: np.ndarray, u_rows: np.ndarray, grid: np.ndarray, dt: float) -> np.ndarray:
    """Average over [t_k, t_k+dt) of the zero-order hold of (t_rows, u_rows) (first row before)."""
    seg = np.diff(t_rows)
    cum = np.concatenate([np.zeros((1, u_rows.shape[1])), np.cumsum(u_rows[:-1] * seg[:, None], axis=0)])

    def integral(tq):
        i = np.clip(np.searchsorted(t_rows, tq, side="right") - 1, 0, len(t_rows) - 1)
        before = tq < t_rows[0]
        val = cum[i] + u_rows[i] * (tq - t_rows[i])[:, None]
        val[before] = (u_rows[0] * (tq[before] - t_rows[0])[:, None])
        return val

    return (integral(grid + dt) - integral(grid)) / dt


def local_states(row_t: np.ndarray, row_pose: np.ndarray, t_c, back_s: float, fwd_s: float,
                 two_sided: bool = False) -> np.ndarray:
    """(K, 6) body states ``[x, y, yaw, vx, vy, yaw_rate]`` at times t_c from a local quadratic
    through the kept rows within [t - back_s, t + fwd_s]; NaN with fewer than 6 rows there or,
    with `two_sided`, fewer than half the expected rows on either side (the derivatives would
    be extrapolations)."""
    t_c = np.atleast_1d(np.asarray(t_c, float))
    out = np.full((t_c.size, 6), np.nan)
    if row_t.size < 6 or t_c.size == 0:
        return out
    a = np.searchsorted(row_t, t_c - back_s - 1e-12)
    b = np.searchsorted(row_t, t_c + fwd_s + 1e-12, side="right")
    width = int(max(1, np.max(b - a)))
    idx = a[:, None] + np.arange(width)[None, :]
    use = idx < b[:, None]
    idx = np.minimum(idx, row_t.size - 1)
    p, dp = local_quadratic(row_t, row_pose, t_c, idx, use, min_count=6)
    if two_sided:
        native = float(np.median(np.diff(row_t)))
        need = max(2, int(0.5 * min(back_s, fwd_s) / max(native, 1e-9)))
        mid = np.searchsorted(row_t, t_c)
        bad = (mid - a < need) | (b - mid < need)
        p[bad] = np.nan
        dp[bad] = np.nan
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    out[:, 0:3] = p
    out[:, 3] = c * dp[:, 0] + s * dp[:, 1]
    out[:, 4] = -s * dp[:, 0] + c * dp[:, 1]
    out[:, 5] = dp[:, 2]
    return out


def default_gap_s(native_dt_s: float) -> float:
    """Rows further apart than this are a loss: 2.5 native steps, at least 75 ms."""
    return max(2.5 * native_dt_s, 0.075)


def prepare(t, pose, u, units: str = "pwm", dt_s=None, source: str = "",
            max_gap_s: float | None = None) -> PreparedLog:
    """Prepare raw log arrays (t (R,), pose (R, 3), u (R, 2)); see the module docstring.

    dt_s: grid step (s), or a callable native step -> grid step (each stack's default)."""
    name = source or "log"
    t = np.asarray(t, float)
    pose = np.asarray(pose, float)
    u = np.asarray(u, float)
    counts: dict[str, int] = {"rows": int(t.size)}
    ok_t = np.isfinite(t)
    order = np.argsort(np.where(ok_t, t, np.inf), kind="stable")[: int(ok_t.sum())]
    t, pose, u = t[order], pose[order], u[order]
    t_origin = float(t[0]) if t.size else 0.0
    # commands: rows with finite commands, duplicate stamps keep the first
    cu = np.all(np.isfinite(u), axis=1)
    counts["nan_command"] = int((~cu).sum())
    tc, uc = t[cu], u[cu]
    if tc.size == 0:
        raise ValueError(f"{name}: no finite command rows")
    keep = np.concatenate([[True], np.diff(tc) > 0])
    tc, uc = tc[keep], uc[keep]
    # poses
    fp = np.all(np.isfinite(pose), axis=1)
    counts["nan"] = int((~fp).sum())
    tp, pp = t[fp], pose[fp]
    keep = np.concatenate([[True], np.diff(tp) > 0]) if tp.size else np.zeros(0, bool)
    counts["duplicate"] = int((~keep).sum())
    tp, pp = tp[keep], pp[keep].copy()
    if tp.size < MIN_ROWS:
        raise ValueError(f"{name}: only {tp.size} usable pose rows (need at least {MIN_ROWS})")
    pp[:, 2] = robust_unwrap(wrap_pi(pp[:, 2]))
    native = float(np.median(np.diff(tp)))
    gap = float(max_gap_s) if max_gap_s else default_gap_s(native)
    # stale frames
    rep = np.concatenate([[False], np.all(np.diff(pp, axis=0) == 0, axis=1)])
    sig = noise_std(tp[~rep], pp[~rep])
    sig = np.where(np.isfinite(sig), sig, 1e-3)
    gaps = np.flatnonzero(np.diff(tp) > gap) + 1
    thr = np.maximum(OUTLIER_SIGMA * sig, [OUTLIER_FLOOR_M, OUTLIER_FLOOR_M, OUTLIER_FLOOR_RAD])
    gap_stale = _stale_after_gap(tp, pp, rep, gaps, thr) & ~rep
    stale = rep | gap_stale
    counts["stale"] = int(stale.sum())
    counts["stale_repeat"] = int(rep.sum())
    counts["stale_after_gap"] = int(gap_stale.sum())
    counts["gaps"] = int(gaps.size)
    # outliers
    out, unver = _loo_outliers(tp, pp, ~stale, (LOO_HALF + 1) * max(native, 0.5 * gap))
    counts["outlier"] = int(out.sum())
    counts["unverified"] = int(unver.sum())
    good = ~stale & ~out
    tm, pm = tp[good], pp[good]
    counts["kept"] = int(good.sum())
    if tm.size < MIN_ROWS:
        raise ValueError(f"{name}: only {tm.size} pose rows pass the checks (need at least {MIN_ROWS})")
    noise = noise_std(tm, pm)
    # the grid
    dt = float(dt_s(native) if callable(dt_s) else dt_s if dt_s else native)
    gap = max(gap, 1.5 * dt)
    # the grid spans the kept rows: a noise twin of the kept rows (`gcs.diagnose.core.
    # kstep_floor`) then lands on the same grid
    t_first, t_last = float(tm[0]), float(tm[-1])
    n = int(np.floor((t_last - t_first) / dt + 1e-9)) + 1
    grid = t_first + dt * np.arange(n)
    j = np.clip(np.searchsorted(tm, grid, side="right"), 1, tm.size - 1)
    ta, tb = tm[j - 1], tm[j]
    a = np.clip((grid - ta) / np.maximum(tb - ta, 1e-12), 0.0, 1.0)
    gp = pm[j - 1] + (pm[j] - pm[j - 1]) * a[:, None]
    off_grid = ((tb - ta) > gap) | (grid < tm[0] - 1e-9) | (grid > tm[-1] + 1e-9)
    gp[off_grid] = np.nan
    counts["grid_missing"] = int(off_grid.sum())
    jm = np.searchsorted(tm, grid)
    dist = np.minimum(np.abs(tm[np.clip(jm, 0, tm.size - 1)] - grid),
                      np.abs(tm[np.clip(jm - 1, 0, tm.size - 1)] - grid))
    in_gap = dist > gap
    # command record gaps
    u_known = np.ones(n, bool)
    thr_unseen = np.zeros(n, bool)
    dc = np.diff(tc)
    mids = []
    for i in np.flatnonzero(dc > gap):
        # the same command on both sides of a short gap was held through it (a change and a
        # change back inside a loss is rare); a differing one changed at an unknown time
        if dc[i] <= HELD_GAP_MAX_S and np.all(uc[i] == uc[i + 1]):
            continue
        sel = (grid < tc[i + 1]) & (grid + dt > tc[i])
        u_known[sel] = False
        if uc[i, 1] != uc[i + 1, 1]:
            thr_unseen[sel] = True
        mids.append(i)
    if mids:
        # the model runs through the gap (the wheel speed carries the throttle history):
        # switch at the gap's middle, which halves the expected error of holding the last row
        mids = np.asarray(mids)
        tc = np.insert(tc, mids + 1, 0.5 * (tc[mids] + tc[mids + 1]))
        uc = np.insert(uc, mids + 1, uc[mids + 1], axis=0)
    ug = _step_average(tc, uc, grid, dt)
    u_known[grid > tc[-1] + gap] = False
    counts["command_gap_steps"] = int((~u_known).sum())
    est = local_states(tm, pm, grid, STATE_HALF_WINDOW_S, STATE_HALF_WINDOW_S, two_sided=True)
    return PreparedLog(source, units, dt, t_origin, tm - t_origin, pm, grid - t_origin, ug, gp,
                       in_gap, est, u_known, thr_unseen, noise, native, gap, counts)
