"""Tracking error (eq. 6.1 on the interpolated path), RMSE and EMax (eq. 5.1/5.2)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gcs.metrics import (emax, emax_vec, rmse, rmse_vec, thesis_tracking_error, tracking_errors)
from gcs.paths import circle_path, make_path, resample, wrap_angle


def _line(ds=2.0):
    return resample(np.array([[0.0, 0.0], [10.0, 0.0]]), ds=ds, name="line")


@given(x=st.floats(0.5, 9.5), off=st.floats(-2.0, 2.0), yaw=st.floats(-3.1, 3.1))
@settings(max_examples=60, deadline=None)
def test_lateral_error_on_line_exact_between_sparse_waypoints(x, off, yaw):
    p = _line(ds=2.0)  # waypoints 2 m apart
    e = tracking_errors(p, np.array([[x, off, yaw]]))
    assert e.lateral_m[0] == pytest.approx(off, abs=1e-9)  # left of +x is positive
    assert e.s_m[0] == pytest.approx(x, abs=1e-9)
    assert e.heading_rad[0] == pytest.approx(float(wrap_angle(-yaw)), abs=1e-9)


def test_lateral_error_circle_known_offset():
    c = circle_path(radius=1.5, ds=0.02)
    ang = np.linspace(0, 2 * np.pi, 37)
    for off in (-0.3, 0.1, 0.4):
        r = 1.5 - off  # left of a CCW circle is inside
        pose = np.stack([r * np.cos(ang), r * np.sin(ang), ang + np.pi / 2], 1)
        e = tracking_errors(c, pose)
        sag = 0.02 ** 2 / (8 * 1.5)
        assert np.allclose(e.lateral_m, off, atol=sag + 1e-6)
        assert np.allclose(e.heading_rad, 0.0, atol=3e-3)  # chord vs arc, 2nd order


def test_heading_interpolated_between_waypoints():
    c = circle_path(radius=1.0, ds=0.3)  # sparse
    a = 0.123
    pose = np.array([[math.cos(a), math.sin(a), a + math.pi / 2]])
    e = tracking_errors(c, pose)
    assert abs(e.heading_rad[0]) < 0.01  # waypoint headings are 0.3 rad apart


def test_heading_error_wraps():
    p = _line()
    e = tracking_errors(p, np.array([[1.0, 0.0, math.pi - 0.1], [2.0, 0.0, -math.pi + 0.1],
                                     [3.0, 0.0, 2 * math.pi + 0.2]]))
    assert e.heading_rad == pytest.approx([-(math.pi - 0.1), math.pi - 0.1, -0.2], abs=1e-9)
    assert np.all(np.abs(e.heading_rad) <= math.pi)


def test_progress_does_not_jump_on_figure8():
    f = make_path("figure8:size=2")
    s = np.linspace(0, f.length, 400, endpoint=False)
    xy, hd = f.point_at(s)
    pose = np.concatenate([xy + 0.02, hd[:, None]], 1)
    e = tracking_errors(f, pose, s0=0.0)
    ds = np.diff(e.s_m)
    ds = (ds + f.length / 2) % f.length - f.length / 2
    assert np.all(ds > -0.05) and np.all(ds < 0.2)
    assert np.max(np.abs(e.lateral_m)) < 0.05


def test_nan_poses_and_rmse_emax():
    p = _line()
    pose = np.array([[[1, 0.1, 0], [np.nan] * 3, [3, -0.2, 0]]], float)
    e = tracking_errors(p, pose)
    assert np.isnan(e.lateral_m[0, 1])
    assert rmse(e.lateral_m)[0] == pytest.approx(math.sqrt((0.01 + 0.04) / 2))
    assert emax(e.lateral_m)[0] == pytest.approx(0.2)
    v = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert rmse_vec(v) == pytest.approx(math.sqrt(25 / 2))
    assert emax_vec(v) == pytest.approx(5.0)


def test_thesis_error_is_waypoint_spacing_dominated():
    p = _line(ds=0.4)
    x = np.linspace(1, 9, 801)
    pose = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    te = thesis_tracking_error(p, pose)
    # on the path: our lateral error is 0, eq. 6.1's x_e is the along-track gap to a waypoint
    assert np.allclose(tracking_errors(p, pose).lateral_m, 0)
    assert rmse(te[:, 0]) == pytest.approx(0.4 / math.sqrt(12), rel=0.05)
    assert np.allclose(te[:, 1], 0)
