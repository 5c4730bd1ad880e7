"""Our dynamics against the independent simulator (tests/indep_sim.py) where the contract leaves
the model to the implementation: the low-speed blend, reached for long stretches by a rover
whose saturated tyres make it slide sideways at walking pace."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import indep_sim as S  # noqa: E402

from rover_model.dynamics import simulate_grid  # noqa: E402
from rover_model.effects import Effects  # noqa: E402
from rover_model.vehicle import SYSID_PARAMS, load_vehicle  # noqa: E402


@pytest.mark.heavy
@pytest.mark.parametrize("force_max_n", [0.22, 0.0])
def test_two_second_predictions_from_true_states_agree(force_max_n):
    eff = {"tire_saturation": {"force_max_n": force_max_n}} if force_max_n else {}
    _t, _pose, _u, info = S.make_log(eff, 1008, 40.0, disturbances=False, cmd_rate_hz=20.0)
    arr = info["arrays"]
    st, cmd_t, cmd_u = arr["state"], arr["cmd_t"], arr["cmd_u"]
    vx = st[:, 3]
    if force_max_n:
        # the regime this is about: mostly below 0.1 m/s, sliding (|vy| > vx)
        assert np.mean(vx < 0.1) > 0.3 and np.mean(np.abs(st[:, 4]) > vx) > 0.3
    params = dataclasses.replace(load_vehicle(), **{k: info["params"][k] for k in SYSID_PARAMS})
    dt = 0.05
    grid = np.arange(0.0, 38.0, dt)
    u = S.zoh(cmd_t, cmd_u, grid)
    row = np.round(grid / 0.01).astype(int)
    err = []
    for s0 in range(20, grid.size - 41, 10):
        out = simulate_grid(st[row[s0]], u[s0:s0 + 40], dt, params, Effects(force_max_n=force_max_n),
                            t0_s=grid[s0], u_before=u[s0 - 1])
        end = st[row[s0 + 40]]
        err.append(np.hypot(out[-1, 0] - end[0], out[-1, 1] - end[1]))
    rms = float(np.sqrt(np.mean(np.square(err))))
    # a wider low-speed blend band or a slower relaxation to the kinematic bicycle fails this
    # at 0.22 N, where the rover slides sideways at walking pace (docs/MODEL.md)
    assert rms < (0.01 if force_max_n else 1e-3), rms


REAL_CAR = {
    "steering_asymmetric": {"delta_left_max_rad": 0.15, "delta_right_max_rad": 0.24,
                            "trim_offset_rad": -0.02},
    "tire_pacejka": {"mu_front": 0.015, "mu_rear": 0.009, "shape_c": 1.4, "curvature_e": -0.3},
    "drivetrain": {"lag_s": 0.2, "v_free_mps": 0.7},
    "pose_time_offset": {"pose_lag_s": -0.06},
    "rolling_friction": {"force_n": 2.0},
    "motor_force": {"gain_n_per_unit": 0.008},
    "steering_drag": {"force_n_per_rad": 5.0},
    "viscous_friction": {"coeff_n_s_per_m": 3.0},
    "tire_balance": {"rear_bias": 0.3},
}


@pytest.mark.parametrize("name", list(REAL_CAR))
def test_real_car_effects_agree_with_the_independent_simulator(name):
    """An open-loop run from rest with one real-car effect on: our model (50 Hz grid, the lag
    as the interval mean of the lagged command) against the independent simulator (1 ms RK4,
    the lag as a ninth ODE state), written separately from the definitions in docs/MODEL.md."""
    eff = {name: REAL_CAR[name]}
    t, pose, u_rows, info = S.make_log(eff, 1011, 12.0, disturbances=False, cmd_rate_hz=20.0,
                                       scale_params=False)
    arr = info["arrays"]
    ours = Effects(**REAL_CAR[name])
    params = load_vehicle()
    dt = 0.05
    grid = np.arange(0.0, 12.0 + 1e-9, dt)
    u = S.zoh(arr["cmd_t"], arr["cmd_u"], grid[:-1])
    x0 = np.array([0.0, 0.0, info["psi0_rad"], 0, 0, 0, 0, 0])
    trim = np.array([params.steer_trim, params.throttle_trim])
    states = simulate_grid(x0, u, dt, params, ours, u_before=trim)
    row = np.round(grid / 0.01).astype(int)
    from rover_model.dynamics import observe_pose, pose_stream
    mine = pose_stream(grid, observe_pose(states, ours), ours)
    theirs = arr["pose_true"][row]
    # (an early pose stream needs states past the run's end: `pose_stream` holds the last one)
    keep = grid <= grid[-1] - 0.1
    mine, theirs, states = mine[keep], theirs[keep], states[keep]
    err = np.hypot(mine[:, 0] - theirs[:, 0], mine[:, 1] - theirs[:, 1])
    # the effect matters: without it the two differ by far more
    plain = simulate_grid(x0, u, dt, params, Effects(), u_before=trim)[keep]
    err0 = np.hypot(plain[:, 0] - theirs[:, 0], plain[:, 1] - theirs[:, 1])
    assert err0.max() > 0.02, err0.max()
    assert err.max() < 0.1 * err0.max() and err.max() < 5e-3, (err.max(), err0.max())
