"""Identification against logs from an independent integrator of the contract model.

The truth is integrated by scipy's LSODA (rtol 1e-9) with the actuators as plain first-order
ODEs and zero-order-hold commands, not by our RK4 with closed-form actuators, so the fit meets
a model it did not produce itself (what the hidden logs of an independent simulator are).
Observed with 1 cm Gaussian noise and 1 % outliers, written and read back as a contract pose
log. Exercises the whole pipeline: read, clean, fit, validate.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gcs.sysid import core
from gcs.sysid.synthetic import manoeuvre
from rover_common.pose_log import read_pose_log, write_pose_log
from rover_model import dynamics_ref as D  # the numpy reference: its scalar derivative and math namespace
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import SYSID_PARAMS, load_vehicle

TRUTH = {"C_alpha": 4.2, "C_sigma": 2.9, "mu": 11.5, "K_delta": 0.00088, "K_omega": 0.15,
         "tau_delta": 0.0015, "tau_omega": 1.1}


def _lsoda_log(path, seed: int, duration_s: float, noise_m: float = 0.01):
    p = load_vehicle("dcsc_rover").replace(**TRUTH)
    rng = np.random.default_rng(seed)
    dt = 0.02
    n = int(duration_s / dt)
    u = manoeuvre(rng, n, dt, p)
    x = np.zeros(8)
    x[2] = rng.uniform(-3, 3)

    def f(_t, s, d_tgt, w_tgt):
        d = D._derivatives(s[2], s[3], s[4], s[5], s[6], s[7], p, NO_EFFECTS, D._S)
        return [*d, (w_tgt - s[6]) / p.tau_omega, (d_tgt - s[7]) / p.tau_delta]

    poses = [x[:3].copy()]
    for k in range(n - 1):
        d_tgt, w_tgt = D.actuator_targets(u[k, 0], u[k, 1], p, NO_EFFECTS, 0.0, D._S)
        x = solve_ivp(f, (0.0, dt), x, args=(d_tgt, w_tgt), method="LSODA", rtol=1e-9,
                      atol=1e-11).y[:, -1]
        poses.append(x[:3].copy())
    pose = np.array(poses) + rng.normal(0, noise_m, (n, 3))
    out = rng.random(n) < 0.01
    pose[out] += rng.normal(0, 0.3, (int(out.sum()), 3))
    write_pose_log(path, np.arange(n) * dt, pose, u, "pwm")
    return path


@pytest.mark.heavy
@pytest.mark.integration
def test_recovers_an_independent_integrators_parameters(tmp_path):
    ident = read_pose_log(_lsoda_log(tmp_path / "ident.csv", 11, 60.0))
    held = read_pose_log(_lsoda_log(tmp_path / "held.csv", 12, 30.0))
    base = load_vehicle("dcsc_rover")
    prep = core.prepare(ident, base)
    res = core.fit(prep, base, max_nfev=60)
    assert abs(res.values["K_delta"] / TRUTH["K_delta"] - 1) < 0.03
    for n in SYSID_PARAMS:
        v, se = res.values[n], res.stderr[n]
        if np.isfinite(se) and se / abs(v) < 0.10:
            assert abs(v - TRUTH[n]) <= 3 * se, f"{n}: {v:.6g} vs {TRUTH[n]} (stderr {se:.3g})"
    hprep = core.prepare(held, base)
    ks = core.predict_kstep(hprep, res.params, res.effects, horizon_s=1.0)
    assert ks.rmse_xy < 0.05
    fr = core.free_run(hprep, res.params, res.effects)
    assert fr.rmse_xy < 0.25  # 30 s open loop
