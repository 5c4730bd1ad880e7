"""Tests of the independent simulator tests/indep_sim.py (contracts sections 2-5)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import indep_sim as S  # noqa: E402

from rover_common.pose_log import read_pose_log  # noqa: E402

P = S.load_params()


def const_cmds(duration, steer, throttle, rate=20.0):
    t = np.arange(int(duration * rate)) / rate
    return t, np.tile([float(steer), float(throttle)], (t.size, 1))


def run(duration, steer, throttle, effects=None, obs=0.01, x0=None, params=P):
    ct, cu = const_cmds(duration, steer, throttle)
    to = np.arange(int(round(duration / obs)) + 1) * obs
    return to, S.simulate(ct, cu, to, params, effects, x0)


# ---------------------------------------------------------------------------- section 2 model
@pytest.mark.parametrize("name", ["vector21.csv", "vector22.csv"])
def test_reference_vectors(shared_dir, name):
    d = np.genfromtxt(shared_dir / "reference" / "model_vectors" / name, delimiter=",",
                      names=True)
    t = d["t"]
    u = np.stack([d["steer_pwm"], d["throttle_pwm"]], axis=1)
    st = S.simulate(t, u, t, P)
    e_pos = np.hypot(st[:, 0] - d["x"], st[:, 1] - d["y"])
    first20 = t <= 20.0
    assert e_pos[first20].max() < 2e-3          # README: "within a few mm over the first 20 s"
    assert np.abs(st[:, 3] - d["vx"]).max() < 1e-3
    assert e_pos.max() < 3e-3
    # in fact we agree to the CSV's rounding
    assert e_pos.max() < 1e-5 and np.abs(st[:, 2] - d["yaw"]).max() < 1e-5
    for k, col in ((4, "vy"), (5, "yaw_rate"), (6, "wheel_speed"), (7, "steer")):
        assert np.abs(st[:, k] - d[col]).max() < 1e-5, col


def test_standstill_and_full_lock_low_speed_finite():
    # neutral throttle at full lock: stays exactly at rest
    _, st = run(3.0, 1900, 1500)
    assert np.all(np.isfinite(st))
    assert np.abs(st[:, :6]).max() == 0.0 and st[-1, 7] == pytest.approx(-400 * P["K_delta"])
    # pulling away at full lock: finite, forward, and kinematic at low speed
    to, st = run(4.0, 1100, 1560)
    assert np.all(np.isfinite(st))
    assert st[:, 3].min() >= 0.0
    slow = (st[:, 3] > 0.005) & (st[:, 3] < 0.02)
    assert slow.sum() >= 3
    kin = st[slow, 3] * np.tan(st[slow, 7]) / (P["l_f"] + P["l_r"])
    ratio = st[slow, 5] / kin   # relaxes towards it with TAU_KIN lag while accelerating
    assert np.all((ratio > 0.3) & (ratio < 1.05)) and ratio[-1] > ratio[0]
    assert np.allclose(st[slow, 4], P["l_r"] * st[slow, 5], rtol=0.01)
    assert st[-1, 5] > 0.1  # 1100 = left, yaw rate positive
    # from speed to a stop with the wheels turned: finite, ends at rest
    to, st = run(2.0, 1500, 1750)
    _, st2 = run(12.0, 1850, 1500, x0=st[-1])
    assert np.all(np.isfinite(st2)) and abs(st2[-1, 3]) < 2e-3 and abs(st2[-1, 5]) < 0.02


def test_top_speed_and_1600():
    _, st = run(15.0, 1500, 1900)
    assert 0.45 < st[-1, 3] < 0.52
    _, st = run(15.0, 1500, 1600)
    assert 0.35 < st[-1, 3] < 0.41


# ---------------------------------------------------------------------------- effects
ZERO = {n: {k: 0.0 for k in ks} for n, ks in S.EFFECT_PARAMS.items()}


@pytest.mark.parametrize("name", list(S.EFFECT_PARAMS) + ["all"])
def test_zero_effect_equals_nominal(name):
    eff = ZERO if name == "all" else {name: ZERO[name]}
    a = S.make_log({}, 11, duration_s=8.0)
    b = S.make_log(eff, 11, duration_s=8.0)
    for x, y in zip(a[:3], b[:3]):
        assert np.array_equal(x, y)
    assert b[3]["effects"] == {}


def test_latency_shifts_response_exactly():
    ct, cu = S.make_manoeuvre(np.random.default_rng(5), 12.0, 20.0)
    to = np.arange(0, 12.0001, 0.01)
    base = S.simulate(ct, cu, to, P)
    for d in (0.05, 0.0537):
        st = S.simulate(ct, cu, to + d, P, {"latency": {"delay_s": d}})
        assert np.abs(st - base).max() < 1e-6
        # before the first command acts: trims, i.e. at rest
        st0 = S.simulate(ct, cu, np.linspace(0, d, 5), P, {"latency": {"delay_s": d}})
        assert np.abs(st0).max() == 0.0


def test_latency_log_keeps_sent_commands():
    a = S.make_log({}, 4, duration_s=10.0)
    b = S.make_log({"latency": {"delay_s": 0.15}}, 4, duration_s=10.0)
    assert np.array_equal(a[2], b[2]) and np.array_equal(a[0], b[0])
    assert np.abs(a[1][:, :2] - b[1][:, :2]).max() > 0.01


def test_steering_rate_limit_slews():
    rate = 0.8
    ct = np.array([0.0, 1.0])
    cu = np.array([[1500.0, 1650.0], [1900.0, 1650.0]])
    to = np.arange(0, 2.0001, 0.01)
    st = S.simulate(ct, cu, to, P, {"steering_rate_limit": {"rate_rad_s": rate}})
    target = -400 * P["K_delta"]
    exp = np.clip(-rate * (to - 1.0), target, 0.0)
    assert np.abs(st[:, 7] - exp).max() < 2e-3
    mid = (to > 1.05) & (to < 1.3)
    assert np.allclose(np.diff(st[mid, 7]) / 0.01, -rate, rtol=1e-9)
    nom = S.simulate(ct, cu, to, P)
    assert abs(nom[to > 1.02, 7] - target).max() < 1e-6


def test_steering_nonlinearity_tanh_target():
    dmax = 0.2
    for pwm in (1100, 1300, 1700):
        _, st = run(0.5, pwm, 1500, {"steering_nonlinearity": {"delta_max_rad": dmax}})
        d = -P["K_delta"] * (pwm - 1500)
        assert st[-1, 7] == pytest.approx(dmax * math.tanh(d / dmax), abs=1e-9)


def test_steering_offset_curves_straight_driving():
    _, nom = run(8.0, 1500, 1650)
    assert np.abs(nom[:, 1:3]).max() == 0.0
    for off in (0.04, -0.03):
        _, st = run(8.0, 1500, 1650, {"steering_offset": {"offset_rad": off}})
        assert st[-1, 7] == pytest.approx(off, abs=1e-9)
        assert np.sign(st[-1, 2]) == np.sign(off) and abs(st[-1, 2]) > 0.3
        assert np.sign(st[-1, 1]) == np.sign(off)


def test_throttle_deadband():
    db = 40.0
    _, st = run(5.0, 1500, 1500 + db - 1, {"throttle_deadband": {"deadband_us": db}})
    assert np.abs(st).max() == 0.0
    _, st = run(5.0, 1500, 1500 - db + 1, {"throttle_deadband": {"deadband_us": db}})
    assert np.abs(st).max() == 0.0
    _, st = run(8.0, 1500, 1500 + db + 60, {"throttle_deadband": {"deadband_us": db}})
    assert st[-1, 6] == pytest.approx(P["K_omega"] * 60, rel=1e-3)
    _, nom = run(8.0, 1500, 1500 + db - 1)
    assert nom[-1, 3] > 0.1


def test_battery_sag():
    rate = 0.004
    to, st = run(30.0, 1500, 1700, {"battery_sag": {"rate_per_s": rate}})
    # first-order lag of a ramp: w(t) = K e (1 - rate (t - tau_omega)) once settled
    late = to > 10
    exp = P["K_omega"] * 200 * (1 - rate * (to[late] - P["tau_omega"]))
    assert np.allclose(st[late, 6], exp, rtol=1e-4)
    to, st = run(12.0, 1500, 1700, {"battery_sag": {"rate_per_s": 0.5}})
    assert abs(st[-1, 6]) < 0.02 and abs(st[-1, 3]) < 0.01  # K_omega -> 0 after 2 s


def test_tire_saturation_bounds_lateral_acceleration():
    fmax = 0.25
    _, nom = run(15.0, 1150, 1700)
    _, st = run(15.0, 1150, 1700, {"tire_saturation": {"force_max_n": fmax}})
    a_nom = abs(nom[-1, 3] * nom[-1, 5])
    a_sat = abs(st[-1, 3] * st[-1, 5])
    assert a_nom > 2 * fmax / P["m"]
    # steady cornering: m*(vy_dot + r*vx) = F_yf cos + F_yr with |F| < fmax each
    assert a_sat < 2 * fmax / P["m"] * 1.01
    assert np.all(np.isfinite(st))


def test_marker_offset_pose_is_rotated_body_point():
    fw, lf = -0.12, 0.03
    eff = {"marker_offset": {"forward_m": fw, "left_m": lf}}
    a = S.make_log({}, 8, duration_s=10.0, disturbances=False)
    b = S.make_log(eff, 8, duration_s=10.0, disturbances=False)
    st = b[3]["arrays"]["state"]
    assert np.array_equal(st, a[3]["arrays"]["state"])
    dx = b[1][:, 0] - st[:, 0]
    dy = b[1][:, 1] - st[:, 1]
    c, s = np.cos(st[:, 2]), np.sin(st[:, 2])
    assert np.allclose(c * dx + s * dy, fw, atol=1e-12)      # body forward
    assert np.allclose(-s * dx + c * dy, lf, atol=1e-12)     # body left
    assert np.allclose(np.angle(np.exp(1j * (b[1][:, 2] - st[:, 2]))), 0.0, atol=1e-12)
    assert np.array_equal(a[1][:, :2], st[:, :2])


def test_steering_asymmetric_limits_each_side():
    eff = {"steering_asymmetric": {"delta_left_max_rad": 0.1, "delta_right_max_rad": 0.2,
                                   "trim_offset_rad": 0.01}}
    for pwm in (1100, 1300, 1700, 1900):
        _, st = run(0.5, pwm, 1500, eff)
        a = -P["K_delta"] * (pwm - 1500) + 0.01
        lim = 0.1 if a > 0 else 0.2
        assert st[-1, 7] == pytest.approx(lim * math.tanh(a / lim), abs=1e-9)


def test_tire_pacejka_bounds_each_axle_by_its_peak():
    mu = 0.01
    eff = {"tire_pacejka": {"mu_front": mu, "mu_rear": mu, "shape_c": 1.4, "curvature_e": 0.0}}
    _, nom = run(15.0, 1150, 1700)
    _, st = run(15.0, 1150, 1700, eff)
    L = P["l_f"] + P["l_r"]
    peak_sum = mu * P["m"] * 9.81 * (P["l_r"] + P["l_f"]) / L
    assert abs(nom[-1, 3] * nom[-1, 5]) > peak_sum / P["m"]
    assert abs(st[-1, 3] * st[-1, 5]) < peak_sum / P["m"] * 1.01
    assert np.all(np.isfinite(st))


def test_drivetrain_lag_is_a_second_first_order_stage():
    lag = 0.3
    to, st = run(4.0, 1500, 1650, {"drivetrain": {"lag_s": lag}})
    tw = P["tau_omega"]
    ref = P["K_omega"] * 150 * (1 - (tw * np.exp(-to / tw) - lag * np.exp(-to / lag)) / (tw - lag))
    assert np.abs(st[:, 6] - ref).max() < 1e-6 * P["K_omega"] * 150
    _, fast = run(20.0, 1500, 1900)
    _, slow = run(20.0, 1500, 1900, {"drivetrain": {"v_free_mps": 0.3}})
    assert fast[-1, 3] > 0.4 and slow[-1, 3] < 0.3


def test_pose_time_offset_shifts_the_reported_time_axis():
    a = S.make_log({}, 8, duration_s=10.0, disturbances=False)
    b = S.make_log({"pose_time_offset": {"pose_lag_s": -0.05}}, 8, duration_s=10.0,
                   disturbances=False)
    # (the extra output instants split the RK4 steps differently: equal to rounding)
    np.testing.assert_allclose(a[3]["arrays"]["state"], b[3]["arrays"]["state"], atol=1e-9)
    np.testing.assert_allclose(b[1][:-5], a[1][5:], atol=1e-9)  # 5 rows (50 ms) early


# ---------------------------------------------------------------------------- sections 4/5
def test_packet_loss_delivers_stale_frame_with_reconnection_stamp():
    rng = np.random.default_rng(0)
    t = np.arange(2000) * 0.01
    pose = np.stack([t, -t, 0.01 * t], axis=1)
    tr, pr, idx, info = S.disturb(rng, t, pose, 0.0, 0.0, 0.0, 0.1, 0.01)
    assert info["gaps"]
    for t0, t1 in info["gaps"]:
        assert 0.2 - 1e-9 <= t1 - t0 <= 0.5 + 0.01 + 1e-9
        k = int(np.flatnonzero(np.isclose(tr, t1))[0])
        assert np.allclose(pr[k], pose[int(round(t0 / 0.01))])      # stale frame
        assert tr[k - 1] < t0                                         # nothing during the gap
    assert np.all(np.diff(tr) > 0)


def test_log_disturbances_and_commands():
    t, pose, u, info = S.make_log({}, 21, duration_s=30.0)
    ar = info["arrays"]
    assert np.all(pose[:, 2] > -np.pi) and np.all(pose[:, 2] <= np.pi)
    err = pose[:, :2] - ar["pose_true"][ar["row_index"], :2]
    good = np.abs(err).max(axis=1) < 0.02
    assert 0.001 <= np.std(err[good]) <= 0.004
    assert info["n_outliers"] > 0 and len(info["loss_gaps"]) > 0
    assert len(t) < len(ar["t"])
    # commands at each stamp: the last one sent at or before it
    k = np.searchsorted(ar["cmd_t"], t + 1e-9) - 1
    assert np.array_equal(u, ar["cmd_u"][k])
    assert u[:, 0].min() >= 1100 and u[:, 0].max() <= 1900
    assert set(np.unique(u[:, 1])) <= set(np.arange(1500, 1801))
    assert np.mean(u[:, 1] >= 1540) > 0.6
    for k_, f in info["param_factors"].items():
        assert 0.9 <= f <= 1.1 and info["params"][k_] == pytest.approx(P[k_] * f)


def test_cli_writes_readable_set(tmp_path):
    assert S.main(["--out", str(tmp_path), "--seed", "3", "--duration", "4"]) == 0
    index = json.loads((tmp_path / "index.json").read_text())
    assert len(index["cases"]) == 13
    singles = [c for c in index["cases"] if len(c["effects"]) == 1]
    assert sorted(next(iter(c["effects"])) for c in singles) == sorted(S.BASE_EFFECTS)
    assert sum(len(c["effects"]) == 0 for c in index["cases"]) == 2
    assert sum(len(c["effects"]) == 2 for c in index["cases"]) == 3
    for c in index["cases"]:
        log = read_pose_log(tmp_path / c["log"])
        assert len(log) > 300 and log.units == "pwm"
        truth = json.loads((tmp_path / c["truth"]).read_text())
        assert truth["effects"] == c["effects"]
        for name, ps in truth["effects"].items():
            for k, v in ps.items():
                lo, hi, signed = S.RANGES[name][k]
                assert (lo <= abs(v) <= hi) if signed else (lo <= v <= hi)
