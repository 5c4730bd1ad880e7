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
