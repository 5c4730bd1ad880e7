"""Every registered filter stays finite for any finite input (property-based), and a belief that
would not be finite is re-initialised and marked in `Info.reinit`."""
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from filters import registry

NAMES = registry.names()
finite = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)
big_or_small = st.one_of(finite, st.sampled_from([1e155, -1e155, 1e200, 1e-300, 0.0]))
obs = st.tuples(big_or_small, big_or_small, big_or_small)
u = st.tuples(st.floats(900, 2100), st.floats(900, 2100))
dt = st.floats(1e-4, 1.0)


@pytest.fixture(scope="module")
def params():
    return {n: registry.default_params(n) for n in NAMES}


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(NAMES), ys=st.lists(st.one_of(obs, st.just((np.nan,) * 3)), min_size=1, max_size=6),
       us=u, dts=dt)
def test_single_filter_stays_finite(params, name, ys, us, dts):
    sp, p = registry.get(name), params[name]
    bel = sp.init(np.zeros(3), np.eye(3) * 1e-3, p)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for y in ys:
            bel, info = sp.step(bel, np.array([y], float), np.array(us, float), dts, p)
            assert np.isfinite(bel.x).all() and np.isfinite(bel.P).all(), (name, y)
        # a genuine observation afterwards is tracked again
        for _ in range(3):
            bel, info = sp.step(bel, np.array([[0.5, 0.5, 0.1]]), np.array(us, float), 0.1, p)
    assert np.isfinite(bel.x).all()


@settings(max_examples=20, deadline=None)
@given(name=st.sampled_from(NAMES), y=obs, row=st.integers(0, 3))
def test_batched_rows_reinitialise_alone(params, name, y, row):
    sp, p = registry.get(name), params[name]
    bel = sp.init(np.zeros((4, 3)), np.eye(3) * 1e-3, p)
    ys = np.zeros((4, 3))
    ys[row] = y
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        bel2, info = sp.step(bel, ys, np.array([1500.0, 1500.0]), 0.1, p)
    assert np.isfinite(bel2.x).all() and np.isfinite(bel2.P).all()
    others = np.arange(4) != row
    assert info.reinit is None or not info.reinit[others].any()


@pytest.mark.parametrize("name", ["ekf_b_adp", "ekf_iw", "ekf_iw_adp", "wolf"])
def test_absurd_pose_is_counted_and_recovered(params, name):
    sp, p = registry.get(name), params[name]
    bel = sp.init(np.zeros(3), np.eye(3) * 1e-3, p)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        bel, info = sp.step(bel, np.array([[1e155, 0.0, 0.0]]), np.array([1500.0, 1500.0]), 0.1, p)
        n = int(info.reinit.sum()) if info.reinit is not None else 0
        for _ in range(5):
            bel, info = sp.step(bel, np.array([[0.01, 0.0, 0.0]]), np.array([1500.0, 1500.0]), 0.1, p)
            n += int(info.reinit.sum()) if info.reinit is not None else 0
    assert n >= 1                                     # the non-finite belief was re-initialised
    assert abs(bel.x[0, 0] - 0.01) < 0.1 and np.isfinite(bel.P).all()


def test_guard_leaves_finite_steps_unchanged(params):
    for name in NAMES:
        sp, p = registry.get(name), params[name]
        bel = sp.init(np.zeros(3), np.eye(3) * 1e-3, p)
        y, uu = np.array([[0.02, -0.01, 0.05]]), np.array([1600.0, 1550.0])
        a, ia = sp.step(bel, y, uu, 0.1, p)
        b, ib = sp.raw_step(bel, y, uu, 0.1, p)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P) and ia.reinit is None
