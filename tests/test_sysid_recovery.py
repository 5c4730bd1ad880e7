"""Identification recovers known parameters from synthetic logs of our own model.

Logs: `simulate_grid` under non-nominal parameters, a random manoeuvre of steering and
throttle steps/sines, mocap noise of variance 1e-3, 1 % outliers, packet loss (gaps and stale
frames at reconnection) and duplicated rows (`gcs.sysid.synthetic`).
"""
from __future__ import annotations

import numpy as np
import pytest

from gcs.sysid import core
from gcs.sysid.preprocess import prepare_arrays
from gcs.sysid.synthetic import TRUTH_OVERRIDES, make_log
from mocap_bridge.disturbances import DisturbanceConfig
from rover_model.effects import Effects
from rover_model.vehicle import SYSID_PARAMS, load_vehicle

TRUTH = load_vehicle("dcsc_rover").replace(**TRUTH_OVERRIDES)


def _check_honest(res, truth: dict):
    for n, v in res.values.items():
        se = res.stderr[n]
        if np.isfinite(se) and se / abs(v) < 0.10:
            assert abs(v - truth[n]) <= 3 * se, f"{n}: {v} vs truth {truth[n]} (stderr {se})"


@pytest.mark.heavy
def test_actuator_gains_from_disturbed_log():
    """K_delta, K_omega, tau_omega with the tyre/drag parameters known (fast)."""
    lg = make_log(seed=21, duration_s=40.0)
    prep = prepare_arrays(lg.t, lg.pose, lg.u)
    start = TRUTH.replace(K_delta=0.000835728, K_omega=0.1416, tau_omega=1.81983)
    free = core.free_spec(["K_delta", "K_omega", "tau_omega"], start, thesis_guess=False)
    res = core.fit(prep, start, free=free, max_nfev=30)
    assert abs(res.values["K_delta"] / TRUTH.K_delta - 1) < 0.03
    _check_honest(res, TRUTH_OVERRIDES)
    # the fit error sits at the noise floor (sqrt(2) * 3.2 cm)
    assert res.metrics["rmse_xy"] < 1.15 * np.sqrt(2e-3)


@pytest.mark.heavy
def test_generic_effect_parameters():
    """Effects fields fit like vehicle fields."""
    eff_true = Effects(delay_s=0.07, offset_rad=0.03)
    dist = DisturbanceConfig(noise_var=(1e-5, 1e-5, 1e-5))
    lg = make_log(seed=5, duration_s=30.0, params=TRUTH, effects=eff_true, disturbance=dist)
    prep = prepare_arrays(lg.t, lg.pose, lg.u)
    free = core.free_spec(["delay_s", "offset_rad", "K_delta"], TRUTH)
    free["K_delta"] = (0.0008, 0.0004, 0.0016)
    res = core.fit(prep, TRUTH, free=free, max_nfev=30)
    assert abs(res.values["delay_s"] - 0.07) < 0.01
    assert abs(res.values["offset_rad"] - 0.03) < 0.005
    assert res.effects.delay_s == pytest.approx(res.values["delay_s"])
    # prediction API on held-out data of the same vehicle
    lg2 = make_log(seed=6, duration_s=20.0, params=TRUTH, effects=eff_true, disturbance=dist)
    prep2 = prepare_arrays(lg2.t, lg2.pose, lg2.u)
    ks = core.predict_kstep(prep2, res.params, res.effects, horizon_s=1.0)
    ks0 = core.predict_kstep(prep2, TRUTH, Effects(), horizon_s=1.0)
    assert ks.rmse_xy < ks0.rmse_xy
    assert ks.resid.shape[1] == 3 and ks.lag_s.shape == ks.resid.shape[:1]


@pytest.mark.heavy
@pytest.mark.integration
@pytest.mark.timeout(900)
def test_full_table_4_1_recovery():
    """All seven Table 4.1 parameters from the thesis initial guesses (60 s of data: K_delta
    within 0.4 % of the truth; 120 s took 100 s of a loaded CI machine)."""
    lg = make_log(seed=2, duration_s=60.0)
    prep = prepare_arrays(lg.t, lg.pose, lg.u)
    res = core.fit(prep, load_vehicle("dcsc_rover"), max_nfev=60)
    assert set(res.values) == set(SYSID_PARAMS)
    assert abs(res.values["K_delta"] / TRUTH.K_delta - 1) < 0.03
    _check_honest(res, TRUTH_OVERRIDES)
    # 1.3-2 ms steering time constant at 50 Hz: the data cannot pin it, and the report says so
    assert "not_identifiable" in res.flags.get("tau_delta", []) or \
        res.stderr["tau_delta"] / res.values["tau_delta"] > 0.1
