"""The throttle dead band, the throttle lag and the longitudinal forces: from poses and commands.

Along the car's axis the driving force, the friction and the steered wheels' drag balance the
inertia. With the DART authors' structure (a motor force that falls off with speed above a
dead band, Coulomb and viscous friction),

    m (u' - v r) = (a_m - b_m u) max(u_f - d, 0) - a_f - c_f u - d_f u^2 - k_s |s| u - k_r r^2,

where u, v are the pose point's forward and sideways speeds in its own frame, r the yaw rate,
u_f the throttle command through a first-order lag of time constant `lag_s`, d the dead band and
s the steering command, both in normalized units (throttle 0 at rest: `DEADBAND_GRID` is in
those units, so PWM logs are not for this function). `k_s |s| u` is the steered wheels' drag and `k_r r^2` the front tyres'
cornering force turned against the motion together with the point's offset from the centre of
mass (whose centripetal acceleration it measures); both are nuisance terms here. For a fixed
(d, lag) the balance is linear in its coefficients, so (d, lag) are profiled on a grid and the
coefficients fitted by least squares over the samples moving forward at `min_speed_mps` or more
(the Coulomb force then has its sign, and the direction of travel is defined).

The dead band separates from the Coulomb force only where the car coasts: above the dead band
their effects share a constant, so a log without coasting at speed determines only their sum
and the profile is flat over the dead band (a clear error, `MIN_COAST_S`). Where the samples
cannot separate a nuisance term from the rest (a steering drag at one steering command is a
viscous friction), that term is left out and folds into the others (`NUISANCE`); a drive term
they cannot separate is an error. Speeds and the yaw rate come from a local quadratic
through the prepared log's kept rows over +-`HALF_WINDOW_S`, the acceleration from their
central difference on the grid: both symmetric, so they shift no timing and the lag is the
command's.

Several logs of one car share the coefficients. The interval is a block bootstrap over
`block_s` blocks of each log, each draw profiled again (`block_bootstrap`), and with three logs
or more it is stretched to the jackknife over logs (logs of one car, days apart, disagree by
more than their blocks vary). An estimate at the edge of its search grid is an error, not an
estimate. The lag is that of one first-order filter; a drive with a chain of them (an ESC, a
motor, a wheel) reads as one lag near their sum, biased by what the chain's shape adds, which
the block bootstrap does not see: on two 60-s drives of our own simulator (a wheel-speed state
behind the drivetrain's lag) its interval can miss the lag, on three the
jackknife covers it (`tests/test_drive_force.py`).

Pure numpy: no I/O, no clocks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.ndimage import convolve1d

from .block_bootstrap import block_counts, jackknife_halfwidth, widen
from .predict import lagged_command
from .prepare import PreparedLog, local_states

MIN_SPEED_MPS = 0.25
"""Samples slower than this (or reversing) are left out: the Coulomb force's sign and the
static friction of a car at rest are not in the balance."""
HALF_WINDOW_S = 0.1
"""Half width of the local quadratic of the speeds and yaw rate (s)."""
DEADBAND_GRID = np.round(np.arange(0.0, 0.4001, 0.005), 6)
"""The dead bands profiled (command units; normalized throttle for DART)."""
LAG_GRID_S = np.round(np.arange(0.0, 0.2001, 0.01), 6)
"""The throttle lags profiled (s)."""
MIN_BLOCKS = 4
"""Fewer blocks than this with samples give no estimate (the interval needs their spread)."""
MAX_CONDITION = 1e5
"""A normal matrix (columns scaled to unit norm) at the estimate worse conditioned than this
names the terms of its weakest direction: the samples do not separate them (the fall-off and
the viscous friction at one speed, the steering drag and the viscous friction at one steering
command). A `NUISANCE` term among them is left out; otherwise it is an error."""
MIN_COAST_S = 1.0
"""The samples with the lagged throttle at or below the dead band's estimate (coasting, moving)
must span this long (s): only they tell the dead band from the Coulomb force, whose effects
above the dead band share a constant (without them the profile is flat over the dead band)."""
BOOT_CHUNK = 20
"""Bootstrap draws whose normal equations are summed in one product (memory against speed)."""
TERMS = ("gain_n", "falloff_n_s_per_m", "coulomb_n", "viscous_n_s_per_m", "quadratic_n_s2_per_m2",
         "steer_drag_n_s_per_m", "turn_drag_n_s2")
"""The fitted coefficients, in the order of the balance's terms (per unit command where a
command enters)."""
NUISANCE = ("steer_drag_n_s_per_m", "turn_drag_n_s2", "quadratic_n_s2_per_m2")
"""Terms that may be left out (held at 0) where the samples cannot separate them from the rest:
each then folds into the terms it is confounded with, for the regime the logs drove (a steering
drag at one steering command is a viscous friction). The drive's own terms are never left out."""


@dataclass(frozen=True)
class DriveForce:
    """The dead band (command units) and the throttle lag (s), each with its interval at
    `level`; the coefficients `TERMS` (N-based units, at the given mass) at the estimate; the
    motor force's fall-off speed a_m / b_m (m/s) with its interval; the residual force's RMS
    (N); the samples, blocks and logs used; the `NUISANCE` terms left out (held at 0)."""
    deadband: float
    deadband_lo: float
    deadband_hi: float
    lag_s: float
    lag_lo_s: float
    lag_hi_s: float
    gain_n: float
    gain_lo_n: float
    gain_hi_n: float
    coulomb_n: float
    coulomb_lo_n: float
    coulomb_hi_n: float
    v_free_mps: float
    v_free_lo_mps: float
    v_free_hi_mps: float
    coefficients: dict
    rms_n: float
    n_samples: int
    n_blocks: int
    n_logs: int
    level: float
    left_out: tuple = ()


KEEP_EDGE_S = 0.25
"""A sample this close to the edge of a `keep` interval (s) is not used: its speeds, acceleration
and smoothed terms reach that far (`HALF_WINDOW_S`, `smoothing_weights`), so none reads outside."""


def samples(prep: PreparedLog, min_speed_mps: float = MIN_SPEED_MPS, keep=None) -> dict:
    """The balance's measured parts at the middle of each grid step of one prepared log (a
    step's command is its mean over the step): forward speed `u` (m/s), axial acceleration `a`
    (u' - v r, m/s^2), yaw rate `r` (rad/s), commands `steer`, `throttle`, times `t` (s), and
    `use` (the samples the balance covers: with `keep` [(t0, t1) (s), ...] on the log's clock,
    only those inside an interval by `KEEP_EDGE_S`)."""
    t = prep.t + 0.5 * prep.dt_s
    est = local_states(prep.row_t, prep.row_pose, t, HALF_WINDOW_S, HALF_WINDOW_S, two_sided=True)
    u, v, r = est[:, 3], est[:, 4], est[:, 5]
    a = (np.gradient(u, t) if u.size > 1 else np.full_like(u, np.nan)) - v * r
    with np.errstate(invalid="ignore"):
        use = np.isfinite(u) & np.isfinite(a) & np.isfinite(r) & (u >= min_speed_mps) & prep.u_known
    if keep is not None:
        inside = np.zeros_like(use)
        for t0, t1 in _merged(keep):
            inside |= (t >= t0 + KEEP_EDGE_S) & (t <= t1 - KEEP_EDGE_S)
        use &= inside
    return {"u": u, "a": a, "r": r, "steer": prep.u[:, 0], "throttle": prep.u[:, 1], "t": t,
            "dt_s": prep.dt_s, "use": use}


def _merged(intervals) -> list[tuple[float, float]]:
    """`intervals` [(t0, t1), ...] sorted, with touching or overlapping ones joined (a shared
    edge is no edge)."""
    out: list[list[float]] = []
    for t0, t1 in sorted((float(a), float(b)) for a, b in intervals):
        if out and t0 <= out[-1][1] + 1e-9:
            out[-1][1] = max(out[-1][1], t1)
        else:
            out.append([t0, t1])
    return [(a, b) for a, b in out]


def smoothing_weights(dt_s: float) -> np.ndarray:
    """The grid weights that match the acceleration's smoothing: a local quadratic's slope over
    +-`HALF_WINDOW_S` is the velocity averaged with the kernel h^2 - s^2, and its central
    difference averages that over +-dt_s, so the acceleration is the force so averaged and the
    balance's terms are averaged alike (unsmoothed terms against a smoothed acceleration would
    read the blur as a lag)."""
    k = max(1, int(round(HALF_WINDOW_S / dt_s)))
    j = np.arange(-k, k + 1, dtype=float)
    w = np.convolve(k * k - j * j, [0.25, 0.5, 0.25])    # the central difference averages over +-dt
    return w / w.sum()


def _smooth(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return convolve1d(x, w, axis=-1, mode="nearest")


def _fixed_columns(s: dict, w: np.ndarray) -> np.ndarray:
    u = s["u"]
    cols = np.stack([-np.ones_like(u), -u, -u * u, -np.abs(s["steer"]) * u, -s["r"] ** 2])
    return _smooth(np.nan_to_num(cols), w)[:, s["use"]].T


def _block_moments(data: list[dict], mass_kg: float, block_s: float):
    """Per (lag, dead band, block) normal matrices (L, D, B, p, p), right-hand sides (L, D, B, p)
    and target squares (B,), each block's log (B,), the samples and the logs with samples."""
    blocks, logs, n, n_logs = [], [], 0, 0
    for i, s in enumerate(data):
        k = s["use"]
        if not k.any():
            continue
        n += int(k.sum())
        n_logs += 1
        t = s["t"][k]
        lab = ((t - t[0]) // block_s).astype(int)
        w = smoothing_weights(s["dt_s"])
        u_all = np.nan_to_num(s["u"])
        on = []
        # the step means of the lagged command, the integrator's (`predict.lagged_command`)
        for lagged in lagged_command(s["throttle"], LAG_GRID_S[:, None], s["dt_s"]):
            e = np.maximum(lagged[None, :] - DEADBAND_GRID[:, None], 0.0)
            on.append((_smooth(e, w)[:, k], _smooth(-u_all[None, :] * e, w)[:, k]))   # (D, n) each
        blocks.append((lab, _fixed_columns(s, w), mass_kg * s["a"][k], on))
        logs += [i] * int(np.unique(lab).size)
    if not blocks:
        return None
    n_b = len(logs)
    p = 2 + blocks[0][1].shape[1]
    xtx = np.zeros((LAG_GRID_S.size, DEADBAND_GRID.size, n_b, p, p))
    xty = np.zeros((LAG_GRID_S.size, DEADBAND_GRID.size, n_b, p))
    yty = np.zeros(n_b)
    j0 = 0
    for lab, fixed, y, on in blocks:
        ids = np.unique(lab)
        for jb, b in enumerate(ids):
            sel = lab == b
            f, yb = fixed[sel], y[sel]
            # only the drive's two terms depend on (lag, dead band): the rest of the normal
            # equations is one product per block
            xtx[:, :, j0 + jb, 2:, 2:] = f.T @ f
            xty[:, :, j0 + jb, 2:] = f.T @ yb
            yty[j0 + jb] = float(yb @ yb)
            for jl, (drive, fall) in enumerate(on):
                dv = np.stack([drive[:, sel], fall[:, sel]], axis=2)               # (D, m, 2)
                xtx[jl, :, j0 + jb, :2, :2] = np.transpose(dv, (0, 2, 1)) @ dv
                cross = np.transpose(dv, (0, 2, 1)) @ f                            # (D, 2, 5)
                xtx[jl, :, j0 + jb, :2, 2:] = cross
                xtx[jl, :, j0 + jb, 2:, :2] = np.transpose(cross, (0, 2, 1))
                xty[jl, :, j0 + jb, :2] = dv.transpose(0, 2, 1) @ yb
        j0 += ids.size
    return xtx, xty, yty, np.asarray(logs, int), n, n_logs


def _vertex(grid: np.ndarray, j: int, f: np.ndarray) -> float:
    """The minimum of the parabola through the profile `f` at grid points j-1, j, j+1 (the
    grid value itself at an edge or where the three do not curve upward)."""
    if j == 0 or j == grid.size - 1 or not np.all(np.isfinite(f[j - 1:j + 2])):
        return float(grid[j])
    lo, mid, hi = f[j - 1], f[j], f[j + 1]
    curve = lo - 2.0 * mid + hi
    if curve <= 0:
        return float(grid[j])
    step = float(grid[j + 1] - grid[j])
    return float(grid[j] + 0.5 * step * (lo - hi) / curve)


def _profile(xtx: np.ndarray, xty: np.ndarray, yty: float):
    """The grid point of least squared residual, for normal equations summed over blocks:
    (lag index, dead band index, lag (s) and dead band between the grid points (`_vertex`),
    coefficients at the grid point (p,), squared residual)."""
    # a grid point whose drive terms vanish (a dead band above every command) is singular: the
    # ridge, far below the data's scale, fits it without them
    ridge = 1e-12 * np.maximum(np.trace(xtx, axis1=-2, axis2=-1), 1e-300)[..., None, None] * np.eye(xtx.shape[-1])
    coef = np.linalg.solve(xtx + ridge, xty[..., None])[..., 0]
    sse = yty - np.einsum("...i,...i->...", coef, xty)
    sse = np.where(np.isfinite(sse), sse, np.inf)
    jl, jd = np.unravel_index(int(np.argmin(sse)), sse.shape)
    return (int(jl), int(jd), _vertex(LAG_GRID_S, int(jl), sse[:, jd]), _vertex(DEADBAND_GRID, int(jd), sse[jl]),
            coef[jl, jd], float(sse[jl, jd]))


def _scaled_condition(xtx: np.ndarray) -> float:
    scale = np.sqrt(np.diag(xtx))
    if not np.all(scale > 0):
        return np.inf
    return float(np.linalg.cond(xtx / np.outer(scale, scale)))


def _confounded(xtx: np.ndarray) -> list[str]:
    """The terms that carry the weakest direction of the (column-scaled) normal matrix `xtx`:
    those the samples cannot tell apart."""
    scale = np.sqrt(np.maximum(np.diag(xtx), 1e-300))
    _, vec = np.linalg.eigh(xtx / np.outer(scale, scale))
    weak = np.abs(vec[:, 0])
    return [TERMS[i] for i in np.argsort(-weak) if weak[i] >= 0.3 * weak.max()]


def _leave_out(xtx_b: np.ndarray, xty_b: np.ndarray, term: int) -> None:
    """Hold coefficient `term` (an index of `TERMS`, the normal equations' column order) at 0 in
    the per-block normal equations (L, D, B, p, p) and (L, D, B, p), in place: its row and column
    cleared, its diagonal 1 / blocks (every resampled sum of blocks keeps it positive, so it
    solves to 0)."""
    xtx_b[..., term, :] = 0.0
    xtx_b[..., :, term] = 0.0
    xtx_b[..., term, term] = 1.0 / xtx_b.shape[2]
    xty_b[..., term] = 0.0


def _values(lag_s: float, deadband: float, coef: np.ndarray) -> np.ndarray:
    """[dead band, lag, gain, Coulomb, fall-off speed] of one profile point."""
    v_free = coef[0] / coef[1] if coef[1] > 0 else np.inf
    return np.array([deadband, lag_s, coef[0], coef[2], v_free])


def drive_force(preps: Sequence[PreparedLog], rng: np.random.Generator, mass_kg: float,
                block_s: float = 5.0, n_boot: int = 200, level: float = 0.95,
                min_speed_mps: float = MIN_SPEED_MPS, keep=None) -> DriveForce:
    """The module docstring's balance over the prepared logs of one car of `mass_kg` (with `keep`,
    one list of intervals per log, only their samples: `samples`).
    ValueError (saying why) with fewer than `MIN_BLOCKS` blocks of samples, an ill-conditioned
    design at the estimate that leaving out `NUISANCE` terms does not mend, less than
    `MIN_COAST_S` of coasting, or a dead band or lag at the edge of its grid."""
    data = [samples(p, min_speed_mps, None if keep is None else keep[i]) for i, p in enumerate(preps)]
    mom = _block_moments(data, mass_kg, block_s)
    n_blocks = 0 if mom is None else mom[0].shape[2]
    if n_blocks < MIN_BLOCKS:
        raise ValueError(f"{n_blocks} blocks of {block_s:g} s with the car moving forward at >= "
                         f"{min_speed_mps:g} m/s (needs {MIN_BLOCKS})")
    xtx_b, xty_b, yty_b, log, n, n_logs = mom
    left_out: list[str] = []
    while True:
        xtx, xty = xtx_b.sum(axis=2), xty_b.sum(axis=2)
        jl, jd, lag, band, coef, sse = _profile(xtx, xty, float(yty_b.sum()))
        cond = _scaled_condition(xtx[jl, jd])
        if np.isfinite(cond) and cond <= MAX_CONDITION:
            break
        weak = _confounded(xtx[jl, jd])
        drop = [t for t in weak if t in NUISANCE and t not in left_out]
        if not drop:
            raise ValueError(f"the samples do not separate the balance's terms {' and '.join(weak)} "
                             f"(condition {cond:.3g} > {MAX_CONDITION:g}): the dead band needs coasting at speed "
                             "with the throttle below it, the motor's fall-off several speeds, the steering drag "
                             "several steering commands; pool logs that have them")
        left_out.append(drop[0])
        _leave_out(xtx_b, xty_b, TERMS.index(drop[0]))
    coast_s = sum(float(np.sum(d["use"] & (lagged_command(d["throttle"], [[lag]], d["dt_s"])[0] <= band)))
                  * d["dt_s"] for d in data)
    if coast_s < MIN_COAST_S:
        raise ValueError(f"the dead band needs coasting at speed: {coast_s:.2f} s of samples at >= {min_speed_mps:g} "
                         f"m/s with the lagged throttle at or below its estimate {band:.3f} (needs {MIN_COAST_S:g} s), "
                         "so the dead band and the Coulomb force are not told apart; pool logs that have them")
    for name, j, grid in (("dead band", jd, DEADBAND_GRID), ("throttle lag", jl, LAG_GRID_S)):
        if (j == grid.size - 1) or (j == 0 and grid[0] > 0):
            raise ValueError(f"the {name} sits at the edge of its search grid ({grid[j]:g}): "
                             "the balance does not hold this car's drive")
    est = _values(lag, band, coef)
    counts = block_counts(rng, n_blocks, n_boot)
    boot = np.full((n_boot, est.size), np.nan)
    flat_xtx = np.moveaxis(xtx_b, 2, 0).reshape(n_blocks, -1)
    flat_xty = np.moveaxis(xty_b, 2, 0).reshape(n_blocks, -1)
    for k0 in range(0, n_boot, BOOT_CHUNK):
        w = counts[k0:k0 + BOOT_CHUNK]
        a_w, b_w, y_w = w @ flat_xtx, w @ flat_xty, w @ yty_b
        for k in range(w.shape[0]):
            boot[k0 + k] = _values(*_profile(a_w[k].reshape(xtx.shape), b_w[k].reshape(xty.shape), float(y_w[k]))[2:5])
    # logs of one car can disagree by more than their blocks vary: with three logs or more the
    # jackknife over logs widens the interval to that spread
    loo = []
    if n_logs >= 3:
        for i in np.unique(log):
            others = log != i
            a = xtx_b[:, :, others].sum(axis=2)
            ll, ld, *rest = _profile(a, xty_b[:, :, others].sum(axis=2), float(yty_b[others].sum()))
            if _scaled_condition(a[ll, ld]) <= MAX_CONDITION:
                loo.append(_values(*rest[:3]))
    # a log left out whose rest shows no fall-off leaves the fall-off speed unbounded above
    jack = jackknife_halfwidth(np.asarray(loo).reshape(-1, est.size), level)
    bounds = []
    for i in range(est.size):
        finite = boot[:, i][np.isfinite(boot[:, i])]
        if not (np.isfinite(est[i]) and finite.size):
            bounds.append((np.nan, np.nan))     # no fall-off: the speed is infinite
            continue
        lo, hi = widen(float(est[i]), finite, n_blocks, level)
        if np.isinf(jack[i]):
            bounds.append((lo, np.inf))
            continue
        bounds.append((min(lo, float(est[i] - jack[i])), max(hi, float(est[i] + jack[i]))))
    # a dead band and a lag are not negative: their intervals end at their grids' zero
    bounds[0] = (max(bounds[0][0], 0.0), bounds[0][1])
    bounds[1] = (max(bounds[1][0], 0.0), bounds[1][1])
    rms = float(np.sqrt(max(sse, 0.0) / max(n, 1)))
    return DriveForce(float(est[0]), *bounds[0], float(est[1]), *bounds[1], float(est[2]), *bounds[2],
                      float(est[3]), *bounds[3], float(est[4]), *bounds[4],
                      {k: float(c) for k, c in zip(TERMS, coef)}, rms, int(n), n_blocks, n_logs, level,
                      tuple(left_out))
