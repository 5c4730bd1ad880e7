"""Pure pursuit (eq. 2.56-2.59), Stanley (eq. 2.60-2.61), stanley_robust, registry, command map."""
import math

import numpy as np
import pytest

from gcs import controllers as ctl
from gcs.command_map import (SpeedLoopState, from_pwm, make_command_map,
                             speed_loop_step, to_pwm)
from gcs.paths import figure8_path, make_path, resample
from rover_model.dynamics import kinematic_bicycle_step
from rover_model.rc_maps import steady_speed, throttle_for_speed
from rover_model.vehicle import load_vehicle

VEH = load_vehicle()
LINE = resample(np.array([[-5.0, 0.0], [30.0, 0.0]]), ds=0.05, name="line")


def test_registry_and_table_6_2_defaults():
    assert {"pure_pursuit", "stanley"} <= set(ctl.CONTROLLERS)
    pp = ctl.controller_params("pure_pursuit", VEH)
    st = ctl.controller_params("stanley", VEH)
    assert pp.lookahead_m == 0.1 and st.gain == 1.0
    assert pp.l_r_m == VEH.l_r and st.l_f_m == VEH.l_f
    assert pp.wheelbase_m == pytest.approx(VEH.l_f + VEH.l_r)
    with pytest.raises(Exception):
        ctl.controller_params("stanley", VEH, bogus=1)
    with pytest.raises(Exception):
        ctl.get("mpc")
    with pytest.raises(Exception):
        pp.lookahead_m = 2.0  # frozen


@pytest.mark.parametrize("e", [-0.05, 0.0, 0.03])
def test_pure_pursuit_goal_on_lookahead_circle(e):
    p = ctl.controller_params("pure_pursuit", VEH, lookahead_m=0.5)
    est = np.array([[2.0 + p.l_r_m, e, 0.0]])  # rear axle at x = 2
    (delta, v), st = ctl.pure_pursuit_step(None, est, LINE, p)
    assert np.allclose(st.goal, [[2.0 + math.sqrt(0.25 - e * e), 0.0]], atol=1e-9)
    expect = math.atan(2 * (-e) * p.wheelbase_m / 0.25)  # eq. 2.59, path to the right of a left offset
    assert delta[0] == pytest.approx(expect, abs=1e-9)
    assert v[0] == pytest.approx(0.4)


def _drive(name, path, est0, steps, **kw):
    p = ctl.controller_params(name, VEH, **kw)
    spec = ctl.get(name)
    pose = np.asarray(est0, float)[None]
    st = None
    lat = []
    for _ in range(steps):
        (d, v), st = spec.step(st, pose, path, p)
        rear = pose.copy()
        rear[:, 0] -= VEH.l_r * np.cos(pose[:, 2])
        rear[:, 1] -= VEH.l_r * np.sin(pose[:, 2])
        rear = kinematic_bicycle_step(rear, v, d, 0.1, VEH.l_f + VEH.l_r)
        pose = rear.copy()
        pose[:, 0] += VEH.l_r * np.cos(rear[:, 2])
        pose[:, 1] += VEH.l_r * np.sin(rear[:, 2])
        lat.append(st.lateral_m[0])
    return np.array(lat), st, pose


@pytest.mark.parametrize("name,kw", [("pure_pursuit", {"lookahead_m": 0.5}), ("stanley", {}),
                                     ("stanley_robust", {})])
def test_converges_to_line_from_offset(name, kw):
    lat, st, pose = _drive(name, LINE, [0.0, 0.3, 0.0], 300, **kw)
    assert abs(lat[0]) > 0.2
    assert np.max(np.abs(lat[-50:])) < 0.01
    assert abs(pose[0, 2]) < 0.02


def test_stanley_law_terms():
    p = ctl.controller_params("stanley", VEH, gain=2.0, softening_mps=0.1)
    # front axle exactly on the line, heading error only
    est = np.array([[3.0 - p.l_f_m * math.cos(0.1), 0.0 - p.l_f_m * math.sin(0.1), 0.1]])
    (d, _), _ = ctl.stanley_step(None, est, LINE, p)
    assert d[0] == pytest.approx(-0.1, abs=1e-9)
    # lateral offset only (front axle 0.05 m left)
    est = np.array([[3.0 - p.l_f_m, 0.05, 0.0]])
    (d, _), st = ctl.stanley_step(None, est, LINE, p)
    assert st.lateral_m[0] == pytest.approx(0.05)
    assert d[0] == pytest.approx(math.atan(-2.0 * 0.05 / 0.5), abs=1e-9)
    # heading error wraps: yaw near -pi vs path heading near +pi is a small error
    back = resample(np.array([[10.0, 0.0], [-10.0, 0.0]]), ds=0.05)
    est = np.array([[0.0, 0.0, -math.pi + 0.05]])
    (d, _), st = ctl.stanley_step(None, est, back, p)
    assert abs(st.heading_err_rad[0]) < 0.1


def test_stanley_low_speed_is_finite():
    p = ctl.controller_params("stanley", VEH, v_ref_mps=0.0)
    (d, _), _ = ctl.stanley_step(None, np.array([[0.0, 0.2, 0.0]]), LINE, p)
    assert np.isfinite(d[0]) and abs(d[0]) <= p.delta_max_rad


def test_batched_equals_single_and_nan_estimate_is_safe():
    path = make_path("sine")
    est = np.array([[1.0, 0.5, 0.3], [5.0, -0.8, -0.2], [9.0, 0.1, 0.7]])
    for name in ctl.CONTROLLERS:
        p = ctl.controller_params(name, VEH)
        (db, _), sb = ctl.get(name).step(None, est, path, p)
        for i in range(3):
            (d1, _), _ = ctl.get(name).step(None, est[i:i + 1], path, p)
            assert d1[0] == pytest.approx(db[i], abs=1e-12)
        bad = est.copy()
        bad[1] = np.nan
        (d2, _), _ = ctl.get(name).step(sb, bad, path, p)
        assert np.all(np.isfinite(d2))


def test_progress_never_jumps_back_on_figure8():
    f = figure8_path(size=2.0)
    p = ctl.controller_params("pure_pursuit", VEH, lookahead_m=0.3)
    s = np.linspace(0, 2 * f.length, 800)
    xy, hd = f.point_at(s)
    st = ctl.init_state(np.array([[xy[0, 0], xy[0, 1], hd[0]]]), f)
    prog = []
    for i in range(len(s)):
        (_, _), st = ctl.pure_pursuit_step(st, np.array([[xy[i, 0] + VEH.l_r * math.cos(hd[i]),
                                                          xy[i, 1] + VEH.l_r * math.sin(hd[i]),
                                                          hd[i]]]), f, p)
        prog.append(st.s_m[0])
    dprog = np.diff(prog)
    dprog = (dprog + f.length / 2) % f.length - f.length / 2
    assert np.all(dprog > -0.02) and np.all(dprog < 0.2)


def test_pure_pursuit_follows_circle_kinematic():
    c = make_path("circle:radius=1.5")
    lat, _, _ = _drive("pure_pursuit", c, [0.0 + VEH.l_r, -1.5, 0.0], 400, lookahead_m=0.3)
    assert np.max(np.abs(lat[-100:])) < 0.03


def test_is_done_at_open_end():
    st = ctl.CtrlState(s_m=np.array([LINE.length - 0.01, 1.0]))
    assert ctl.is_done(st, LINE).tolist() == [True, False]


# --- command map -------------------------------------------------------------------------

CMAP = make_command_map(VEH)


def test_command_map_inverse_and_clamp():
    d = np.array([-0.2, 0.0, 0.15])
    v = np.array([0.2, 0.4, 0.45])
    su, tu = to_pwm(CMAP, d, v)
    d2, v2 = from_pwm(CMAP, su, tu)
    assert np.allclose(d2, d, atol=1e-9) and np.allclose(v2, v, atol=1e-9)
    assert tu[1] == pytest.approx(float(throttle_for_speed(0.4, VEH)))
    assert steady_speed(tu[1], VEH) == pytest.approx(0.4, abs=1e-9)
    assert su[2] < VEH.steer_trim  # left (positive) steering is below trim on ArduPilot
    su, tu = to_pwm(CMAP, np.array([5.0, -5.0, np.nan]), np.array([5.0, -1.0, np.nan]))
    assert su.min() >= 1100 and su.max() <= 1900 and tu.min() >= 1100 and tu.max() <= 1900
    assert tu[1] == VEH.throttle_trim and tu[2] == VEH.throttle_trim and su[2] == VEH.steer_trim


def test_linear_throttle_mode():
    lin = make_command_map(VEH, throttle_mode="linear", maps=CMAP.maps)
    _, tu = to_pwm(lin, 0.0, 0.4)
    assert CMAP.maps.speed(tu) == pytest.approx(0.4)


def test_speed_loop_pushes_towards_reference():
    st = SpeedLoopState()
    est = np.array([[0.0, 0.0, 0.0]])
    u0, st = speed_loop_step(st, est, 0.4, 0.1, CMAP)
    u1, st = speed_loop_step(st, est + [[0.02, 0, 0]], 0.4, 0.1, CMAP)  # 0.2 m/s: too slow
    assert u1[0] > u0[0]
    u2, _ = speed_loop_step(st, est + [[5.0, 0, 0]], 0.4, 0.1, CMAP)  # outlier jump ignored
    assert 1100 <= u2[0] <= 1900


def test_load_controller_from_config(tmp_path):
    spec, p = ctl.load_controller("pure_pursuit", VEH)  # config/controllers/pure_pursuit.yaml
    assert spec.name == "pure_pursuit" and p.lookahead_m == 0.5 and p.l_r_m == VEH.l_r
    spec, p = ctl.load_controller("stanley", VEH, {"gain": 2.0})
    assert p.gain == 2.0
    f = tmp_path / "c.yaml"
    f.write_text("controller:\n  name: stanley\n  params:\n    gain: -1\n")
    with pytest.raises(Exception, match="gain"):
        ctl.load_controller(str(f), VEH)
    f.write_text("controller:\n  name: stanley\n  colour: red\n")
    with pytest.raises(Exception, match="colour"):
        ctl.load_controller(str(f), VEH)
