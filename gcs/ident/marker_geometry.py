"""Where the mocap point sits on the car, and how its heading is turned: from the poses alone.

A car without rear steering turns about its rear axle: at low lateral acceleration the rear
axle barely moves sideways, so the mocap point, `a` metres ahead of it, moves sideways at
`a r` (r the yaw rate). A pose heading turned by `eps` from the car's axis (pose yaw = car yaw
- eps) shows a forward speed `u` as a sideways `eps u`. In a steady turn the rear tyres slip by
the angle their share of the centripetal force needs, m l_f / L u r / C_r with linear tyres,
which moves the rear axle sideways at `-k u^2 r` (k = m l_f / (L C_r), s^2/m). So the sideways
velocity of the point in the pose's own frame is

    v = a r + eps u - k u^2 r + c1 u r' + c2 u r^2,

where `c1 u r'` is the rear force's share of a yaw acceleration r' and `c2 u r^2` the slip
term's coupling with a sideways offset of the point (whose forward speed is u_axle - l r). It
is linear in its coefficients and fitted by least squares over the samples with
`u >= MIN_SPEED_MPS` (the direction of travel is defined) and `|u r| <= MAX_LAT_ACC_MPS2` (the
tyres stay in their linear range). The velocities and yaw rate come from a local quadratic
through the prepared log's kept rows (`prepare.local_states`: outliers, stale frames and gaps
already removed) over +-`HALF_WINDOW_S` about each grid time: the model is linear in them but
for the slip terms, so a common smoothing leaves it nearly exact, but a window as long as a
turn's transient (the prepared states' 0.3 s) mixes samples the slip terms and the
lateral-acceleration limit treat differently.

Several logs of one car (one mocap rigid body) share the coefficients. A log whose yaw rate
follows its speed (a circle at constant steering) or that keeps one speed determines only
combinations of them (an ill-conditioned design, a clear error on its own); another log's
independent variation separates them. The interval is a block bootstrap over `block_s` blocks
of each log (`block_bootstrap`), stretched to the estimate on the samples within half the
lateral-acceleration limit (the slip terms are a steady-state approximation whose error grows
with the lateral acceleration) and, with three logs or more, to the jackknife over logs (logs
of one car can disagree by more than their blocks vary).

Where the fitted slip term carries more than `MAX_SLIP_SHARE` of the sideways motion (soft
tyres, fast turns), the slip terms' approximation rather than the kinematics carries the fit;
that is an error, not an estimate.

A sideways offset `l` of the point changes only its forward speed, `u = u_axle - l r`, which
the poses cannot tell from the axle's own speed: it is not estimated here.

Pure numpy: no I/O, no clocks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .block_bootstrap import block_counts, jackknife_halfwidth, widen
from .prepare import PreparedLog, local_states

MIN_SPEED_MPS = 0.2
"""Samples slower than this (or reversing) are left out: their direction of travel is noise."""
MAX_LAT_ACC_MPS2 = 1.0
"""Samples with a larger lateral acceleration are left out: an eighth of the peak friction of
a car on a lab floor (about 0.8 g), where tyre forces are linear in slip and the slip small."""
HALF_WINDOW_S = 0.05
"""Half width of the local quadratic of the velocities and yaw rate (s), at least
`MIN_SIDE_ROWS` native row spacings."""
MIN_SIDE_ROWS = 3
MAX_SLIP_SHARE = 1.0 / 3.0
"""The rear slip term's share of the sideways motion (sum |k u^2 r| over sum |a r| on the
samples) above which the estimate is an error: soft tyres or fast turns move the no-slip point
so far that the steady-state slip terms, not the kinematics, carry the fit, and the estimate
follows their approximation error (`tests/test_marker_geometry.py` holds the refusal on a
soft-tyred rover)."""
MIN_BLOCKS = 4
"""Fewer blocks than this with samples give no estimate (the interval needs their spread)."""
MAX_CONDITION = 1e3
"""A normal matrix (columns scaled to unit norm) worse conditioned than this is an error: the
samples do not vary the yaw rate independently of the speed, and the combination they leave
weakly determined would rest on the model's exactness more than on the data."""


@dataclass(frozen=True)
class MarkerGeometry:
    """The mocap point's distance ahead of the rear axle (m), the pose heading's offset from
    the car's axis (rad; pose yaw = car yaw - offset), the rear slip coefficient `k` (s^2/m),
    each with its bootstrap interval at `level`, and the samples, blocks and logs used."""

    ahead_m: float
    ahead_lo_m: float
    ahead_hi_m: float
    yaw_offset_rad: float
    yaw_offset_lo_rad: float
    yaw_offset_hi_rad: float
    rear_slip_s2_per_m: float
    rear_slip_lo_s2_per_m: float
    rear_slip_hi_s2_per_m: float
    n_samples: int
    n_blocks: int
    n_logs: int
    level: float


def samples(prep: PreparedLog, min_speed_mps: float = MIN_SPEED_MPS,
            max_lat_acc_mps2: float = MAX_LAT_ACC_MPS2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The design rows `[r, u, -u^2 r, u r', u r^2]` (n, 5), the sideways velocities v (n,)
    and the grid times (n,) of the samples of one prepared log that the model covers."""
    native = float(np.median(np.diff(prep.row_t))) if prep.row_t.size > 1 else np.inf
    half = max(HALF_WINDOW_S, MIN_SIDE_ROWS * native)
    est = local_states(prep.row_t, prep.row_pose, prep.t, half, half, two_sided=True)
    u, v, r = est[:, 3], est[:, 4], est[:, 5]
    r_dot = np.gradient(r, prep.t) if r.size > 1 else np.full_like(r, np.nan)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(u) & np.isfinite(v) & np.isfinite(r) & np.isfinite(r_dot) \
            & (u >= min_speed_mps) & (np.abs(u * r) <= max_lat_acc_mps2)
    u, v, r, r_dot = u[ok], v[ok], r[ok], r_dot[ok]
    return np.stack([r, u, -u * u * r, u * r_dot, u * r * r], axis=1), v, prep.t[ok]


def _solve(xtx: np.ndarray, xty: np.ndarray) -> np.ndarray:
    """Least-squares coefficients from the normal equations (..., p, p), (..., p); NaN where
    singular."""
    out = np.full(xty.shape, np.nan)
    ok = np.abs(np.linalg.det(xtx)) > 0
    out[ok] = np.linalg.solve(xtx[ok], xty[ok][..., None])[..., 0]
    return out


def _block_moments(data, block_s: float, max_lat_acc_mps2: float):
    """Per-block normal matrices (B, p, p), right-hand sides (B, p) and log indices (B,) of the
    `samples` of each log (`data`) within `max_lat_acc_mps2`, the summed absolute design rows
    (p,), the samples and the logs with samples."""
    xtx, xty, log, n, n_logs = [], [], [], 0, 0
    abs_sum = np.zeros(5)
    for i, (x, v, t) in enumerate(data):
        keep = np.abs(x[:, 0] * x[:, 1]) <= max_lat_acc_mps2
        x, v, t = x[keep], v[keep], t[keep]
        if not v.size:
            continue
        n += v.size
        n_logs += 1
        abs_sum += np.abs(x).sum(axis=0)
        block = ((t - t[0]) // block_s).astype(int)
        for b in np.unique(block):
            sel = block == b
            xtx.append(x[sel].T @ x[sel])
            xty.append(x[sel].T @ v[sel])
            log.append(i)
    return xtx, xty, np.asarray(log, int), abs_sum, n, n_logs


def _well_conditioned(xtx: np.ndarray) -> bool:
    scale = np.sqrt(np.diag(xtx))
    return bool(np.all(scale > 0) and np.linalg.cond(xtx / np.outer(scale, scale)) <= MAX_CONDITION)


def _leave_one_log_out(xtx_b: np.ndarray, xty_b: np.ndarray, log: np.ndarray) -> np.ndarray:
    """(m, p) estimates without each log in turn, for those whose remaining logs are well
    conditioned."""
    out = []
    for i in np.unique(log):
        keep = log != i
        a = xtx_b[keep].sum(axis=0)
        if keep.any() and _well_conditioned(a):
            out.append(_solve(a[None], xty_b[keep].sum(axis=0)[None])[0])
    return np.asarray(out).reshape(-1, xtx_b.shape[-1])


def marker_geometry(preps: Sequence[PreparedLog], rng: np.random.Generator, block_s: float = 5.0,
                    n_boot: int = 400, level: float = 0.95, min_speed_mps: float = MIN_SPEED_MPS,
                    max_lat_acc_mps2: float = MAX_LAT_ACC_MPS2) -> MarkerGeometry:
    """The shared (a, eps, k) of the module docstring's model over the prepared logs of one
    car. ValueError (saying why) when fewer than `MIN_BLOCKS` blocks have samples, the yaw rate
    does not vary independently of the speed, or the slip term carries more than
    `MAX_SLIP_SHARE` of the sideways motion."""
    data = [samples(p, min_speed_mps, max_lat_acc_mps2) for p in preps]
    xtx_l, xty_l, log, abs_sum, n, n_logs = _block_moments(data, block_s, max_lat_acc_mps2)
    n_blocks = len(xtx_l)
    if n_blocks < MIN_BLOCKS:
        raise ValueError(f"{n_blocks} blocks of {block_s:g} s with samples at >= {min_speed_mps:g} m/s "
                         f"and lateral acceleration <= {max_lat_acc_mps2:g} m/s^2 (needs {MIN_BLOCKS})")
    xtx_b, xty_b = np.stack(xtx_l), np.stack(xty_l)
    xtx, xty = xtx_b.sum(axis=0), xty_b.sum(axis=0)
    if not _well_conditioned(xtx):
        raise ValueError("the yaw rate does not vary independently of the speed in these samples "
                         "(straight driving, driving at one speed, or a circle at one steering): "
                         "drive turns at several speeds, or pool several logs of the car")
    est = _solve(xtx[None], xty[None])[0]
    slip = float(abs(est[2]) * abs_sum[2] / max(abs(est[0]) * abs_sum[0], 1e-12))
    if est[2] < 0 or slip > MAX_SLIP_SHARE:
        raise ValueError(f"the rear tyres slip too much in these samples for the rear axle's kinematics "
                         f"(fitted slip coefficient {est[2]:.3g} s^2/m, {slip * 100:.0f} % of the sideways "
                         f"motion; at most {MAX_SLIP_SHARE * 100:.0f} %): add slower turns, or pool logs with them")
    counts = block_counts(rng, n_blocks, n_boot)
    boot = _solve(np.einsum("rb,bij->rij", counts, xtx_b), np.einsum("rb,bi->ri", counts, xty_b))
    # the slip terms are a steady-state, linear-tyre approximation whose error grows with the
    # lateral acceleration: the estimate on the samples within half the limit bounds it
    xtx_h, xty_h, _, _, _, _ = _block_moments(data, block_s, 0.5 * max_lat_acc_mps2)
    half = _solve(sum(xtx_h)[None], sum(xty_h)[None])[0] if xtx_h else np.full(est.shape, np.nan)
    # logs of one car can disagree by more than their blocks vary (a drive force that slips the
    # rear axle sideways, a mocap object redefined between days): with three logs or more the
    # jackknife over logs widens the interval to that spread
    jack = jackknife_halfwidth(_leave_one_log_out(xtx_b, xty_b, log) if n_logs >= 3 else np.zeros((0, est.size)),
                               level)
    bounds = []
    for i in range(3):
        lo, hi = widen(float(est[i]), boot[:, i], n_blocks, level)
        if np.isfinite(half[i]):
            lo, hi = min(lo, float(half[i])), max(hi, float(half[i]))
        bounds.append((min(lo, float(est[i] - jack[i])), max(hi, float(est[i] + jack[i]))))
    (a_lo, a_hi), (e_lo, e_hi), (k_lo, k_hi) = bounds
    return MarkerGeometry(float(est[0]), a_lo, a_hi, float(est[1]), e_lo, e_hi, float(est[2]), k_lo, k_hi,
                          int(n), n_blocks, n_logs, level)
