"""The 95 % intervals of `rover-gcs sysid` contain the truth on logs it did not produce.

Logs of the independent simulator (`tests/indep_sim.py`: its own integrator, parameters
drawn 10 % around nominal, mocap noise, outliers and packet loss), no effects; the seven
Table 4.1 parameters fitted from the thesis initial guesses, as `rover-gcs sysid` does. At
least 90 % of the reported profile-likelihood intervals must contain the truth, and the
intervals must stay informative where the data pin a parameter (K_delta within a few %).
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import indep_sim as S  # noqa: E402

from gcs.sysid import core  # noqa: E402
from rover_common.pose_log import read_pose_log, write_pose_log  # noqa: E402
from rover_model.vehicle import SYSID_PARAMS, load_vehicle  # noqa: E402

SEEDS = (201, 202, 203)
DURATION_S = 25.0


@pytest.mark.heavy
@pytest.mark.integration
@pytest.mark.timeout(1800)
def test_profile_intervals_cover_the_truth(tmp_path):
    base = load_vehicle("dcsc_rover")
    hits, total, misses = 0, 0, []
    for seed in SEEDS:
        t, pose, u, info = S.make_log({}, seed, DURATION_S)
        path = tmp_path / f"s{seed}.csv"
        write_pose_log(path, t, pose, u, "pwm")
        res = core.fit(core.prepare(read_pose_log(path), base), base, max_nfev=60, intervals=True)
        for n in SYSID_PARAMS:
            lo, hi = res.intervals[n]
            truth = info["params"][n]
            total += 1
            if lo <= truth <= hi:
                hits += 1
            else:
                misses.append(f"seed {seed} {n}: truth {truth:.5g} outside [{lo:.5g}, {hi:.5g}] "
                              f"(fit {res.values[n]:.5g})")
        lo, hi = res.intervals["K_delta"]
        assert hi - lo < 0.1 * res.values["K_delta"], "K_delta interval uninformative"
    assert hits >= 0.9 * total, f"{hits}/{total} intervals contain the truth; " + "; ".join(misses)
