"""A block bootstrap for estimates from serially dependent rows, with its few-block widening.

Rows within a block are serially dependent; blocks are treated as exchangeable and drawn with
replacement. An estimate that sums per-block statistics is re-evaluated on each draw through
the draw's block counts. A percentile interval over the few blocks a log has is too narrow, so
`widen` scales its sides about the estimate by the Student-t over the normal quantile and the
bootstrap's (B-1)/B variance deficit (`tests/test_stream_lag.py` and
`tests/test_marker_geometry.py` hold the coverage this gives). Logs of one car can disagree by
more than their blocks vary; `jackknife_halfwidth` gives the spread of estimates each without
one log, to stretch an interval to.

Pure numpy: no I/O, no clocks.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm
from scipy.stats import t as student_t


def block_counts(rng: np.random.Generator, n_blocks: int, n_boot: int) -> np.ndarray:
    """(n_boot, n_blocks) how often each block is drawn in each bootstrap replicate."""
    pick = rng.integers(0, n_blocks, size=(n_boot, n_blocks))
    return np.apply_along_axis(np.bincount, 1, pick, minlength=n_blocks).astype(float)


def widen(estimate: float, replicates: np.ndarray, n_blocks: int, level: float) -> tuple[float, float]:
    """The percentile interval of `replicates` at `level`, its sides widened about `estimate`
    for `n_blocks` blocks (see the module docstring); NaN replicates are left out."""
    a = 0.5 * (1.0 - level)
    lo, hi = np.nanquantile(replicates, [a, 1.0 - a])
    f = float(student_t.ppf(1.0 - a, n_blocks - 1) / norm.ppf(1.0 - a)) * math.sqrt(n_blocks / (n_blocks - 1))
    return float(estimate - f * max(estimate - lo, 0.0)), float(estimate + f * max(hi - estimate, 0.0))


def jackknife_halfwidth(loo: np.ndarray, level: float) -> np.ndarray:
    """(p,) half widths at `level` of the jackknife over `loo` (m, p), the estimates each without
    one log: the Student-t quantile times sqrt((m-1)/m sum (loo - mean)^2); 0 with fewer than two
    rows, inf for a column with a non-finite entry (a quantity unbounded without some log)."""
    m = loo.shape[0]
    if m < 2:
        return np.zeros(loo.shape[1])
    finite = np.all(np.isfinite(loo), axis=0)
    x = np.where(finite, loo, 0.0)
    spread = np.sqrt((m - 1) / m * np.sum((x - x.mean(axis=0)) ** 2, axis=0))
    return np.where(finite, spread * student_t.ppf(0.5 + 0.5 * level, m - 1), np.inf)
