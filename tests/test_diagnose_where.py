"""Where the held-out gap lies (regime bins, state correlations), the proxy rule and the
'unexplained' / 'nothing left' sentences: unit tests on constructed scores (sub-second)."""
import numpy as np
import pytest

from gcs.diagnose import core
from gcs.diagnose.core import Score
from gcs.diagnose.report import where_table


def _score(sse, count=None):
    sse = np.asarray(sse, float)
    count = np.ones_like(sse) if count is None else np.asarray(count, float)
    return Score(sse, np.zeros_like(sse), count, np.zeros((sse.size, 1, 3)))


def test_regime_bins_rank_the_variable_the_error_depends_on_and_find_its_bin():
    rng = np.random.default_rng(0)
    n = 400
    speed = rng.uniform(0.0, 3.0, n)
    other = rng.uniform(0.0, 1.0, n)
    sse = 1e-4 * rng.gamma(4.0, 1.0, n) * (1 + 20 * (speed > 2.25))   # the gap lives at high speed
    rows = core.regime_bins({"abs_steer": other, "speed": speed}, sse, np.ones(n), np.full(n, 0.8))
    assert [r["variable"] for r in rows] == ["speed", "abs_steer"]
    sp = rows[0]
    assert len(sp["bins"]) == core.REGIME_BINS
    assert sum(b["share"] for b in sp["bins"]) == pytest.approx(1.0)
    assert sum(b["time_share"] for b in sp["bins"]) == pytest.approx(1.0)
    worst = sp["bins"][sp["worst"]]
    assert worst["lo"] >= 2.2 and worst["share"] > 0.7 and worst["time_share"] == pytest.approx(0.25, abs=0.01)
    assert sp["eta2"] > 0.3 > rows[1]["eta2"]
    assert rows[1]["eta2"] < 5 * rows[1]["eta2_chance"] + 0.02
    assert worst["lateral_share"] == pytest.approx(0.8)


def test_regime_bins_merge_tied_quantiles_and_skip_constant_variables():
    n = 100
    thr_rate = np.r_[np.zeros(70), np.linspace(1, 5, 30)] + 1e-13   # steady throttle most of the time
    rows = core.regime_bins({"throttle_change": thr_rate, "throttle": np.full(n, 0.3)},
                            np.linspace(1e-4, 2e-4, n), np.ones(n), np.zeros(n))
    assert [r["variable"] for r in rows] == ["throttle_change"]
    b = rows[0]["bins"]
    assert b[0]["lo"] == 0.0 and all(x["hi"] > x["lo"] for x in b)
    assert sum(x["windows"] for x in b) == n


def test_state_correlation_names_the_feature_the_residual_follows():
    rng = np.random.default_rng(1)
    n = 2000
    feats = {k: rng.normal(size=n) for k in ("speed", "lat_acc", "steer", "throttle")}
    lat = 0.02 * feats["lat_acc"] + 0.005 * rng.normal(size=n)
    out = core.state_correlation({"lateral": lat, "longitudinal": 0.01 * rng.normal(size=n)}, feats, k_steps=10)
    top = out["state_correlation"][0]
    assert (top["residual"], top["feature"]) == ("lateral", "lat_acc") and top["r"] > 0.9 and top["significant"]
    assert out["state_r2"]["lateral"] > 0.9 and out["state_r2"]["longitudinal"] < 0.05
    assert out["state_band"] == pytest.approx(1.96 / np.sqrt(n / 10))
    assert not any(c["significant"] for c in out["state_correlation"] if c["residual"] == "longitudinal")


def test_a_proxy_is_an_effect_that_removed_little_against_the_gap_the_selection_leaves():
    assert core.is_proxy(removed=0.17, gap_left=0.47)       # a sliver of a 50 cm gap
    assert not core.is_proxy(removed=0.49, gap_left=0.05)   # the cause: little is left
    # two real effects that each remove a part of a large gap are both kept when together they
    # leave less than twice what each removed
    assert not core.is_proxy(removed=0.45, gap_left=0.70) and not core.is_proxy(removed=1.0, gap_left=0.70)
    assert core.is_proxy(removed=0.34, gap_left=0.70)


def _res(gap0, final_rmse, floor, selected=(), refused=()):
    w = {"by_channel": {"lateral_share": 0.2, "longitudinal_share": 0.8, "lateral_m": 0.1,
                        "longitudinal_m": 0.3, "heading_rad": 0.01},
         "by_regime": [],
         "channel_ranking": [{"channel": "longitudinal", "share": 0.8, "rmse_m": 0.3},
                             {"channel": "lateral", "share": 0.2, "rmse_m": 0.1}],
         "by_regime_bins": [{"variable": "speed", "name": "speed", "unit": "m/s", "eta2": 0.6, "eta2_chance": 0.1,
                             "worst": 1, "bins": [{"lo": 0.0, "hi": 1.5, "share": 0.2, "time_share": 0.5,
                                                   "rmse_xy": 0.1, "windows": 10, "ratio": 0.4, "lateral_share": 0.2},
                                                  {"lo": 1.5, "hi": 2.9, "share": 0.8, "time_share": 0.5,
                                                   "rmse_xy": 0.4, "windows": 10, "ratio": 1.6, "lateral_share": 0.2}]}],
         "residual_correlation": {"horizon_s": 0.5, "state_band": 0.1, "cross_correlation": [],
                                  "state_correlation": [{"residual": "longitudinal", "feature": "throttle_rate",
                                                         "r": -0.7, "significant": True}],
                                  "state_r2": {"longitudinal": 0.55}}}
    fin = _score(np.full(20, final_rmse ** 2))
    u = core.unexplained(gap0, fin, floor, w)
    return {"baseline": {"rmse_xy": gap0, "horizon_s": 2.0, "noise_floor_xy": floor, "kstep_floor_xy": floor,
                         "gap_xy": gap0},
            "where": w, "candidates": [], "refused": list(refused), "unexplained": u,
            "final": {"effects": list(selected), "rmse_xy": final_rmse, "gap_xy": u["gap_xy"],
                      "shrink_pct": 100 * (1 - u["gap_xy"] / gap0), "shrink_raw_pct": 0.0},
            "selected": [{"effect": e, "params": {}, "shrink_pct": 10.0, "p_value": 0.001} for e in selected],
            "nominal": {}, "data": {}}


def test_an_unexplained_gap_is_said_with_where_and_the_state_it_follows():
    r = _res(0.60, 0.60, 0.0001, refused=[{"effect": "marker_offset", "with": [], "removed_xy": 0.17,
                                           "params": {"forward_m": 0.07, "left_m": 0.0},
                                           "gap_before_xy": 0.6, "gap_left_xy": 0.60, "p_value": 0.001}])
    assert r["unexplained"]["unexplained"] and not r["unexplained"]["nothing_left"]
    text = " ".join(core.sentences(r))
    assert "Unexplained gap of 60.0 cm" in text and "speed 1.5-2.9 m/s" in text
    assert "80 % of it longitudinal" in text and "throttle rate (r=-0.70)" in text and "55 %" in text
    assert "marker_offset at forward_m=0.07 m, left_m=0 m would remove 17.00 cm" in text and "proxy" in text
    table = where_table(r["where"], "nominal model")
    assert "speed (m/s)" in table and "longitudinal~throttle_rate -0.70" in table


def test_an_effect_the_joint_refit_switched_off_is_said_as_not_selected():
    r = _res(0.58, 0.17, 0.0001, selected=("tire_saturation", "throttle_deadband"),
             refused=[{"effect": "drivetrain", "with": ["tire_saturation", "throttle_deadband"],
                       "removed_xy": 0.16, "params": {"lag_s": 2.6e-12, "v_free_mps": 1.2e4},
                       "gap_before_xy": 0.58, "gap_left_xy": 0.17, "p_value": 0.001, "reason": "off"}])
    text = " ".join(core.sentences(r))
    assert ("drivetrain helped on the way, but the joint refit with tire_saturation + throttle_deadband "
            "switched it off") in text and "proxy" not in text


def test_an_effect_switched_off_is_not_on():
    from rover_model.vehicle import load_vehicle

    base = load_vehicle("dart_jetracer")
    assert not core._on("drivetrain", {"lag_s": 2.6e-12, "inv_vfree": 1.0 / 1.2e4}, base)
    assert core._on("drivetrain", {"lag_s": 0.08, "inv_vfree": 0.0}, base)


def test_nothing_left_at_the_noise_floor_and_a_half_explained_gap_is_not_unexplained():
    r = _res(0.05, 0.0032, 0.003, selected=("latency",))
    assert r["unexplained"]["nothing_left"]
    assert any(s.startswith("Nothing left with latency") for s in core.sentences(r))
    half = _res(0.05, 0.02, 0.0, selected=("latency",))          # 60 % of the gap removed
    assert not half["unexplained"]["unexplained"] and not half["unexplained"]["nothing_left"]
    text = core.sentences(half)
    assert any(s.startswith("Unexplained rest of 2.0 cm after latency (40 %") for s in text)
    assert not any("Unexplained gap" in s or "Nothing left" in s for s in text)
    most = _res(0.05, 0.04, 0.0, selected=("latency",))          # 20 % removed
    assert any(s.startswith("Unexplained gap of 4.0 cm after latency") for s in core.sentences(most))


def test_fixed_effects_convert_between_contract_and_internal_names():
    fx = core.fixed_internal({"latency": {"delay_s": 0.1}, "steering_rate_limit": {"rate_rad_s": 2.0},
                              "marker_offset": {"forward_m": 0.02, "left_m": -0.01}})
    assert fx == {"delay_s": 0.1, "inv_rate": 0.5, "forward_m": 0.02, "left_m": -0.01}
    assert core.fixed_contract(fx) == {"latency": {"delay_s": 0.1}, "steering_rate_limit": {"rate_rad_s": 2.0},
                                       "marker_offset": {"forward_m": 0.02, "left_m": -0.01}}
    # a held magic formula keeps its own shape factors (the diagnosis fits its peaks with its own)
    tyre = {"mu_front": 0.8, "mu_rear": 0.9, "shape_c": 0.84, "curvature_e": -0.2, "shape_c_rear": 0.96}
    fx = core.fixed_internal({"tire_pacejka": tyre})
    assert fx["inv_mu_front"] == pytest.approx(1 / 0.8) and fx["pacejka_shape_c_rear"] == 0.96
    assert core.fixed_contract(fx)["tire_pacejka"] == pytest.approx(tyre)


def test_the_gap_by_regime_plot_is_drawn(tmp_path):
    from gcs.diagnose.report import _regimes

    r = _res(0.60, 0.60, 0.0001)
    _regimes(r, tmp_path / "regimes.png")
    assert (tmp_path / "regimes.png").stat().st_size > 1000


def test_coverage_counts_the_held_out_error_where_the_identification_data_never_went():
    n = 40
    held = {"speed": np.r_[np.full(20, 1.0), np.full(20, 2.8)], "steer": np.full(n, 0.5),
            "throttle": np.full(n, 0.4)}
    ident = {"speed": np.linspace(0.4, 1.2, 30), "steer": np.linspace(0.45, 0.55, 30),
             "throttle": np.linspace(0.3, 0.45, 30)}
    sse = np.r_[np.full(20, 1e-4), np.full(20, 9e-4)]   # the fast windows carry 90 % of the error
    cov = core.coverage(_score(sse), held, ident)
    sp = {r["variable"]: r for r in cov["by_variable"]}
    assert sp["speed"]["window_share"] == pytest.approx(0.5) and sp["speed"]["error_share"] == pytest.approx(0.9)
    assert sp["speed"]["rmse_xy_outside"] == pytest.approx(0.03) and sp["speed"]["rmse_xy_inside"] == pytest.approx(0.01)
    assert sp["steer"]["window_share"] == 0 and sp["throttle"]["window_share"] == 0
    assert cov["any"]["error_share"] == pytest.approx(0.9)
    # a value just past the identification range (within the margin) is covered
    edge = core.coverage(_score(sse), {**held, "speed": np.full(n, 1.2 + 0.05 * 0.8)}, ident)
    assert edge["any"]["window_share"] == 0


def _rest_and_speed(n_each: int):
    """Identification windows at rest with the throttle off and at speed with a high throttle;
    held-out windows that repeat both and add the car at rest with a middling throttle (each
    value within the identification range, the combination never driven)."""
    ident = {"speed": np.r_[np.zeros(n_each), np.linspace(2.0, 2.6, n_each)], "steer": np.zeros(2 * n_each),
             "throttle": np.r_[np.zeros(n_each), np.linspace(0.4, 0.5, n_each)]}
    held = {"speed": np.r_[np.zeros(n_each), np.linspace(2.0, 2.6, n_each), np.zeros(n_each)],
            "steer": np.zeros(3 * n_each),
            "throttle": np.r_[np.zeros(n_each), np.linspace(0.4, 0.5, n_each), np.linspace(0.18, 0.24, n_each)]}
    return held, ident


def test_coverage_finds_in_range_values_never_driven_together():
    held, ident = _rest_and_speed(10)
    sse = np.r_[np.full(20, 1e-4), np.full(10, 1.6e-3)]   # the car at rest, throttle 0.2: 8/9 of the error
    cov = core.coverage(_score(sse), held, ident)
    assert cov["any"]["window_share"] == 0   # each variable within the identification range
    j = cov["joint"]
    assert j["window_share"] == pytest.approx(1 / 3) and j["error_share"] == pytest.approx(16 / 18)
    assert j["combined_only"]["error_share"] == pytest.approx(16 / 18)
    assert j["rmse_xy_outside"] == pytest.approx(0.04) and j["rmse_xy_inside"] == pytest.approx(0.01)
    op = j["operating_points"]
    assert op["speed"] == {"lo": 0.0, "hi": 0.0}
    assert 0.18 <= op["throttle"]["lo"] < op["throttle"]["hi"] <= 0.24
    # windows near identification windows in every variable at once are covered
    near = {k: v[:20] for k, v in held.items()}
    assert core.coverage(_score(sse[:20]), near, ident)["joint"]["window_share"] == 0
    # a variable both data sets hold nearly constant: a small difference is no new regime
    steer = {**held, "steer": np.full(30, 0.01)}
    assert core.coverage(_score(sse), steer, ident)["joint"]["window_share"] == pytest.approx(1 / 3)


def test_the_covered_shrink_counts_only_the_windows_the_identification_data_drove():
    held, ident = _rest_and_speed(10)
    _, _, out = core.outside(held, ident)
    assert out.tolist() == [False] * 20 + [True] * 10
    before = _score(np.r_[np.full(20, 4e-4), np.full(10, 1.6e-3)])
    after = _score(np.r_[np.full(20, 1e-4), np.full(10, 1.6e-3)])   # halved where covered, as before outside
    c = core.covered_shrink(before, after, ~out, 0.0)
    assert c["window_share"] == pytest.approx(2 / 3) and c["shrink_pct"] == pytest.approx(50.0)
    assert c["before_rmse_xy"] == pytest.approx(0.02) and c["after_rmse_xy"] == pytest.approx(0.01)
    assert core.covered_shrink(before, after, np.zeros(30, bool), 0.0)["shrink_pct"] is None


def test_bench_dart_sums_up_the_covered_shrink_apart_from_the_targets():
    from gcs.diagnose.bench_dart import covered_summary

    pairs = [{"ident": "a", "validate": "b", "covered_shrink_pct": 40.0, "outside_ident_window_share": 0.25},
             {"ident": "b", "validate": "a", "covered_shrink_pct": None, "outside_ident_window_share": 1.0},
             {"ident": "a", "validate": "c", "covered_shrink_pct": 60.0, "outside_ident_window_share": 0.5}]
    cs = covered_summary(pairs)
    assert cs["median_shrink_pct"] == pytest.approx(50.0) and "not a target" in cs["text"]
    assert "a->b 40 % on 75 % of its windows" in cs["detail"] and "b->a" not in cs["detail"]
    assert covered_summary(pairs[1:2]) is None


def test_a_gap_in_an_undriven_combination_is_said_so():
    held, ident = _rest_and_speed(10)
    r = _res(0.60, 0.60, 0.0001)
    r["where"]["coverage"] = core.coverage(_score(np.r_[np.full(20, 1e-4), np.full(10, 1.6e-3)]), held, ident)
    r["unexplained"] = core.unexplained(0.60, _score(np.full(30, 0.36)), 0.0001, r["where"])
    assert r["unexplained"]["extrapolated"]
    text = " ".join(core.sentences(r))
    assert "89 % of the squared error lies in the 33 % of the held-out windows outside the identification data" in text
    assert "never together in an identification window (mostly speed 0.00-0.00 m/s" in text
    assert "beyond its range" not in text
    assert "operating point (all at once) 33 % (89 %)" in where_table(r["where"], "nominal model")


def test_an_extrapolated_gap_is_said_so():
    r = _res(0.60, 0.60, 0.0001)
    r["where"]["coverage"] = core.coverage(
        _score(np.r_[np.full(10, 1e-4), np.full(10, 9e-4)]),
        {"speed": np.r_[np.full(10, 1.0), np.full(10, 2.8)], "steer": np.zeros(20), "throttle": np.full(20, 0.4)},
        {"speed": np.linspace(0.4, 1.2, 9), "steer": np.zeros(9), "throttle": np.full(9, 0.4)})
    r["unexplained"] = core.unexplained(0.60, _score(np.full(20, 0.36)), 0.0001, r["where"])
    assert r["unexplained"]["extrapolated"]
    text = " ".join(core.sentences(r))
    assert "90 % of the squared error lies in the 50 % of the held-out windows outside the identification" in text
    assert "speed 0.40-1.20 identified, 1.00-2.80 held out (m/s)" in text and "extrapolates" in text
    assert "do not determine there" in text
    assert "speed 50 % of the windows (90 % of the error)" in where_table(r["where"], "nominal model")
    # inside the identification data's range: no such sentence
    assert not any("extrapolates" in s for s in core.sentences(_res(0.60, 0.60, 0.0001)))


def test_a_selected_marker_offset_is_held_against_the_poses_kinematics():
    from gcs.diagnose.core import marker_sentence

    geo = {"ahead_m": 0.119, "ahead_lo_m": 0.114, "ahead_hi_m": 0.124, "level": 0.95}
    far = [{"effect": "marker_offset", "params": {"forward_m": 0.103, "left_m": -0.005}}]
    near = [{"effect": "marker_offset", "params": {"forward_m": 0.027, "left_m": 0.0}}]
    s = marker_sentence(far, geo, 0.093)
    assert "19.6 cm ahead of the rear axle, but the poses' rear-axle kinematics place it 11.9 cm" in s
    assert "stands in for structure the catalogue lacks" in s
    assert "stands in" not in marker_sentence(near, geo, 0.093)
    assert marker_sentence([{"effect": "steering_offset", "params": {}}], geo, 0.093) is None
    assert marker_sentence(far, {"error": "one circle"}, 0.093) is None


def test_the_steering_at_a_standstill_is_no_regime_of_its_own():
    # 10 s at rest with the wheels turned, then 20 s straight at 1 m/s with them centred
    from gcs.diagnose import fit as F
    from gcs.diagnose.data import prepare
    from rover_model.vehicle import load_vehicle

    base = load_vehicle()
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 30.0, 0.01)
    x = np.where(t < 10.0, 0.0, t - 10.0)
    pose = np.stack([x, np.zeros_like(t), np.zeros_like(t)], axis=1) + rng.normal(0.0, 1e-4, (t.size, 3))
    steer = np.where(t < 10.0, base.steer_trim + 0.8 * (base.steer_max - base.steer_trim), base.steer_trim)
    u = np.stack([steer, np.full_like(t, base.throttle_trim)], axis=1)
    g = prepare(t, pose, u, "pwm")
    w = F.make_windows(g, 2.0, 1.0)
    feat = core.coverage_features([w], base)
    start = g.t[w.starts]
    rest = start + 2.0 < 9.5
    moving = start > 10.5
    assert rest.any() and moving.any()
    assert np.all(feat["speed"][rest] < core.COVERAGE_REST_MPS)
    assert np.all(feat["steer"][rest] == 0.0)           # the turned wheels do not count at rest
    assert np.allclose(feat["steer"][moving], 0.0) and np.allclose(feat["speed"][moving], 1.0, atol=0.05)
    # a window that starts at rest and then drives weighs its steering by the speed
    mixed = (start > 8.2) & (start < 9.8)
    assert mixed.any() and np.all(feat["steer"][mixed] < 0.8 * 0.5)
