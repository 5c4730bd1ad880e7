"""How far an on-board stream lags the motion capture: cross-correlation with a block bootstrap.

A log that records an on-board rate stream (an IMU yaw rate, a wheel-encoder speed) beside the
mocap pose carries two clocks: each row pairs a pose with the on-board value the logger last
received, held until the next one arrives. The lag of those rows behind the pose is the shift
that best aligns the stream with the same quantity derived from the poses; it is what a fusion
or an identification that uses both streams must undo. It includes the on-board sampling and
transport delay and the hold (about half an update period on average).

`stream_lag` takes the peak of the correlation between the stream and the pose-derived signal
shifted by each candidate lag, refined by a parabola through the peak's neighbours. The
interval is a block bootstrap over contiguous blocks of `block_s` (`block_bootstrap`), so it
widens where the peak is flat or the blocks disagree. `pose_rates` derives speed
and yaw rate from the poses; `pose_stream_lags` does both for a log's known streams, on its
rows with increasing stamps (a duplicated or out-of-order row is left out).

Pure numpy: no I/O, no clocks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .block_bootstrap import block_counts, widen

SMOOTH_SAMPLES = 5
"""Pose-derived rates are a centred moving average over this many samples (no phase shift)."""


@dataclass(frozen=True)
class LagEstimate:
    """Lag of a stream behind the reference (s; > 0: the stream is late), its bootstrap
    interval (s), the correlation at the peak, and the rows and blocks used."""

    lag_s: float
    lo_s: float
    hi_s: float
    corr: float
    n_rows: int
    n_blocks: int
    level: float


def pose_rates(t_s: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray,
               smooth: int = SMOOTH_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(speed m/s, yaw rate rad/s) of the pose track, central differences, centred smoothing;
    `yaw_rad` may be wrapped."""
    t = np.asarray(t_s, float)
    yaw = np.unwrap(np.asarray(yaw_rad, float))
    speed = np.hypot(np.gradient(np.asarray(x_m, float), t), np.gradient(np.asarray(y_m, float), t))
    rate = np.gradient(yaw, t)
    if smooth > 1:
        k = np.ones(smooth) / smooth
        speed, rate = np.convolve(speed, k, "same"), np.convolve(rate, k, "same")
    return speed, rate


def _moments(ref_shifted: np.ndarray, s: np.ndarray, block: np.ndarray, n_blocks: int) -> np.ndarray:
    """Per-block sums (n_blocks, 6): n, sum r, sum s, sum r^2, sum s^2, sum r s."""
    cols = (np.ones_like(s), ref_shifted, s, ref_shifted ** 2, s ** 2, ref_shifted * s)
    return np.stack([np.bincount(block, weights=c, minlength=n_blocks) for c in cols], axis=-1)


def _corr(m: np.ndarray) -> np.ndarray:
    """Pearson correlation from summed moments (..., 6)."""
    n, sr, ss, srr, sss, srs = (m[..., i] for i in range(6))
    cov = srs - sr * ss / n
    var = (srr - sr ** 2 / n) * (sss - ss ** 2 / n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(var > 0, cov / np.sqrt(np.maximum(var, 1e-300)), np.nan)


def _peak(lags: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Parabola-refined argmax of each row of `c` (..., L) over the uniform grid `lags`."""
    c = np.where(np.isfinite(c), c, -np.inf)
    i = np.clip(np.argmax(c, axis=-1), 1, lags.size - 2)
    take = lambda k: np.take_along_axis(c, k[..., None], axis=-1)[..., 0]
    c0, c1, c2 = take(i - 1), take(i), take(i + 1)
    den = c0 - 2.0 * c1 + c2
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(np.isfinite(den) & (den < 0), 0.5 * (c0 - c2) / den, 0.0)
    return lags[i] + np.clip(off, -1.0, 1.0) * (lags[1] - lags[0])


def stream_lag(t_s: np.ndarray, reference: np.ndarray, stream: np.ndarray, rng: np.random.Generator,
               max_lag_s: float = 0.3, block_s: float = 5.0,
               n_boot: int = 400, level: float = 0.95) -> LagEstimate:
    """Lag of `stream` behind `reference`, both sampled at the rows `t_s` (s, increasing).

    The candidate lags are the multiples of the median row spacing within +-`max_lag_s`: for
    each, the reference is interpolated at t - lag and correlated with the stream over the rows
    where both are finite. Between those multiples a linearly interpolated reference averages
    its noise and its covariance is piecewise linear in the lag, both of which pull the peak
    (to half-row lags, or to a row); at them the correlation is smooth, and a parabola through
    the peak and its neighbours places the lag between rows.
    ValueError if fewer than two blocks of data remain or a correlation is undefined (a
    constant signal)."""
    t = np.asarray(t_s, float)
    ref = np.asarray(reference, float)
    s = np.asarray(stream, float)
    if not (t.shape == ref.shape == s.shape) or t.ndim != 1:
        raise ValueError("t_s, reference and stream must be 1-d arrays of one length")
    ok_t = np.isfinite(t)
    t, ref, s = t[ok_t], ref[ok_t], s[ok_t]
    if t.size < 3 or np.any(np.diff(t) <= 0):
        raise ValueError("t_s must have at least three finite, strictly increasing stamps")
    step_s = float(np.median(np.diff(t)))
    n_lag = int(max_lag_s // step_s)
    if n_lag < 2:
        raise ValueError(f"max_lag_s {max_lag_s:g} s spans fewer than two row spacings ({step_s:g} s)")
    max_lag_s = n_lag * step_s
    lags = step_s * np.arange(-n_lag, n_lag + 1)
    good_ref = np.isfinite(ref)
    # rows with both signals whose shifted reference stays inside the record for every lag
    inside = (t - max_lag_s >= t[0]) & (t + max_lag_s <= t[-1]) & np.isfinite(s) & good_ref
    shifted = np.stack([np.interp(t - L, t[good_ref], ref[good_ref]) for L in lags])
    rows = np.flatnonzero(inside)
    block = ((t[rows] - t[rows[0]]) // block_s).astype(int) if rows.size else np.zeros(0, int)
    n_blocks = int(block.max()) + 1 if rows.size else 0
    if n_blocks < 2:
        raise ValueError(f"needs at least two {block_s:g}-s blocks of rows with both signals")
    m = np.stack([_moments(shifted[k, rows], s[rows], block, n_blocks) for k in range(lags.size)])  # (L, B, 6)
    whole = _corr(m.sum(axis=1))
    if not np.any(np.isfinite(whole)):
        raise ValueError("the correlation is undefined (a constant signal)")
    lag = float(_peak(lags, whole[None, :])[0])
    boot = np.einsum("rb,lbk->rlk", block_counts(rng, n_blocks, n_boot), m)
    lo, hi = widen(lag, _peak(lags, _corr(boot)), n_blocks, level)
    return LagEstimate(lag, float(lo), float(hi), float(np.nanmax(whole)),
                       int(rows.size), n_blocks, level)


STREAM_REFERENCE = {"imu_yaw_rate": "yaw_rate", "encoder_speed": "speed"}
"""On-board stream (a pose log's extra column) -> the pose-derived signal it measures."""


def pose_stream_lags(t_s: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray,
                     streams: dict, rng: np.random.Generator) -> dict:
    """`stream_lag` of each stream of `streams` (name -> values per row) that
    `STREAM_REFERENCE` knows, against the rate it measures from the poses:
    name -> LagEstimate, or name -> str (why it could not be estimated)."""
    t = np.asarray(t_s, float)
    fin = np.isfinite(t)
    run_max = np.maximum.accumulate(np.where(fin, t, -np.inf))
    keep = fin & np.concatenate([[True], t[1:] > run_max[:-1]])
    t = t[keep]
    speed, rate = pose_rates(t, np.asarray(x_m, float)[keep], np.asarray(y_m, float)[keep],
                             np.asarray(yaw_rad, float)[keep])
    ref = {"speed": speed, "yaw_rate": rate}
    out = {}
    for name, values in streams.items():
        if name not in STREAM_REFERENCE:
            continue
        try:
            out[name] = stream_lag(t, ref[STREAM_REFERENCE[name]], np.asarray(values, float)[keep], rng)
        except ValueError as e:
            out[name] = str(e)
    return out
