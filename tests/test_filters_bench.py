"""Smoke tests of the two filter benchmarks (small sizes; no timing assertions)."""
from __future__ import annotations

import json

import pytest

from gcs.cli import main


@pytest.mark.heavy
def test_bench_observers_writes_the_contract_json(tmp_path):
    out = tmp_path / "obs.json"
    rc = main(["bench", "observers", "--trials", "3", "--steps", "60", "--jobs", "1",
               "--plots", str(tmp_path / "plots"), "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert set(r["scenarios"]) == {"kinematic", "identified_small_q", "identified_large_q"}
    for scen in r["scenarios"].values():
        assert set(scen) == {"gaussian", "outliers", "packet_loss"}
        for cell in scen.values():
            assert {"ekf", "ekf_iw", "ekf_b", "ekf_b_adp", "ekf_iw_adp", "wolf", "ekf_aqr"} <= set(cell)
            for v in cell.values():
                assert set(v) >= {"rmse_xy_mean", "rmse_xy_median", "emax_xy_mean", "us_per_step"}
    assert r["thesis"]["identified_small_q"]["gaussian"]["ekf"]["rmse_xy_mean"] == 0.126386
    assert r["elapsed_s"] > 0 and len(r["findings"]) >= 4
    assert all(isinstance(f["reproduced"], bool) for f in r["findings"])
    assert len(list((tmp_path / "plots").glob("*.png"))) == 3


def test_bench_speed_writes_the_contract_json(tmp_path):
    out = tmp_path / "speed.json"
    rc = main(["bench", "speed", "--steps", "40", "--batched-steps", "10", "--trials", "5",
               "--repeats", "1", "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["reference"]["filterpy_ekf_us_per_step"] > 0
    assert set(r["filters"]) >= {"ekf", "ekf_b_adp", "ekf_aqr"}
    for v in r["filters"].values():
        assert v["us_per_step"] > 0 and v["us_per_trial_step_batched"] > 0
    assert "filterpy_over_ekf" in r["ratios"]
