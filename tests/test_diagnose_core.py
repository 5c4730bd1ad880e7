"""Diagnosis end to end on withheld-effect logs (few candidates, short logs) and the CLI."""
import json

import numpy as np
import pytest

from gcs.cli import main as gcs_main
from gcs.diagnose import core, synth
from gcs.diagnose.core import Score, bootstrap_shrink
from gcs.diagnose.data import prepare, prepare_log
from rover_common.pose_log import read_pose_log, write_pose_log
from rover_model.effects import NO_EFFECTS
from rover_model.vehicle import load_vehicle

P = load_vehicle()
KEYS = {"baseline", "where", "candidates", "selected", "final", "elapsed_s"}


def _log(effects, seed, duration=50.0, spread=0.1):
    rng = np.random.default_rng(seed)
    return synth.generate(P, effects, duration, rng, nominal_spread=spread)


def _diagnose(effects, seed, candidates, duration=50.0):
    """(result, prepared log) of the diagnosis of a `duration` (s) synthetic log with `effects`,
    testing the `candidates`."""
    s = _log(effects, seed, duration)
    g = prepare(s.t, s.pose, s.u, "pwm")
    return core.diagnose(g, P, opts=core.Options(effects=candidates)), g


def test_bootstrap_p_value_separates_real_from_null_improvement():
    rng = np.random.default_rng(0)
    base = rng.gamma(2.0, 1.0, size=200)
    z = np.zeros(200)
    ref = Score(base, z, np.ones(200), np.zeros((200, 1, 3)))
    better = Score(base * 0.5, z, np.ones(200), np.zeros((200, 1, 3)))
    noise = Score(base * rng.uniform(0.8, 1.2, size=200), z, np.ones(200), np.zeros((200, 1, 3)))
    p_good, lo, hi = bootstrap_shrink(ref, better, 5, rng)
    assert p_good == 0.0 and lo > 20
    p_null, _, _ = bootstrap_shrink(ref, noise, 5, rng)
    assert p_null > 0.01


@pytest.mark.heavy
@pytest.mark.integration
def test_selects_the_withheld_steering_offset_and_recovers_it():
    res, _ = _diagnose(NO_EFFECTS.replace(offset_rad=0.05), 11, ("latency", "steering_offset", "battery_sag"))
    assert KEYS <= set(res)
    assert [x["effect"] for x in res["selected"]] == ["steering_offset"]
    assert res["selected"][0]["params"]["offset_rad"] == pytest.approx(0.05, rel=0.33)
    assert res["final"]["shrink_pct"] >= 50
    assert res["final"]["rmse_xy"] < res["baseline"]["rmse_xy"]
    for c in res["candidates"]:
        assert {"effect", "params", "rmse_xy", "rmse_yaw", "shrink_pct", "significant"} <= set(c)
    assert res["where"]["by_regime"] and res["where"]["by_time"]
    assert set(res["where"]["by_channel"]) >= {"longitudinal_m", "lateral_m", "heading_rad"}


@pytest.mark.heavy
@pytest.mark.integration
def test_selects_a_withheld_rolling_friction_and_recovers_it():
    res, _ = _diagnose(NO_EFFECTS.replace(force_n=2.0), 21, ("latency", "rolling_friction", "throttle_deadband"))
    assert [x["effect"] for x in res["selected"]] == ["rolling_friction"]
    assert res["selected"][0]["params"]["force_n"] == pytest.approx(2.0, rel=0.2)
    assert res["final"]["shrink_pct"] >= 50


@pytest.mark.heavy
@pytest.mark.integration
def test_selects_a_withheld_motor_force_when_asked_and_recovers_it():
    assert "motor_force" not in core.Options().effects   # on request only
    res, _ = _diagnose(NO_EFFECTS.replace(gain_n_per_unit=0.008), 23,
                       ("motor_force", "rolling_friction", "throttle_deadband"))
    assert [x["effect"] for x in res["selected"]] == ["motor_force"]
    assert res["selected"][0]["params"]["gain_n_per_unit"] == pytest.approx(0.008, rel=0.2)
    assert res["final"]["shrink_pct"] >= 50


@pytest.mark.heavy
@pytest.mark.integration
@pytest.mark.parametrize("withheld, truth, rel, seed, duration", [
    ("steering_drag", {"force_n_per_rad": 10.0}, 0.3, 25, 50.0),
    # over this log's 0-0.5 m/s a viscous friction and the nominal quadratic drag trade: the
    # drag fit takes most of it (mu at its bound), so only the selection is asserted (on a 50 s
    # log it is not selected)
    ("viscous_friction", {"coeff_n_s_per_m": 10.0}, None, 26, 75.0),
    ("tire_balance", {"rear_bias": 0.4}, 0.3, 27, 50.0),
])
def test_selects_a_withheld_real_car_entry_when_asked(withheld, truth, rel, seed, duration):
    assert withheld not in core.Options().effects   # on request only
    others = [e for e in ("steering_drag", "viscous_friction", "tire_balance", "rolling_friction") if e != withheld]
    res, _ = _diagnose(NO_EFFECTS.replace(**truth), seed, (withheld, *others), duration)
    assert [x["effect"] for x in res["selected"]] == [withheld]
    for k, v in truth.items():
        assert res["selected"][0]["params"][k] > 0 if rel is None else \
            res["selected"][0]["params"][k] == pytest.approx(v, rel=rel)
    assert res["final"]["shrink_pct"] >= 50


@pytest.mark.heavy
@pytest.mark.integration
@pytest.mark.parametrize("candidates", [("latency",), ("latency", "rolling_friction")])
def test_a_measured_effect_is_kept_when_the_selection_with_it_predicts_better(candidates):
    # the rolling friction "measured" outside the fit at its true value; the shrinks count from
    # the nominal model without it. Where the catalogue can find the friction itself, the
    # selection without the measurement predicts as well, and the measurement is not kept.
    s = _log(NO_EFFECTS.replace(force_n=2.0), 21)
    g = prepare(s.t, s.pose, s.u, "pwm")
    res = core.diagnose(g, P, opts=core.Options(effects=candidates, measured={"rolling_friction": {"force_n": 2.0}},
                                                measured_label="the friction measured"))
    m = res["measured"]
    assert m["held"] and m["p_value"] < core.ALPHA and m["shrink_pct"] >= 50
    assert m["rmse_xy"] < res["baseline"]["rmse_xy"]
    if candidates == ("latency",):
        assert m["kept"]
        assert [c["effect"] for c in res["candidates"]] == ["latency"]
        assert res["selected"][0] == {**res["selected"][0], "effect": "rolling_friction", "params": {"force_n": 2.0},
                                      "measured": True}
        assert res["final"]["params"]["force_n"] == 2.0                     # held, not refitted
        assert res["final"]["shrink_pct"] >= m["shrink_pct"] - 1e-9
        assert any(t.startswith("The friction measured (rolling_friction at force_n=2 N) removes") and
                   t.endswith(": kept.") for t in res["sentences"])
    else:
        assert not m["kept"] and [x["effect"] for x in res["selected"]] == ["rolling_friction"]
        assert not res["selected"][0].get("measured")
        assert res["selected"][0]["params"]["force_n"] == pytest.approx(2.0, rel=0.2)
        assert any(t.endswith(": not kept.") for t in res["sentences"])


@pytest.mark.heavy
@pytest.mark.integration
def test_a_measured_effect_that_does_not_help_is_not_held():
    s = _log(NO_EFFECTS, 12)
    g = prepare(s.t, s.pose, s.u, "pwm")
    res = core.diagnose(g, P, opts=core.Options(effects=("steering_offset",),
                                                measured={"latency": {"delay_s": 0.3}}))
    assert not res["measured"]["held"] and res["selected"] == []
    assert [c["effect"] for c in res["candidates"]] == ["steering_offset"]
    assert res["final"]["rmse_xy"] == res["baseline"]["rmse_xy"]
    assert any("not significant, not held" in t for t in res["sentences"])


@pytest.mark.heavy
@pytest.mark.integration
def test_the_real_car_entries_select_nothing_on_a_clean_log():
    res, _ = _diagnose(NO_EFFECTS, 28, ("steering_drag", "viscous_friction", "tire_balance", "motor_force"))
    assert res["selected"] == []


@pytest.mark.heavy
@pytest.mark.integration
def test_selects_a_withheld_drivetrain_with_its_fall_off_above_the_driven_speeds():
    # 75 s: on a 50 s log the drivetrain is not selected
    res, g = _diagnose(NO_EFFECTS.replace(lag_s=0.15, v_free_mps=0.9), 24, ("drivetrain", "throttle_deadband", "latency"),
                       75.0)
    assert [x["effect"] for x in res["selected"]] == ["drivetrain"]
    found = res["selected"][0]["params"]
    assert found["v_free_mps"] == pytest.approx(0.9, rel=0.3)
    assert found["lag_s"] == pytest.approx(0.15, rel=0.5)
    # the fit's bound: no fall-off below the speeds the data drives at
    w = core.F.make_windows(g, 2.0, 1.0)
    v = core.drive_speed(P, [w])
    assert 0.1 < v < found["v_free_mps"]
    spec = next(x for x in core.effect_specs_for(P, ["lag_s", "inv_vfree"], [w]) if x.name == "inv_vfree")
    assert spec.value(spec.hi) == pytest.approx(1.0 / v)


@pytest.mark.heavy
@pytest.mark.integration
def test_nothing_selected_without_an_effect():
    res, _ = _diagnose(NO_EFFECTS, 12, ("latency", "steering_offset", "marker_offset"))
    assert res["selected"] == []
    assert res["final"]["shrink_pct"] == 0.0


@pytest.mark.heavy
@pytest.mark.integration
def test_cli_json_and_report(tmp_path):
    # the same vehicle in both logs (no nominal spread), as two runs of one rover
    s = _log(NO_EFFECTS.replace(delay_s=0.15), 13, duration=35.0, spread=0.0)
    s2 = _log(NO_EFFECTS.replace(delay_s=0.15), 14, duration=20.0, spread=0.0)
    a = write_pose_log(tmp_path / "a.csv", s.t, s.pose, s.u)
    b = write_pose_log(tmp_path / "b.csv", s2.t, s2.pose, s2.u)
    out = tmp_path / "d.json"
    rc = gcs_main(["diagnose", str(a), "--validate", str(b), "--effects", "latency,steering_offset",
                   "--report", str(tmp_path / "rep"), "--json", str(out), "--quiet", "--jobs", "2"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert KEYS <= set(res)
    assert set(res["baseline"]) >= {"rmse_xy", "rmse_yaw", "horizon_s"}
    assert [x["effect"] for x in res["selected"]][:1] == ["latency"]
    assert (tmp_path / "rep" / "index.html").stat().st_size > 10000
    assert (tmp_path / "rep" / "coverage.png").stat().st_size > 1000
    # the pose point from the poses (synthetic: at the CoG, the profile's l_r ahead of the rear axle)
    g = res["marker_geometry"]
    assert "error" in g or g["ahead_lo_m"] <= P.l_r <= g["ahead_hi_m"], g
    # the CLI's process pool gives the serial result, to the last digit
    ser = core.diagnose(prepare_log(read_pose_log(a)), P, prepare_log(read_pose_log(b)),
                        core.Options(effects=("latency", "steering_offset")))

    def key(r):
        return ([(c["effect"], c["params"], c["rmse_xy"], c["p_value"]) for c in r["candidates"]],
                [(x["effect"], x["params"], x["shrink_pct"]) for x in r["selected"]], r["final"]["rmse_xy"])

    assert key(res) == key(ser)


@pytest.mark.heavy
@pytest.mark.integration
def test_cli_identifies_on_several_runs_together(tmp_path, capsys):
    # two short runs of one rover identified on together find what neither is long enough for
    runs = [_log(NO_EFFECTS.replace(delay_s=0.15), seed, duration=25.0, spread=0.0) for seed in (15, 16)]
    val = _log(NO_EFFECTS.replace(delay_s=0.15), 17, duration=30.0, spread=0.0)
    paths = [str(write_pose_log(tmp_path / f"r{i}.csv", r.t, r.pose, r.u)) for i, r in enumerate(runs)]
    v = write_pose_log(tmp_path / "v.csv", val.t, val.pose, val.u)
    out, eff = tmp_path / "d.json", tmp_path / "e.yaml"
    rc = gcs_main(["diagnose", *paths, "--validate", str(v), "--effects", "latency,steering_offset",
                   "--json", str(out), "--write-effects", str(eff), "--quiet", "--jobs", "1"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert [x["effect"] for x in res["selected"]] == ["latency"]
    assert res["selected"][0]["params"]["delay_s"] == pytest.approx(0.15, rel=0.2)
    assert "r0.csv r1.csv" in eff.read_text()
    # runs with other command units are refused with one line
    norm = tmp_path / "n.csv"
    norm.write_text("t,x,y,yaw,steer_cmd,throttle_cmd\n" + "".join(
        f"{0.01 * i:.2f},{0.001 * i:.4f},0,0,0,0.2\n" for i in range(300)))
    assert gcs_main(["diagnose", paths[0], str(norm), "--quiet"]) == 2
    assert "different command units" in capsys.readouterr().err


def test_cli_rejects_a_bad_jobs_count(tmp_path, capsys):
    for bad in ("0", "two"):
        try:
            rc = gcs_main(["diagnose", str(tmp_path / "x.csv"), "--jobs", bad])
        except SystemExit as e:   # argparse's own exit
            rc = e.code
        assert rc == 2
        assert "--jobs" in capsys.readouterr().err


def test_cli_rejects_a_malformed_log(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    p.write_text("t,x,y,yaw,steer_pwm,throttle_pwm\n0,0,0,0,1500,1500\n0.1,zz,0,0,1500,1500\n")
    assert gcs_main(["diagnose", str(p)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv:3" in err and "column 2" in err



def test_a_steering_lag_the_profile_lacks_is_said_when_no_lag_effect_is_selected():
    def res(tau_s, selected=()):
        return {"baseline": {"rmse_xy": 0.02, "horizon_s": 2.0, "noise_floor_xy": 0.003},
                "where": {"by_channel": {"lateral_share": 0.7, "longitudinal_share": 0.3}, "by_regime": []},
                "candidates": [], "final": {"effects": list(selected), "rmse_xy": 0.01, "shrink_pct": 50.0},
                "selected": [{"effect": e, "params": {}, "shrink_pct": 50.0, "p_value": 0.001} for e in selected],
                "nominal": {"params": {"tau_delta": tau_s}, "profile": {"tau_delta": 0.0013}},
                "data": {"identification": {"dt_s": 0.02}}}

    def said(r):
        return any("steering time constant" in s for s in core.sentences(r))

    assert said(res(0.09))                         # 69x the profile, 4.5 grid steps
    assert not said(res(0.03))                     # 23x the profile but under two grid steps
    assert not said(res(0.0015))
    assert not said(res(0.09, ("latency",)))       # the lag is explained
    assert said(res(0.09, ("steering_offset",)))
    # at a bound of the fit's range the value is the range's: said so, small or large
    for tau_s, side in ((0.0000433, "lower"), (0.039, "upper")):
        r = res(tau_s)
        r["nominal"]["at_bound"] = ["tau_delta"]
        assert any(f"steering time constant is at the {side} bound of its range" in s for s in core.sentences(r))
        assert not any("steers with a lag the profile lacks" in s for s in core.sentences(r))
