"""`rover-gcs sysid` end to end: malformed logs give file:line:column errors; a short
synthetic log yields the contracts-section-8 JSON, plots and a verdict."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gcs.cli import main
from gcs.sysid.synthetic import make_log
from rover_common.pose_log import write_pose_log


def test_malformed_log_names_file_line_column(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,yaw,steer_pwm,throttle_pwm\n0.0,0,0,0,1500,1500\n"
                   "0.02,0,0,zero,1500,1500\n")
    rc = main(["sysid", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"{bad}:3: column 4 (yaw)" in err


def test_missing_column_and_backwards_time(tmp_path, capsys):
    bad = tmp_path / "nocol.csv"
    bad.write_text("t,x,yaw,steer_pwm,throttle_pwm\n0,0,0,1500,1500\n")
    assert main(["sysid", str(bad)]) == 2
    assert "header lacks column 'y'" in capsys.readouterr().err
    back = tmp_path / "back.csv"
    back.write_text("t,x,y,yaw,steer_pwm,throttle_pwm\n0.1,0,0,0,1500,1500\n0.05,0,0,0,1500,1500\n")
    assert main(["sysid", str(back)]) == 2
    assert f"{back}:3: column 1 (t)" in capsys.readouterr().err


def test_an_unusable_log_gets_its_one_line_error_without_the_units_warning(tmp_path, capsys):
    f = tmp_path / "nocmd.csv"
    f.write_text("t,x,y,yaw,steer_cmd,throttle_cmd\n0,0,0,0,nan,nan\n0.1,0,0,0,nan,nan\n")
    assert main(["sysid", str(f)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "no finite command rows" in err[0]


@pytest.mark.heavy
def test_sysid_json_report_and_validation(tmp_path):
    # low noise and few free parameters keep this end-to-end run short
    from mocap_bridge.disturbances import DisturbanceConfig
    dist = DisturbanceConfig(noise_var=(1e-6, 1e-6, 1e-6), outlier_prob=0.01,
                             outlier_var=(0.1, 0.1, 0.1))
    paths = []
    for seed in (11, 12):
        lg = make_log(seed=seed, duration_s=16.0, disturbance=dist)
        p = tmp_path / f"log{seed}.csv"
        write_pose_log(p, lg.t, lg.pose, lg.u)
        paths.append(p)
    # profile: the true parameters except the two to identify, which start at the nominal ones
    from gcs.sysid.synthetic import TRUTH_OVERRIDES
    prof = tmp_path / "veh.yaml"
    lines = ["vehicle:", "  name: test_rover"]
    lines += [f"  {k}: {v}" for k, v in TRUTH_OVERRIDES.items() if k not in ("K_delta", "K_omega")]
    prof.write_text("\n".join(lines) + "\n")
    out = tmp_path / "res.json"
    rep = tmp_path / "rep"
    rc = main(["sysid", str(paths[0]), "--vehicle", str(prof), "--validate", str(paths[1]),
               "--report", str(rep), "--json", str(out), "--free", "K_delta,K_omega",
               "--profile-guess", "--max-nfev", "15"])
    assert rc == 0
    obj = json.loads(out.read_text())
    assert set(obj["params"]) == {"K_delta", "K_omega"}
    assert set(obj["fit"]) == {"rmse_xy", "rmse_yaw", "nrmse_pct"}
    assert obj["validation"] is not None and obj["validation"]["rmse_xy"] < 0.05
    assert obj["preprocessing"]["outlier"] > 0
    assert isinstance(obj["verdict"], str) and obj["verdict"]
    assert abs(obj["params"]["K_delta"] / 0.00075 - 1) < 0.03
    for n, v in obj["params"].items():
        lo, hi = obj["ci95"][n]
        assert lo <= v <= hi
    assert obj["ci_method"].startswith("profile likelihood")
    for f in ("fit_states.png", "fit_trajectory.png", "validation0_states.png", "result.json"):
        assert (rep / f).stat().st_size > 0
    assert np.isfinite(obj["elapsed_s"])


@pytest.mark.heavy
def test_sysid_on_several_runs_fits_them_together_and_scores_each(tmp_path, capsys):
    # two runs of one vehicle, with the synthetic logs' mocap noise, outliers and losses:
    # identified together they pin the two gains tighter than either run alone, each run is
    # scored on its own (its free run from its own first sample), and the headline pools them
    from gcs.sysid.synthetic import TRUTH_OVERRIDES
    paths = []
    for seed in (21, 22):
        lg = make_log(seed=seed, duration_s=12.0)
        p = tmp_path / f"run{seed}.csv"
        write_pose_log(p, lg.t, lg.pose, lg.u)
        paths.append(str(p))
    prof = tmp_path / "veh.yaml"
    prof.write_text("vehicle:\n  name: test_rover\n" + "".join(
        f"  {k}: {v}\n" for k, v in TRUTH_OVERRIDES.items() if k not in ("K_delta", "K_omega")))
    common = ["--vehicle", str(prof), "--free", "K_delta,K_omega", "--profile-guess", "--max-nfev", "15"]
    objs = {}
    for name, logs in (("first", paths[:1]), ("both", paths)):
        out = tmp_path / f"{name}.json"
        assert main(["sysid", *logs, *common, "--json", str(out), "--report", str(tmp_path / name)]) == 0
        objs[name] = json.loads(out.read_text())
    both, first = objs["both"], objs["first"]
    assert both["logs"] == paths and [r["log"] for r in both["fit_per_log"]] == paths
    assert "fit_per_log" not in first and first["log"] == paths[0]
    for n, truth in (("K_delta", TRUTH_OVERRIDES["K_delta"]), ("K_omega", TRUTH_OVERRIDES["K_omega"])):
        lo, hi = both["ci95"][n]
        assert lo <= truth <= hi, (n, lo, hi)
        assert both["stderr"][n] < first["stderr"][n]
    runs = both["fit_per_log"]
    for key in ("rmse_xy",):
        vals = [r[key] for r in runs]
        assert min(vals) <= both["fit"][key] <= max(vals)
        fr = [r["free_run"][key] for r in runs]
        assert min(fr) <= both["free_run"][key] <= max(fr)
    assert both["free_run"]["duration_s"] == pytest.approx(sum(r["free_run"]["duration_s"] for r in runs))
    assert all(r["free_run"]["rmse_xy"] < 0.2 for r in runs)       # no run drifts across a join
    assert both["preprocessing"]["gaps"] == sum(c["gaps"] for c in both["preprocessing_per_log"])
    assert both["preprocessing"]["rows"] == sum(c["rows"] for c in both["preprocessing_per_log"])
    out = capsys.readouterr().out
    assert "identifying on the 2 runs together" in out and out.count("  run:") == 2
    assert (tmp_path / "both" / "fit1_states.png").stat().st_size > 0
