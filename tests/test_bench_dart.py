"""`rover-gcs bench dart`: the comparison against the DART authors' values, the target verdicts
(pure, sub-second) and one smoke run of the CLI on the first seconds of two DART logs."""
from __future__ import annotations

import json
import subprocess

import pytest

from gcs.diagnose import bench_dart as B
from gcs.diagnose import dart_reference as R


def _pair(ident, val, selected, shrink=60.0, wall=30.0, nominal=None):
    return {"ident": ident, "validate": val, "selected": selected, "nominal": nominal or {},
            "shrink_pct": shrink, "wall_s": wall}


def test_authors_file_maps_to_catalogue_parameters():
    from rover_model.effects import EFFECT_PARAMS

    a = B.load_authors()
    derived = {"min_limit_rad", "max_limit_rad"}
    for v in a["values"]:
        if v["param"] is None or v["param"].startswith("nominal."):
            continue
        eff, par = v["param"].split(".")
        assert par in EFFECT_PARAMS[eff] or (eff == "steering_asymmetric" and par in derived)
    fwd = next(v for v in a["values"] if v["param"] == "marker_offset.forward_m")["value"]
    # the comparison's forward offset is the one the authors' model puts the Vicon point at
    assert B.reference_params(a).marker_ahead_of_cog_m == pytest.approx(fwd, abs=5e-4)
    # and its trim offset is on the angle, as the catalogue's is: the authors' command offset
    # through their map's slope (dart_reference.catalogue_effects)
    from gcs.diagnose.dart_reference import catalogue_effects

    trim = next(v for v in a["values"] if v["param"] == "steering_asymmetric.trim_offset_rad")["value"]
    want = catalogue_effects(B.reference_params(a))["steering_asymmetric"]["trim_offset_rad"]
    assert trim == pytest.approx(want, abs=5e-4)


def test_compare_counts_effects_selected_often_and_close():
    authors = [{"name": "dead band", "value": 0.164, "param": "throttle_deadband.deadband_us"},
               {"name": "small limit", "value": 0.37, "param": "steering_asymmetric.min_limit_rad"},
               {"name": "big limit", "value": 0.51, "param": "steering_asymmetric.max_limit_rad"},
               {"name": "lag", "value": 0.084, "param": "drivetrain.lag_s"},
               {"name": "yaw", "value": 0.0077, "param": None}]
    asym = {"effect": "steering_asymmetric",
            "params": {"delta_left_max_rad": 0.50, "delta_right_max_rad": 0.35, "trim_offset_rad": 0.0}}
    pairs = [_pair("a", "b", [{"effect": "throttle_deadband", "params": {"deadband_us": 0.15}}, asym]),
             _pair("b", "a", [{"effect": "throttle_deadband", "params": {"deadband_us": 0.16}},
                              {"effect": "drivetrain", "params": {"lag_s": 0.084, "v_free_mps": 0.0}}]),
             _pair("a", "c", [])]
    rows = {r["name"]: r for r in B.compare(authors, pairs)}
    assert rows["dead band"]["within"] and rows["dead band"]["ours_median"] == pytest.approx(0.155)
    assert rows["dead band"]["selected_in"] == 2
    assert rows["small limit"]["ours_median"] == pytest.approx(0.35)   # the smaller side, whichever it is
    assert rows["big limit"]["ours_median"] == pytest.approx(0.50)
    assert not rows["small limit"]["within"]      # close, but selected on 1 of 3 pairs only
    assert not rows["lag"]["within"]
    assert not rows["yaw"]["within"] and rows["yaw"]["ours_median"] is None


def test_a_nominal_value_at_a_bound_of_its_fit_is_left_out_and_said():
    authors = [{"name": "steering lag", "value": 0.129, "param": "nominal.tau_delta"}]
    pairs = [_pair("a", "b", [], nominal={"tau_delta": 0.13}),
             {**_pair("b", "a", [], nominal={"tau_delta": 1.5}), "nominal_at_bound": ["tau_delta"]},
             {**_pair("c", "a", [], nominal={"tau_delta": 0.0017}), "nominal_at_bound": ["tau_delta"]}]
    (r,) = B.compare(authors, pairs)
    assert r["ours_per_pair"] == [0.13, None, None] and r["ours_median"] == 0.13
    assert not r["within"]                     # a value of the data's on 1 of 3 pairs only
    assert "at a bound of the nominal fit on 2 of 3 pairs" in r["note"]


def test_compare_takes_a_measured_entry_from_its_per_log_values():
    authors = [{"name": "stream lag", "value": 0.09, "param": None, "measured": "stream_lag"},
               {"name": "not measured here", "value": 1.0, "param": None, "measured": "other"}]
    rows = {r["name"]: r for r in B.compare(authors, [_pair("a", "b", [])],
                                            measured={"stream_lag": [0.08, 0.10, None, 0.095]})}
    r = rows["stream lag"]
    assert r["within"] and r["ours_median"] == pytest.approx(0.095) and (r["selected_in"], r["pairs"]) == (3, 4)
    assert r["measured"] == "stream_lag"
    assert not rows["not measured here"]["within"] and rows["not measured here"]["measured"] is None
    far = B.compare(authors[:1], [], measured={"stream_lag": [0.2, 0.21]})[0]
    assert not far["within"] and far["rel_error"] > 1.0
    rare = B.compare(authors[:1], [], measured={"stream_lag": [0.09, None, None]})[0]
    assert not rare["within"]              # measured on one log of three only
    assert "measured: stream_lag" in B._table(B.compare(authors[:1], [], measured={"stream_lag": [0.09]}), [])


def test_an_effect_counts_when_all_its_values_are_within():
    authors = [{"name": "ahead", "effect": "point", "value": 0.115, "param": None, "measured": "marker_ahead"},
               {"name": "yaw", "effect": "point", "value": 0.0077, "param": None, "measured": "marker_yaw_offset"},
               {"name": "lateral", "effect": "point", "value": -0.01, "param": "marker_offset.left_m"},
               {"name": "lag", "value": 0.09, "param": None, "measured": "stream_lag"}]
    measured = {"marker_ahead": [0.113], "marker_yaw_offset": [0.0086], "stream_lag": [0.085, 0.09]}
    comp = B.compare(authors, [_pair("a", "b", [])], measured=measured)
    assert [c["effect"] for c in comp] == ["point", "point", "point", "lag"]
    full, part = B.effects_within(comp)
    assert full == ["lag"] and part == ["point (2 of its 3 values: ahead, yaw)"]
    v = {f["text"]: f for f in B.verdicts([_pair("a", "b", [])], comp, [])}
    d = v[">= 3 documented effects within 30 % of the authors' values"]["detail"]
    assert d.startswith("1 with every value within: lag; partly: point") and "the logs pooled" in d


def test_a_value_the_diagnosis_fits_and_a_measurement_gives_has_a_row_for_each():
    authors = [{"name": "dead band", "value": 0.164, "param": "throttle_deadband.deadband_us",
                "measured": "drive_deadband"},
               {"name": "friction", "value": 1.27, "param": "rolling_friction.force_n", "measured": "drive_coulomb",
                "documented": False},
               {"name": "lag", "value": 0.09, "param": None, "measured": "stream_lag"}]
    pairs = [_pair("a", "b", [{"effect": "throttle_deadband", "params": {"deadband_us": 0.146}}]), _pair("b", "a", []),
             _pair("a", "c", [])]
    measured = {"drive_deadband": [0.1644], "drive_coulomb": [1.29], "stream_lag": [0.086]}
    comp = B.compare(authors, pairs, measured=measured)
    rows = {c["name"]: c for c in comp}
    assert list(rows) == ["dead band", "dead band, measured", "friction", "friction, measured", "lag"]
    assert not rows["dead band"]["within"]                      # selected on 1 of 3 pairs
    assert rows["dead band, measured"]["within"] and rows["dead band, measured"]["param"] is None
    assert rows["dead band, measured"]["value"] == "dead band" and rows["dead band"]["measured"] is None
    # a value counts when one of its rows is within; an effect the issue does not list is not counted
    full, part = B.effects_within(comp)
    assert full == ["dead band", "lag"] and part == []
    v = {f["text"]: f for f in B.verdicts(pairs, comp, [])}
    d = v[">= 3 documented effects within 30 % of the authors' values"]["detail"]
    assert d.startswith("2 with every value within: dead band, lag")
    assert "not counted): friction, measured" in d
    # without the measurement, only the diagnosis's row
    assert [c["name"] for c in B.compare(authors[:1], pairs)] == ["dead band"]


def test_the_authors_file_rejects_an_unknown_key(tmp_path):
    from rover_common.config import ConfigError

    bad = tmp_path / "a.yaml"
    bad.write_text("values:\n  - name: dead band\n    value: 0.16\n    mesured: drive_deadband\n")
    with pytest.raises(ConfigError, match=r"values\[0\] \(dead band\): unknown key 'mesured'"):
        B.load_authors(bad)
    bad.write_text("values:\n  - name: dead band\n")
    with pytest.raises(ConfigError, match="missing key 'value'"):
        B.load_authors(bad)


def test_verdicts_report_median_shrink_and_timing():
    comp = [{"name": n, "param": "x.y", "ours_median": 1.0, "authors": 1.1, "rel_error": 0.09, "within": True}
            for n in ("p", "q")]
    pairs = [_pair("a", "b", [], shrink=70.0, wall=100.0), _pair("b", "a", [], shrink=20.0, wall=130.0),
             _pair("a", "c", [], shrink=55.0, wall=90.0)]
    v = {f["text"]: f for f in B.verdicts(pairs, comp, [{"log": "a", "wall_s": 10.0}])}
    sh = v["held-out shrink >= 50 %"]
    assert sh["holds"] and "median 55 %" in sh["detail"]
    assert not v[">= 3 documented effects within 30 % of the authors' values"]["holds"]
    assert not v["diagnose <= 120 s per log"]["holds"]          # b took 130 s
    assert v["sysid <= 60 s per log"]["holds"]


def test_short_names_of_the_shared_logs():
    assert B.short_name("81_throttle_ramps__car_1_Datarecording_09_09_2024_16_28_34steering_025_ramp.csv") == "throttle"
    assert B.short_name("91_free_driving_16_sept_2024__car_1_Datarecording_09_16_2024_10_12_05.csv") == "free"
    assert B.short_name("steering_identification_25_sept_2024__car_1_Datarecording.csv") == "steering"


def test_two_logs_of_one_kind_are_told_apart_by_their_time(tmp_path):
    for t in ("10_12_05", "10_27_02"):
        (tmp_path / f"91_free_driving_16_sept_2024__car_1_Datarecording_09_16_2024_{t}.csv").write_text("")
    (tmp_path / "steering_identification_25_sept_2024__car_1_Datarecording_09_25_2024_09_53_24.csv").write_text("")
    assert sorted(B.short_name(p) for p in tmp_path.glob("*.csv")) == ["free@10:12:05", "free@10:27:02", "steering"]


def test_pair_lists():
    assert B.pair_list(["a", "b", "c"], "all") == [("a", "b"), ("a", "c"), ("b", "a"), ("b", "c"), ("c", "a"), ("c", "b")]
    assert B.pair_list(["a", "b", "c"], "rotation") == [("a", "b"), ("b", "c"), ("c", "a")]
    assert B.pair_list(["a", "b"], "rotation") == [("a", "b")]


def test_missing_logs_dir_is_one_line_exit_2(tmp_path, capsys):
    from gcs.cli import main

    assert main(["bench", "dart", "--logs", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "DART" in err


@pytest.mark.heavy
@pytest.mark.integration
def test_cli_smoke_on_the_first_seconds_of_two_logs(shared_dir, tmp_path):
    from rover_common.procs import command

    src = sorted((shared_dir / "data" / "real" / "dart").glob("*.csv"))
    if len(src) < 2:
        pytest.skip("the shared DART logs are not there")
    d = tmp_path / "logs"
    d.mkdir()
    for p in (s for s in src if "free_driving" in s.name or s.name.startswith("steering_identification")):
        (d / p.name).symlink_to(p)
    out = tmp_path / "dart.json"
    r = subprocess.run(command("rover-gcs", "bench", "dart", "--logs", str(d), "--pairs", "rotation",
                               "--max-s", "8", "--no-sysid", "--no-within", "--jobs", "1", "--quiet", "--json", str(out)),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1), r.stderr        # 1: a target missed on 8 s of data
    res = json.loads(out.read_text())
    assert len(res["pairs"]) == 1 and not res["sysid"]
    p = res["pairs"][0]
    assert p["before_rmse_xy"] > 0 and p["wall_s"] > 0 and p["cpu_s"] > 0 and p["verdict"]
    assert 0 <= p["outside_ident_window_share"] <= 1 and 0 <= p["outside_ident_error_share"] <= 1
    texts = [f["text"] for f in res["findings"]]
    assert "diagnose <= 120 s per log" in texts
    assert "held-out shrink >= 50 %" in r.stdout and "throttle dead band" in r.stdout
    # the authors' model on the same held-out windows, whole and ablated term by term
    assert [x["log"] for x in res["reference"]] == ["free", "steering"]
    assert all(x["rmse_xy"] > 0 for x in res["reference"])
    assert [a["term"] for a in res["reference_ablations"]] == list(R.ABLATIONS)
    assert all(a["free"] > 0 and a["steering"] > 0 for a in res["reference_ablations"])
    assert "the DART authors' published model" in r.stdout and res["reference_summary"]["detail"]
    # their values held as catalogue entries in our integrator, on the pair's held-out windows
    held = R.catalogue_effects(B.reference_params(B.load_authors()))
    assert res["catalogue_effects"] == [{"effect": e, "param": k, "value": v}
                                        for e, ps in held.items() for k, v in ps.items()]
    row = next(x for x in res["reference_rows"] if x["ident"] == p["ident"])
    assert row["catalogue_rmse_xy"] > 0 and row["catalogue_shrink_pct"] is not None
    assert "with the authors' values held" in r.stdout
    assert all(x["catalogue_rmse_xy"] > 0 for x in res["reference"])     # all their values, nothing fitted
    assert "all their values in our integrator" in r.stdout
    assert "catalogue_median_shrink_pct" in res["reference_summary"]
    # the on-board streams' lag behind the pose, per log and stream, beside the authors' value
    assert {(x["log"], x["stream"]) for x in res["stream_lags"]} == \
        {(log, s) for log in ("free", "steering") for s in ("imu_yaw_rate", "encoder_speed")}
    assert all(x["lag_s"] is None or x["lo_s"] <= x["lag_s"] <= x["hi_s"] for x in res["stream_lags"])
    row = next(c for c in res["authors_vs_ours"] if c["name"] == "IMU and encoder lag behind Vicon")
    assert row["measured"] == "stream_lag" and row["pairs"] == 4
    assert "on-board streams behind the Vicon pose" in r.stdout
    # the Vicon point from the poses: per log and pooled, an estimate or the reason there is none
    geo = res["marker_geometry"]
    assert [g["log"] for g in geo["per_log"]] == ["free", "steering"] and geo["pooled"]["log"] == "free+steering"
    assert all("error" in g or g["ahead_lo_m"] <= g["ahead_m"] <= g["ahead_hi_m"] for g in geo["per_log"] + [geo["pooled"]])
    assert "the Vicon point from the poses" in r.stdout
    # the drive from the poses and commands: per log and pooled, an estimate or the reason there is none
    drv = res["drive_force"]
    assert [g["log"] for g in drv["per_log"]] == ["free", "steering"] and drv["pooled"]["log"] == "free+steering"
    assert all("error" in g or g["deadband_lo"] <= g["deadband"] <= g["deadband_hi"] for g in drv["per_log"] + [drv["pooled"]])
    assert any(c["name"] == "throttle dead band, measured" for c in res["authors_vs_ours"])
    assert "the drive from the poses and commands" in r.stdout
    # the pair's identification log alone gives no drive on 8 s: the reason, not a measured step
    assert p["measured"] is None and p["measured_drive"].startswith("not measured (")


def test_within_summary_is_a_median_line_not_a_target():
    w = [{"ident": "a", "shrink_pct": 70.0, "before_rmse_xy": 0.5, "after_rmse_xy": 0.15,
          "selected": [{"effect": "throttle_deadband"}]},
         {"ident": "b", "shrink_pct": 0.0, "before_rmse_xy": 0.6, "after_rmse_xy": 0.6, "selected": []},
         {"ident": "c", "shrink_pct": 40.0, "before_rmse_xy": 0.03, "after_rmse_xy": 0.02,
          "selected": [{"effect": "tire_saturation"}, {"effect": "marker_offset"}]}]
    s = B.within_summary(w)
    assert s["median_shrink_pct"] == 40.0 and "holds" not in s
    assert "a 70 % (50.0 -> 15.0 cm: throttle_deadband)" in s["detail"]
    assert "b 0 % (60.0 -> 60.0 cm: nothing)" in s["detail"]
    assert "tire_saturation + marker_offset" in s["detail"]
    # the leave-one-out line names both sides
    j = B.within_summary([{**w[0], "ident": "a+b", "validate": "c"}], text=B.JOINT_TEXT)
    assert j["text"] == B.JOINT_TEXT and "a+b -> c 70 %" in j["detail"]


def test_candidate_list_defaults_adds_and_rejects():
    from gcs.diagnose.core import Options

    assert B.candidate_list(None) == tuple(Options().effects)
    assert "motor_force" not in B.candidate_list(None)
    plus = B.candidate_list("+motor_force")
    assert plus[:-1] == tuple(Options().effects) and plus[-1] == "motor_force"
    assert B.candidate_list("latency, throttle_deadband") == ("latency", "throttle_deadband")
    with pytest.raises(ValueError, match="unknown effect 'nope'"):
        B.candidate_list("latency,nope")


def test_sysid_transfer_rows_put_single_and_joint_identifications_side_by_side():
    single = [{"log": "a", "validation": [{"log": "b", "kstep_xy": 0.2}, {"log": "c", "kstep_xy": 0.3}]},
              {"log": "b", "validation": [{"log": "a", "kstep_xy": 0.4}, {"log": "c", "kstep_xy": 0.1}]},
              {"log": "c", "validation": [{"log": "a", "kstep_xy": 0.5}, {"log": "b", "kstep_xy": 0.6}]}]
    joint = [{"log": "b+c", "validation": [{"log": "a", "kstep_xy": 0.35}]},
             {"log": "a+c", "validation": [{"log": "b", "kstep_xy": 0.25}]}]
    rows = {r["validate"]: r for r in B.sysid_transfer(single, joint)}
    assert rows["a"] == {"validate": "a", "from_b": 0.4, "from_c": 0.5, "from_the_others": 0.35}
    assert rows["b"]["from_a"] == 0.2 and rows["b"]["from_the_others"] == 0.25
    assert rows["c"]["from_the_others"] is None and "from_c" not in rows["c"]
