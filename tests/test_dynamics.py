"""Unit and property tests of the RC vehicle models (contracts section 2)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rover_model import dynamics as D
from rover_model import dynamics_ref as R
from rover_model.effects import Effects
from rover_model.rc_maps import fit_rc_maps, steady_speed, throttle_for_speed
from rover_model.vehicle import IPSI, IR, IVX, IVY, IW, ID, load_vehicle

NEUTRAL = np.array([1500.0, 1500.0])


def run(params, u, seconds, dt=0.1, effects=Effects(), x0=None):
    x = np.zeros(8) if x0 is None else np.asarray(x0, float)
    traj = [x]
    for k in range(int(round(seconds / dt))):
        uk = u(k * dt) if callable(u) else u
        x = D.rc_dynamic_step(x, uk, dt, params, effects, k * dt)
        traj.append(x)
    return np.array(traj)


def test_rest_stays_at_rest(vehicle):
    tr = run(vehicle, NEUTRAL, 30.0)
    assert np.all(np.isfinite(tr))
    assert np.abs(tr).max() == 0.0


def test_full_lock_and_standstill_finite(vehicle):
    # full lock from rest, then full throttle, then full reverse: finite everywhere
    def u(t):
        if t < 2:
            return np.array([1900.0, 1500.0])
        if t < 12:
            return np.array([1100.0, 1900.0])
        return np.array([1900.0, 1100.0])
    tr = run(vehicle, u, 25.0, dt=0.1)
    assert np.all(np.isfinite(tr))
    assert np.abs(tr[:, IVX]).max() < 0.6  # top speed ~0.49 m/s
    assert tr[-1, IVX] < 0  # reversing at the end


def test_steady_speed_matches_analytic_balance(vehicle):
    tr = run(vehicle, np.array([1500.0, 1600.0]), 40.0)
    v = tr[-1, IVX]
    rw = vehicle.r_wheel * tr[-1, IW]
    sigma = (rw - v) / rw
    # C_sigma * sigma = mu * v^2 within 1 %
    assert vehicle.C_sigma * sigma == pytest.approx(vehicle.mu * v * v, rel=0.01)
    assert v == pytest.approx(float(steady_speed(1600.0, vehicle)), rel=0.01)
    assert 0.36 < v < 0.40  # contracts: about 0.38 m/s at 1600 us


def test_throttle_for_speed_inverts_steady_speed(vehicle):
    for v in (0.1, 0.3, 0.4, 0.45):
        assert float(steady_speed(throttle_for_speed(v, vehicle), vehicle)) == pytest.approx(v, rel=1e-6)


def test_kinematic_circle_radius():
    L, delta, v, dt = 0.33, 0.2, 0.4, 0.01
    pose = np.zeros(3)
    pts = []
    for _ in range(int(2 * math.pi * (L / math.tan(delta)) / v / dt)):
        pose = D.kinematic_bicycle_step(pose, v, delta, dt, L)
        pts.append(pose[:2])
    pts = np.array(pts)
    centre = np.array([0.0, L / math.tan(delta)])
    radius = np.hypot(*(pts - centre).T)
    assert radius.mean() == pytest.approx(D.kinematic_circle_radius(delta, L), rel=0.01)


def test_low_speed_yaw_rate_approaches_kinematic(vehicle):
    # slow and gentle: the dynamic model's yaw rate tends to v*tan(delta)/L
    thr = float(throttle_for_speed(0.12, vehicle))
    tr = run(vehicle, np.array([1540.0, thr]), 30.0)
    v, r, steer = tr[-1, IVX], tr[-1, IR], tr[-1, ID]
    r_kin = v * math.tan(steer) / vehicle.wheelbase
    assert r == pytest.approx(r_kin, rel=0.05)
    # and the relative gap grows with speed (oversteer of the identified parameters)
    thr2 = float(throttle_for_speed(0.45, vehicle))
    tr2 = run(vehicle, np.array([1540.0, thr2]), 30.0)
    gap2 = abs(tr2[-1, IR] / (tr2[-1, IVX] * math.tan(tr2[-1, ID]) / vehicle.wheelbase) - 1)
    assert gap2 > abs(r / r_kin - 1)


def test_halving_step_changes_20s_by_less_than_1mm(vehicle):
    rng = np.random.default_rng(3)
    ts = np.arange(0, 20, 0.5)
    cmds = np.stack([rng.uniform(1200, 1800, ts.size), rng.uniform(1520, 1700, ts.size)], 1)

    def u(t):
        return cmds[min(int(t / 0.5), len(cmds) - 1)]
    a = run(vehicle, u, 20.0, dt=0.1)
    b = run(vehicle, u, 20.0, dt=0.05)
    assert np.hypot(*(a[-1, :2] - b[-1, :2])) < 1e-3
    old = D.H_MAX_S
    try:
        D.H_MAX_S = old / 2
        c = run(vehicle, u, 20.0, dt=0.1)
    finally:
        D.H_MAX_S = old
    assert np.max(np.hypot(*(a[:, :2] - c[:, :2]).T)) < 1e-3


def test_steering_above_trim_turns_right(vehicle):
    tr = run(vehicle, np.array([1700.0, 1600.0]), 5.0)
    assert tr[-1, ID] < 0  # wheels to the right
    assert tr[-1, IR] < 0  # clockwise in ENU
    assert tr[-1, IPSI] < 0


def test_tau_delta_stable_at_large_step(vehicle):
    x = D.rc_dynamic_step(np.zeros(8), np.array([1800.0, 1500.0]), 0.1, vehicle)
    target = vehicle.steer_sign * vehicle.K_delta * 300
    assert x[ID] == pytest.approx(target, rel=1e-9)


def test_batched_equals_scalar(vehicle):
    rng = np.random.default_rng(0)
    xb = np.zeros((5, 8))
    xs = [tuple(np.zeros(8)) for _ in range(5)]
    u = np.stack([rng.uniform(1100, 1900, 5), rng.uniform(1500, 1900, 5)], 1)
    eff = Effects(rate_rad_s=0.8, deadband_us=20.0, force_max_n=0.5)
    for k in range(50):
        xb = D.rc_dynamic_step(xb, u, 0.05, vehicle, eff, k * 0.05)
        xs = [D.rc_dynamic_step_scalar(xs[i], u[i, 0], u[i, 1], 0.05, vehicle, eff, k * 0.05)
              for i in range(5)]
    # every member of a batch gets its own substep schedule: the scalar's arithmetic
    np.testing.assert_allclose(xb, np.array(xs), rtol=1e-12, atol=1e-14)
    x1 = np.zeros((1, 8))
    s1 = tuple(np.zeros(8))
    for k in range(50):
        x1 = D.rc_dynamic_step(x1, u[:1], 0.05, vehicle, eff, k * 0.05)
        s1 = D.rc_dynamic_step_scalar(s1, u[0, 0], u[0, 1], 0.05, vehicle, eff, k * 0.05)
    np.testing.assert_allclose(x1[0], s1, rtol=1e-12, atol=1e-14)


def test_reference_vectors(vehicle, shared_dir):
    """Independent implementation (RK4 at 1 ms): a few mm over 20 s, 0.001 m/s in speed."""
    for name in ("vector21", "vector22"):
        d = np.genfromtxt(shared_dir / "reference/model_vectors" / f"{name}.csv", delimiter=",",
                          names=True)
        t = d["t"]
        u = np.stack([d["steer_pwm"], d["throttle_pwm"]], 1)
        s = D.simulate_log(t, u, vehicle)
        m = t <= 20.0
        pos = np.hypot(s[m, 0] - d["x"][m], s[m, 1] - d["y"][m])
        assert pos.max() < 3e-3, name
        assert np.abs(s[m, IVX] - d["vx"][m]).max() < 1e-3, name
        assert np.abs(s[m, IVY] - d["vy"][m]).max() < 1e-3, name


def test_rc_maps_fit_steady_state(vehicle):
    maps = fit_rc_maps(vehicle)
    assert maps.k_v > 0
    assert maps.k_delta < 0  # steer_sign = -1
    assert float(maps.speed(1600)) == pytest.approx(float(steady_speed(1600, vehicle)), abs=0.02)
    assert float(maps.steer_for(maps.steer_angle(1650))) == pytest.approx(1650)


# --- effects (contracts section 3) --------------------------------------------------------------

def _step_response(vehicle, eff, seconds=3.0, dt=0.01, t_step=0.5):
    def u(t):
        return np.array([1700.0 if t >= t_step - 1e-9 else 1500.0, 1600.0])
    t = np.arange(0, seconds, dt)
    cmds = np.array([u(tt) for tt in t])
    return t, D.simulate_log(t, cmds, vehicle, eff)


def test_latency_shifts_step_response(vehicle):
    t, base = _step_response(vehicle, Effects())
    _, late = _step_response(vehicle, Effects(delay_s=0.2))
    # the delayed steering trajectory equals the nominal one shifted by 0.2 s
    shift = int(round(0.2 / 0.01))
    np.testing.assert_allclose(late[shift + 60:, ID], base[60:-shift, ID], atol=1e-9)
    assert abs(late[int(0.6 / 0.01), ID]) < 1e-12  # nothing yet at 0.6 s


def test_latency_on_grid_matches_log(vehicle):
    rng = np.random.default_rng(1)
    u = np.stack([rng.uniform(1300, 1700, 40), np.full(40, 1620.0)], 1)
    eff = Effects(delay_s=0.13)
    g = D.simulate_grid(np.zeros(8), u, 0.1, vehicle, eff)
    t = np.arange(41) * 0.1
    lg = D.simulate_log(t, np.vstack([u, u[-1:]]), vehicle, eff)
    np.testing.assert_allclose(g, lg, atol=1e-5)


def test_steering_rate_limit(vehicle):
    t, s = _step_response(vehicle, Effects(rate_rad_s=0.5))
    rate = np.abs(np.diff(s[:, ID]) / np.diff(t))
    assert rate.max() <= 0.5 + 1e-9
    assert rate.max() > 0.45
    target = vehicle.steer_sign * vehicle.K_delta * 200
    assert s[-1, ID] == pytest.approx(target, rel=1e-6)


def test_steering_nonlinearity_and_offset(vehicle):
    d = vehicle.steer_sign * vehicle.K_delta * 200
    _, s = _step_response(vehicle, Effects(delta_max_rad=0.1))
    assert s[-1, ID] == pytest.approx(0.1 * math.tanh(d / 0.1), rel=1e-6)
    _, s = _step_response(vehicle, Effects(offset_rad=0.02))
    assert s[-1, ID] == pytest.approx(d + 0.02, rel=1e-6)


def test_throttle_deadband(vehicle):
    tr = run(vehicle, np.array([1500.0, 1530.0]), 5.0, effects=Effects(deadband_us=40.0))
    assert np.abs(tr).max() == 0.0
    a = run(vehicle, np.array([1500.0, 1640.0]), 20.0, effects=Effects(deadband_us=40.0))
    b = run(vehicle, np.array([1500.0, 1600.0]), 20.0)
    np.testing.assert_allclose(a[:, IVX], b[:, IVX], atol=1e-12)


def test_battery_sag(vehicle):
    a = run(vehicle, np.array([1500.0, 1650.0]), 30.0, effects=Effects(rate_per_s=0.01))
    b = run(vehicle, np.array([1500.0, 1650.0]), 30.0)
    assert a[-1, IW] == pytest.approx(b[-1, IW] * 0.72, rel=0.05)  # K_omega*(1-0.01*~28 s)
    assert a[-1, IVX] < b[-1, IVX]


def test_tire_saturation_limits_lateral_force(vehicle):
    fmax = 0.2
    sat, nom = Effects(force_max_n=fmax), Effects()
    # large slip at normal speed: (F_yf cos(delta) + F_yr)/m = dvy + r*vx is bounded by 2 F_max/m
    psi, vx, vy, r, w, steer = 0.0, 0.4, 0.2, 1.0, 7.0, 0.3
    d_sat = D._derivatives(psi, vx, vy, r, w, steer, vehicle, sat, np)
    d_nom = D._derivatives(psi, vx, vy, r, w, steer, vehicle, nom, np)
    assert abs(d_sat[4] + r * vx) <= 2 * fmax / vehicle.m + 1e-12
    assert abs(d_nom[4] + r * vx) > 2 * fmax / vehicle.m
    # with saturated tyres the oversteering rover (l_f > l_r) spins out in a hard turn
    a = run(vehicle, np.array([1300.0, 1700.0]), 30.0, effects=Effects(force_max_n=0.3))
    b = run(vehicle, np.array([1300.0, 1700.0]), 30.0)
    assert abs(a[-1, IR]) > 3 * abs(b[-1, IR])


def test_marker_offset(vehicle):
    x = np.zeros(8)
    x[IPSI] = math.pi / 2
    p = D.observe_pose(x, Effects(forward_m=0.1, left_m=0.05))
    np.testing.assert_allclose(p, [-0.05, 0.1, math.pi / 2], atol=1e-12)


def test_steering_asymmetric_map(vehicle):
    d = vehicle.steer_sign * vehicle.K_delta * 200  # 1700 us: right (< 0)
    eff = Effects(delta_left_max_rad=0.3, delta_right_max_rad=0.1, trim_offset_rad=0.01)
    _, s = _step_response(vehicle, eff)
    assert d < 0 and s[-1, ID] == pytest.approx(0.1 * math.tanh((d + 0.01) / 0.1), rel=1e-6)
    left, _ = D.actuator_targets(1300.0, 1500.0, vehicle, eff)
    assert left == pytest.approx(0.3 * math.tanh((-d + 0.01) / 0.3), rel=1e-12)
    # slope 1 at the switch point, from both sides: the map is smooth where it changes limit
    u0 = vehicle.steer_trim + 0.01 / (vehicle.steer_sign * vehicle.K_delta) * -1
    lo, _ = D.actuator_targets(u0 - 1e-3, 1500.0, vehicle, eff)
    hi, _ = D.actuator_targets(u0 + 1e-3, 1500.0, vehicle, eff)
    lin = vehicle.steer_sign * vehicle.K_delta * 2e-3
    assert (hi - lo) == pytest.approx(lin, rel=1e-6)
    # a limit of 0 leaves its side linear
    e1 = Effects(delta_left_max_rad=0.2)
    assert D.actuator_targets(1700.0, 1500.0, vehicle, e1)[0] == pytest.approx(d, rel=1e-12)


def test_tire_pacejka_slope_and_peak(vehicle):
    mu, c, e = 0.02, 1.4, -0.5
    eff = Effects(mu_front=mu, mu_rear=mu, shape_c=c, curvature_e=e)
    load_f = vehicle.m * 9.81 * vehicle.l_r / vehicle.wheelbase
    psi, vx, w = 0.0, 0.4, 7.0
    # lateral force of the front axle alone (vy = r = 0): m*(dvy + r vx) = F_yf cos(steer)
    for steer in (1e-5, 0.05, 0.3, 0.8):
        dp = D._derivatives(psi, vx, 0.0, 0.0, w, steer, vehicle, eff, np)
        dn = D._derivatives(psi, vx, 0.0, 0.0, w, steer, vehicle, Effects(), np)
        f = dp[4] * vehicle.m / math.cos(steer)
        assert abs(f) <= mu * load_f * (1 + 1e-12)
        if steer == 1e-5:  # slope C_alpha at zero slip
            assert f == pytest.approx(dn[4] * vehicle.m / math.cos(steer), rel=1e-6)
    # the peak D = mu * load is reached (C > 1 has a peak)
    a = np.linspace(0, 1.4, 4001)
    f = [D._derivatives(psi, vx, 0.0, 0.0, w, st, vehicle, eff, np)[4] * vehicle.m / math.cos(st)
         for st in a]
    assert max(f) == pytest.approx(mu * load_f, rel=1e-4)
    # mu_rear 0: the rear axle keeps its linear force (recovered from dvy and dr at r = 0)
    vy = 0.05
    dp = D._derivatives(psi, vx, vy, 0.0, w, 0.0, vehicle, Effects(mu_front=mu, shape_c=c), np)
    f_yr = (vehicle.l_f * vehicle.m * dp[4] - vehicle.inertia * dp[5]) / vehicle.wheelbase
    f_yf = vehicle.m * dp[4] - f_yr
    assert f_yr == pytest.approx(-vehicle.C_alpha * math.atan(vy / vx), rel=1e-9)
    assert abs(f_yf) < 0.9 * abs(f_yr)  # the front saturates at this slip


def test_tire_pacejka_rear_shape_factor(vehicle):
    """`shape_c_rear` gives the rear axle its own shape factor: its force is the magic formula
    with that factor (slope C_alpha at zero slip, peak mu_rear * load); the front keeps
    `shape_c`; set equal to `shape_c` it changes nothing."""
    mu, c, c_r = 0.02, 1.4, 0.9
    load_r = vehicle.m * 9.81 * vehicle.l_f / vehicle.wheelbase
    psi, vx, w = 0.0, 0.4, 7.0

    def axle_forces(eff, vy):
        d = D._derivatives(psi, vx, vy, 0.0, w, 0.0, vehicle, eff, np)
        f_yr = (vehicle.l_f * vehicle.m * d[4] - vehicle.inertia * d[5]) / vehicle.wheelbase
        return vehicle.m * d[4] - f_yr, f_yr

    base = Effects(mu_front=mu, mu_rear=mu, shape_c=c)
    own = base.replace(shape_c_rear=c_r)
    for vy in (1e-5, 0.02, 0.1, 0.4):
        alpha_r = -math.atan(vy / vx)
        b = vehicle.C_alpha / (c_r * mu * load_r)
        want = mu * load_r * math.sin(c_r * math.atan(b * alpha_r))
        f_yf0, f_yr0 = axle_forces(base, vy)
        f_yf1, f_yr1 = axle_forces(own, vy)
        assert f_yr1 == pytest.approx(want, rel=1e-9)
        assert f_yf1 == pytest.approx(f_yf0, rel=1e-12)   # the front is the front's
        if vy > 0.05:
            assert abs(f_yr1 - f_yr0) > 1e-3 * abs(f_yr0)  # the factor acts where the tyre bends
    same = base.replace(shape_c_rear=c)
    assert axle_forces(same, 0.1) == pytest.approx(axle_forces(base, 0.1), rel=1e-12)


def test_drivetrain_lag_and_free_speed(vehicle):
    lag = 0.3
    t = np.arange(0, 4.0, 0.005)
    u = np.tile([1500.0, 1650.0], (t.size, 1))
    u[t < 0.5, 1] = 1500.0
    x = D.simulate_log(t, u, vehicle, Effects(lag_s=lag))
    # two first-order lags in series: w = K e (1 - (tw e^-s/tw - tl e^-s/tl) / (tw - tl))
    tw, s = vehicle.tau_omega, t - 0.5
    on = s > 0
    ref = vehicle.K_omega * 150 * (1 - (tw * np.exp(-s[on] / tw) - lag * np.exp(-s[on] / lag))
                                   / (tw - lag))
    np.testing.assert_allclose(x[on, IW], ref, atol=1e-3 * vehicle.K_omega * 150)
    g = D.simulate_grid(np.zeros(8), u[::10], 0.05, vehicle, Effects(lag_s=lag))
    np.testing.assert_allclose(g[1:-1, IW], x[10::10, IW], atol=0.02 * vehicle.K_omega * 150)
    # the driving force vanishes at the free speed: the top speed stays below it
    fast = run(vehicle, np.array([1500.0, 1900.0]), 20.0)
    slow = run(vehicle, np.array([1500.0, 1900.0]), 20.0, effects=Effects(v_free_mps=0.3))
    assert fast[-1, IVX] > 0.4 and 0.2 < slow[-1, IVX] < 0.3
    # above the free speed no driving force is left; braking (wheels slower) is not scaled
    ev = Effects(v_free_mps=0.3)
    drive = D._derivatives(0.0, 0.5, 0.0, 0.0, 20.0, 0.0, vehicle, ev, np)[3]
    assert drive == pytest.approx(-vehicle.mu * 0.25 / vehicle.m, rel=1e-12)
    brake = [D._derivatives(0.0, 0.5, 0.0, 0.0, 2.0, 0.0, vehicle, e, np)[3] for e in (ev, Effects())]
    assert brake[0] == brake[1] < 0


def test_rolling_friction_resists_the_motion(vehicle):
    from rover_model import _kernel as K

    assert K.RESIST_SIGN_MPS == R.RESIST_SIGN_MPS
    # off (0) is the nominal model exactly
    assert D._derivatives(0.1, 0.8, 0.02, 0.3, 30.0, 0.2, vehicle, Effects(force_n=0.0), np) == \
        D._derivatives(0.1, 0.8, 0.02, 0.3, 30.0, 0.2, vehicle, Effects(), np)
    # against the motion, forwards and in reverse, full a few RESIST_SIGN_MPS away from rest
    for vx in (1.0, -1.0):
        w = vx / vehicle.r_wheel
        nom = D._derivatives(0.0, vx, 0.0, 0.0, w, 0.3, vehicle, Effects(), np)[3]
        roll = D._derivatives(0.0, vx, 0.0, 0.0, w, 0.3, vehicle, Effects(force_n=2.0), np)[3]
        assert (roll - nom) * vehicle.m == pytest.approx(-2.0 * np.sign(vx), rel=1e-6)
    # none at standstill (a smoothed sign, no chatter)
    rest = D._derivatives(0.0, 0.0, 0.0, 0.0, 0.0, 0.3, vehicle, Effects(force_n=2.0), np)[3]
    assert rest == D._derivatives(0.0, 0.0, 0.0, 0.0, 0.0, 0.3, vehicle, Effects(), np)[3]
    # a run: the friction lowers the speed a throttle holds, and the car coasts to rest
    u = np.array([1500.0, 1700.0])
    fast = run(vehicle, u, 8.0)
    slow = run(vehicle, u, 8.0, effects=Effects(force_n=3.0))
    assert slow[-1, IVX] < fast[-1, IVX] - 0.01
    coast = run(vehicle, np.array([1500.0, 1500.0]), 6.0, effects=Effects(force_n=3.0),
                x0=slow[-1])
    assert abs(coast[-1, IVX]) < 0.05 and np.all(np.isfinite(coast))


def test_motor_force_replaces_the_slip_force(vehicle):
    ev = Effects(gain_n_per_unit=0.01)
    assert D._derivatives(0.1, 0.8, 0.02, 0.3, 30.0, 0.2, vehicle, Effects(gain_n_per_unit=0.0), np) == \
        D._derivatives(0.1, 0.8, 0.02, 0.3, 30.0, 0.2, vehicle, Effects(), np)
    # the force is the gain times the command the wheel-speed state stands for, whatever vx
    for vx, w in ((0.0, 30.0), (0.5, 30.0), (2.0, 30.0), (0.5, -10.0)):
        dvx = D._derivatives(0.0, vx, 0.0, 0.0, w, 0.0, vehicle, ev, np)[3]
        expect = (0.01 * w / vehicle.K_omega - vehicle.mu * vx * abs(vx)) / vehicle.m
        assert dvx == pytest.approx(expect, rel=1e-12, abs=1e-15)
    # at zero throttle the rover coasts (drag only) where the slip force brakes it hard
    u0 = np.array([1500.0, 1500.0])
    x0 = run(vehicle, np.array([1500.0, 1800.0]), 6.0)[-1].copy()
    x0[IW] = 0.0   # the motor's lagged command already at zero
    coast = run(vehicle, u0, 0.5, effects=ev, x0=x0)
    brake = run(vehicle, u0, 0.5, x0=x0)
    drag_only = x0[IVX] / (1 + vehicle.mu * x0[IVX] * 0.5 / vehicle.m)  # v' = -mu v^2 / m
    assert coast[-1, IVX] == pytest.approx(drag_only, rel=0.02)
    assert brake[-1, IVX] < coast[-1, IVX] - 0.05
    # the dead band and the fall-off act on it: no force inside the band, none at v_free
    still = run(vehicle, np.array([1500.0, 1540.0]), 2.0, effects=ev.replace(deadband_us=50.0))
    assert np.abs(still[:, IVX]).max() < 1e-9
    capped = run(vehicle, np.array([1500.0, 1900.0]), 20.0, effects=ev.replace(v_free_mps=0.3))
    assert 0.2 < capped[-1, IVX] < 0.3


def test_steering_drag_and_viscous_friction_are_longitudinal_forces_against_the_motion(vehicle):
    base = Effects()
    for eff, force in ((Effects(force_n_per_rad=4.0), lambda vx, st: 4.0 * abs(st) * math.tanh(vx / 0.1)),
                       (Effects(coeff_n_s_per_m=3.0), lambda vx, st: 3.0 * vx)):
        for vx, st in ((0.6, 0.2), (0.6, -0.2), (-0.4, 0.1), (0.6, 0.0)):
            d0 = D._derivatives(0.0, vx, 0.0, 0.0, 30.0, st, vehicle, base, np)
            d1 = D._derivatives(0.0, vx, 0.0, 0.0, 30.0, st, vehicle, eff, np)
            assert d1[3] == pytest.approx(d0[3] - force(vx, st) / vehicle.m, rel=1e-12, abs=1e-15)
            assert d1[4:] == d0[4:]
    # the steering drag slows a turning rover only; the viscous friction every moving one
    straight, turn = np.array([1500.0, 1800.0]), np.array([1300.0, 1800.0])
    for u, eff, slower in ((straight, Effects(force_n_per_rad=4.0), False),
                           (turn, Effects(force_n_per_rad=4.0), True),
                           (straight, Effects(coeff_n_s_per_m=3.0), True)):
        v0, v1 = run(vehicle, u, 8.0)[-1, IVX], run(vehicle, u, 8.0, effects=eff)[-1, IVX]
        assert (v1 < v0 - 0.01) if slower else v1 == pytest.approx(v0, abs=1e-9)


def test_tire_balance_moves_cornering_stiffness_to_the_rear_axle(vehicle):
    eff = Effects(rear_bias=0.3)
    args = (0.0, 0.8, 0.05, 0.4, 30.0, 0.15)
    d1 = D._derivatives(*args, vehicle, eff, np)
    lf, lr, ca, m, iz = vehicle.l_f, vehicle.l_r, vehicle.C_alpha, vehicle.m, vehicle.inertia
    a_f = 0.15 - math.atan((0.05 + lf * 0.4) / 0.8)
    a_r = -math.atan((0.05 - lr * 0.4) / 0.8)
    fyf, fyr = 0.7 * ca * a_f, 1.3 * ca * a_r
    assert d1[4] == pytest.approx((fyf * math.cos(0.15) + fyr) / m - 0.4 * 0.8, rel=1e-12)
    assert d1[5] == pytest.approx((lf * fyf * math.cos(0.15) - lr * fyr) / iz, rel=1e-12)
    # more understeer: a lower steady yaw rate in the same turn; the magic formula keeps each
    # axle's own slope at zero slip
    u = np.array([1300.0, 1800.0])
    assert run(vehicle, u, 8.0, effects=eff)[-1, IR] < run(vehicle, u, 8.0)[-1, IR] - 1e-3
    pj = Effects(mu_front=0.05, mu_rear=0.05, shape_c=1.4)
    small = (0.0, 0.8, 0.0, 0.0, 30.0, 1e-5)
    dvy_lin = D._derivatives(*small, vehicle, eff, np)[4]
    dvy_pj = D._derivatives(*small, vehicle, pj.replace(rear_bias=0.3), np)[4]
    assert dvy_pj == pytest.approx(dvy_lin, rel=1e-6)


def test_pose_time_offset_shifts_the_pose_time_axis_only(vehicle):
    t = np.arange(0, 6.0, 0.01)
    u = np.tile([1650.0, 1700.0], (t.size, 1))
    eff = Effects(pose_lag_s=0.05)
    x = D.simulate_log(t, u, vehicle, eff)
    np.testing.assert_array_equal(x, D.simulate_log(t, u, vehicle))  # the vehicle is untouched
    pose = D.observe_pose(x, eff)
    late = D.pose_stream(t, pose, eff)
    np.testing.assert_allclose(late[5:], pose[:-5], atol=1e-12)  # stamped 5 rows late
    early = D.pose_stream(t, pose, Effects(pose_lag_s=-0.03))
    np.testing.assert_allclose(early[:-3], pose[3:], atol=1e-12)
    np.testing.assert_array_equal(D.pose_stream(t, pose, Effects()), pose)


NEW_EFFECTS = ("steering_asymmetric", "tire_pacejka", "drivetrain", "pose_time_offset",
               "rolling_friction", "motor_force")


def test_new_effects_off_at_zero_equal_nominal(vehicle):
    from rover_model.effects import EFFECT_PARAMS
    zero = Effects(**{k: 0.0 for n in NEW_EFFECTS for k in EFFECT_PARAMS[n]})
    assert zero.active() == () and zero == Effects()
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.005, 0.03, 300))
    u = np.stack([rng.uniform(1100, 1900, 300), rng.uniform(1450, 1900, 300)], 1)
    np.testing.assert_array_equal(D.simulate_log(t, u, vehicle, zero), D.simulate_log(t, u, vehicle))
    g = D.simulate_grid(np.zeros(8), u[:80], 0.05, vehicle, zero)
    np.testing.assert_array_equal(g, D.simulate_grid(np.zeros(8), u[:80], 0.05, vehicle))


def test_new_effects_validate_their_ranges(tmp_path):
    from rover_common.config import ConfigError
    from rover_model.effects import load_effects

    f = tmp_path / "e.yaml"
    for body, key in (("steering_asymmetric: {delta_left_max_rad: 2.0}", "delta_left_max_rad"),
                      ("tire_pacejka: {mu_front: -0.1, shape_c: 1.3}", "mu_front"),
                      ("tire_pacejka: {mu_front: 0.5}", "shape_c"),
                      ("tire_pacejka: {shape_c: 1.3}", "shape_c"),
                      ("tire_pacejka: {shape_c_rear: 1.1}", "shape_c"),
                      ("tire_pacejka: {mu_rear: 0.5, shape_c: 1.3, shape_c_rear: 2.5}", "shape_c_rear"),
                      ("tire_pacejka: {mu_rear: 0.5, shape_c: 1.3, curvature_e: 1.5}",
                       "curvature_e"),
                      ("drivetrain: {lag_s: -0.1}", "lag_s"),
                      ("drivetrain: {v_free: 2.0}", "drivetrain.v_free"),
                      ("pose_time_offset: {pose_lag_s: 1.5}", "pose_lag_s"),
                      ("rolling_friction: {force_n: -1.0}", "force_n"),
                      ("rolling_friction: {force: 2.0}", "rolling_friction.force"),
                      ("motor_force: {gain_n_per_unit: -1.0}", "gain_n_per_unit")):
        f.write_text("effects:\n  " + body + "\n")
        with pytest.raises(ConfigError, match=key):
            load_effects(f)


def test_effects_examples_load():
    from pathlib import Path

    from rover_model.effects import load_effects

    root = Path(__file__).resolve().parent.parent / "config" / "effects"
    seen = set()
    for f in sorted(root.glob("*.yaml")):
        seen.update(load_effects(f).active())
    assert set(NEW_EFFECTS) <= seen


def test_effects_yaml_forms(tmp_path):
    from rover_common.config import ConfigError
    from rover_model.effects import load_effects

    f = tmp_path / "e.yaml"
    f.write_text("effects:\n  latency: {delay_s: 0.1}\n  marker_offset: {forward_m: 0.05}\n")
    e = load_effects(f)
    assert e.delay_s == 0.1 and e.forward_m == 0.05
    assert e.active() == ("latency", "marker_offset")
    f.write_text("effects:\n  latency: {delay: 0.1}\n")
    with pytest.raises(ConfigError, match="latency.delay"):
        load_effects(f)
    f.write_text("delay_s: -1\n")
    with pytest.raises(ConfigError, match="delay_s"):
        load_effects(f)


def test_vehicle_profile_errors_name_key(tmp_path):
    from rover_common.config import ConfigError

    f = tmp_path / "v.yaml"
    f.write_text("vehicle:\n  tau_delta: -1\n")
    with pytest.raises(ConfigError, match="tau_delta"):
        load_vehicle(f)
    f.write_text("vehicle:\n  taudelta: 1\n")
    with pytest.raises(ConfigError, match="unknown key 'taudelta'"):
        load_vehicle(f)
    f.write_text("vehicle: [1, 2\n")
    with pytest.raises(ConfigError, match="line"):
        load_vehicle(f)
    with pytest.raises(ConfigError, match="available"):
        load_vehicle("no_such_rover")


def test_real_car_effects_dump_and_load_back(tmp_path):
    from rover_model.effects import dump_effects, load_effects

    eff = Effects(delta_left_max_rad=0.3, delta_right_max_rad=0.45, trim_offset_rad=-0.0123,
                  mu_front=0.6, mu_rear=0.7, shape_c=1.4, curvature_e=-0.3, shape_c_rear=1.1, lag_s=0.084,
                  v_free_mps=3.0, pose_lag_s=-0.05)
    f = tmp_path / "e.yaml"
    f.write_text(dump_effects(eff, "real car"))
    assert load_effects(f) == eff


def test_low_speed_needs_few_substeps_and_matches_a_fine_step_run():
    """Near standstill the lateral/yaw tyre modes of the DART car are stiff (rate up to
    C_alpha / (m v)); the exponential substep takes them, so a stop-and-go run from rest needs
    a handful of substeps per 50 ms step and stays on a run with 100 times shorter substeps."""
    from rover_model.dynamics import simulate_grid, substeps_for, tyre_rate
    p = load_vehicle("dart_jetracer")
    assert 0.05 * tyre_rate(0.0, p) > 20          # what RK4 alone would have to resolve
    assert substeps_for(0.05, 0.0, 0.0, p) <= 4
    rng = np.random.default_rng(0)
    n = 120
    u = np.zeros((n, 2))
    for k in range(0, n, 15):
        u[k:k + 15] = [rng.uniform(-1, 1), rng.choice([0.0, 0.15, 0.4])]
    x = np.zeros(8)
    a = simulate_grid(x, u, 0.05, p)
    b = simulate_grid(x, u, 0.05, p, n_substeps=400)
    assert np.mean(np.abs(b[:, 3]) < 0.1) > 0.2    # the run spends time at walking pace
    assert np.max(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])) < 2e-3
    assert np.max(np.abs(a[:, 2] - b[:, 2])) < 2e-3
