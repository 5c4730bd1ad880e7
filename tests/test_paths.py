"""Map generator: shapes, spacing, headings, specs, CSV/YAML loading and their errors."""
import math

import numpy as np
import pytest

from gcs.paths import (Path, PathError, circle_path, figure8_path, make_path, path_from_spec,
                       project, sine_path, wrap_angle)


def test_sine_spacing_heading_and_shape():
    p = sine_path(amplitude=1.0, wavelength=6.0, length=20.0, ds=0.1)
    seg = np.hypot(*np.diff(p.xy, axis=0).T)
    assert np.allclose(seg, 0.1, rtol=0.02)
    assert np.allclose(p.xy[:, 1], np.sin(2 * np.pi * p.xy[:, 0] / 6.0), atol=1e-3)
    k = 2 * np.pi / 6.0
    assert np.allclose(p.heading, np.arctan(k * np.cos(k * p.xy[:, 0])), atol=2e-3)
    assert p.s[0] == 0 and np.isclose(p.s[-1], p.length) and not p.closed
    assert p.xy[-1, 0] == pytest.approx(20.0, abs=1e-6)
    assert np.all(np.diff(p.s) > 0)


def test_circle_closed_length_and_heading():
    c = circle_path(radius=1.5, ds=0.05)
    assert c.closed
    assert c.length == pytest.approx(2 * math.pi * 1.5, rel=1e-3)
    r = np.hypot(c.xy[:, 0], c.xy[:, 1])
    assert np.allclose(r, 1.5, atol=1e-6)
    tangent = np.arctan2(c.xy[:, 1], c.xy[:, 0]) + math.pi / 2
    assert np.allclose(wrap_angle(c.heading - tangent), 0, atol=1e-6)


def test_figure8_crosses_itself():
    f = figure8_path(size=2.0)
    assert f.closed
    near = np.hypot(f.xy[:, 0], f.xy[:, 1]) < 0.06
    assert near.sum() >= 2  # the two branches through the origin


def test_spec_strings_and_defaults():
    p = path_from_spec("sine:amplitude=1,wavelength=6,length=20")
    assert p.xy[-1, 0] == pytest.approx(20.0)
    assert make_path("circle:radius=2").length == pytest.approx(4 * math.pi, rel=1e-3)
    d = make_path("sine")
    assert d.xy[-1, 0] == pytest.approx(32.0)
    w = make_path("winding")  # config/paths/winding.yaml
    assert np.allclose(w.xy, d.xy)
    assert make_path({"shape": "figure8", "size": 1.0}).closed


@pytest.mark.parametrize("bad", ["sine:amplitude=x", "sine:bogus=1", "spiral", "circle:radius=-1",
                                 "sine:amplitude"])
def test_bad_specs_are_clear_errors(bad):
    with pytest.raises(PathError):
        make_path(bad)


def test_csv_and_yaml(tmp_path):
    f = tmp_path / "wp.csv"
    f.write_text("x,y,extra\n0,0,1\n1,0,1\n2,1,1\n")
    p = make_path(str(f))
    assert p.xy[0].tolist() == [0, 0] and np.allclose(p.xy[-1], [2, 1])
    assert p.length == pytest.approx(1 + math.sqrt(2), rel=1e-2)  # resampling cuts the corner
    g = tmp_path / "bad.csv"
    g.write_text("0,0\n1,zz\n")
    with pytest.raises(PathError, match="line 2"):
        make_path(str(g))
    y = tmp_path / "p.yaml"
    y.write_text("path:\n  shape: csv\n  file: wp.csv\n  ds: 0.5\n")
    q = make_path(str(y))
    assert np.allclose(q.xy[-1], [2, 1])
    y.write_text("path:\n  shape: circle\n  radius: 1\n  colour: red\n")
    with pytest.raises(PathError, match="colour"):
        make_path(str(y))


def test_path_is_immutable():
    p = sine_path()
    with pytest.raises(Exception):
        p.xy[0, 0] = 5.0
    with pytest.raises(Exception):
        p.closed = True


def test_point_at_and_projection_roundtrip():
    p = sine_path(ds=0.05)
    s = np.linspace(0.3, p.length - 0.3, 50)
    xy, hd = p.point_at(s)
    pr = project(p, xy)
    assert np.allclose(pr.s_m, s, atol=1e-9)
    assert np.allclose(pr.lateral_m, 0, atol=1e-9)


def test_progress_hint_keeps_branch_on_figure8():
    f = figure8_path(size=2.0, ds=0.05)
    # the two passes through the origin are at s ~ 0 and s ~ L/2
    s_second = f.length / 2
    pt = np.array([[0.01, 0.0]])
    pr = project(f, pt, s_hint=np.array([s_second - 0.1]))
    assert abs(pr.s_m[0] - s_second) < 0.2
    pr0 = project(f, pt, s_hint=np.array([f.length - 0.05]))
    assert min(pr0.s_m[0], f.length - pr0.s_m[0]) < 0.2


def test_path_validation():
    with pytest.raises(PathError):
        Path(np.zeros((1, 2)), np.zeros(1), np.zeros(1))
    with pytest.raises(PathError):
        Path(np.array([[0, 0], [1, np.nan]]), np.zeros(2), np.array([0, 1.0]))
