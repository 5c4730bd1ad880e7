"""`gcs.ident.block_bootstrap`: the jackknife over logs that the pose measurements share."""
import numpy as np
import pytest
from scipy.stats import t as student_t

from gcs.ident.block_bootstrap import jackknife_halfwidth


def test_the_jackknife_half_width_is_the_t_scaled_spread_and_unbounded_where_a_log_is():
    loo = np.array([[1.0, 2.0], [1.2, np.inf], [0.9, 2.5]])
    half = jackknife_halfwidth(loo, 0.95)
    want = np.sqrt(2 / 3 * np.sum((loo[:, 0] - loo[:, 0].mean()) ** 2)) * student_t.ppf(0.975, 2)
    assert half[0] == pytest.approx(want) and half[1] == np.inf
    # fewer than two estimates: no spread to stretch to
    assert np.array_equal(jackknife_halfwidth(loo[:1], 0.95), [0.0, 0.0])
    assert np.array_equal(jackknife_halfwidth(np.zeros((0, 2)), 0.95), [0.0, 0.0])
