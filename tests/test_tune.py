"""`gcs.tune`: the declared search spaces, the score without truth, the tuned filter config, the
generated results table. Tiny studies (a few trials on a few short benchmark trials)."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from scipy.stats import spearmanr

from filters import registry
from filters import thesis_params as T
from gcs.cli import main
from rover_common.config import ConfigError

TINY = ["--bench-trials", "3", "--steps", "60", "--plots", ""]


def test_search_spaces_hold_the_thesis_tables():
    """Every tuned value of Tables 5.3/5.6/5.8/6.2 lies in its filter's declared box, so the
    thesis's point is a trial the optimiser can evaluate (the warm start)."""
    for scen in T.TABLES.values():
        for cell in scen.values():
            for name, vals in cell.items():
                space = registry.search_space(name)
                assert set(vals) == set(space), name
                for k, v in vals.items():
                    assert space[k].contains(v), (name, k, v)
    for name, vals in registry.OUR_PARAMS.items():
        for k, r in registry.search_space(name).items():
            assert r.contains(vals[k]), (name, k)
    for name in registry.names():  # every declared key is a FilterParams field
        for k in registry.search_space(name):
            assert hasattr(registry.default_params(name), k)
    assert registry.search_space("ekf") == {}


def _ranks(kind, scen, dist, name, n_sets=6, trials=4, steps=200):
    from gcs import datasets as D
    from gcs.bench.observers import run_filter, xy_errors
    from gcs.tune.likelihood import predictive_loglik

    ds = D.make_dataset(kind, dist, trials, steps, 0)
    rng = np.random.default_rng(7)
    rmse, ll = [], []
    for _ in range(n_sets):
        v = {k: float(rng.uniform(r.lo, r.hi)) for k, r in registry.search_space(name).items()}
        p = registry.params_for(name, v, scen, dist)
        est, _ = run_filter(name, p, ds)
        rmse.append(float(np.mean(xy_errors(est, ds.truth)[0])))
        ll.append(float(np.mean(predictive_loglik(name, p, ds.x0, ds.y, ds.u, ds.dt_s))))
    return rmse, ll


@pytest.mark.parametrize("kind,scen,dist,name", [
    ("kinematic", "kinematic", "gaussian", "ekf_b_adp"),
    ("identified", "identified_small_q", "gaussian", "ekf_iw"),
    ("identified", "identified_small_q", "outliers", "ekf_iw"),
])
def test_predictive_loglik_ranks_like_truth_rmse(kind, scen, dist, name):
    """On synthetic logs (truth known), parameter sets with a higher censored predictive
    log-likelihood of the measurements have a lower truth RMSE: the no-truth score orders
    parameter sets the way the truth does."""
    rmse, ll = _ranks(kind, scen, dist, name)
    assert max(rmse) / min(rmse) > 1.02, "parameter sets too alike to rank"
    rho = spearmanr(rmse, ll)[0]
    assert rho <= -0.7, (rho, rmse, ll)


def test_tune_cell_writes_a_config_bench_loads(tmp_path, capsys):
    """A tiny study: the JSON has best/baseline RMSE and parameters; the thesis's point is the
    warm-start trial so best <= baseline; `--out` is a config/filters file that
    `load_filter_config` and `bench observers --filter-config` load, and the bench then
    reproduces the best RMSE on the same trials."""
    db = tmp_path / "t.db"
    out = tmp_path / "tuned.yaml"
    js = tmp_path / "r.json"
    rc = main(["tune", "ekf_b_adp", "--cell", "kinematic/outliers", "--trials", "5",
               "--storage", f"sqlite:///{db}", "--sampler-seed", "0", "--out", str(out),
               "--json", str(js), *TINY])
    assert rc == 0
    r = json.loads(js.read_text())
    assert r["n_trials_complete"] == 5 and r["bench_trials"] == 3 and r["steps"] == 60
    assert r["best_rmse_xy"] <= r["baseline_rmse_xy"]
    assert r["baseline_params"] == T.TABLES["kinematic"]["outliers"]["ekf_b_adp"]
    assert set(r["best_params"]) == {"alpha0", "beta0", "i", "nu0"}
    assert "ETA" in capsys.readouterr().out
    name, p = registry.load_filter_config(str(out))
    assert name == "ekf_b_adp" and p.alpha0 == pytest.approx(r["best_params"]["alpha0"])
    bj = tmp_path / "b.json"
    assert main(["bench", "observers", "--trials", "3", "--steps", "60", "--filters",
                 "ekf_b_adp", "--scenarios", "kinematic", "--plots", "", "--jobs", "1",
                 "--filter-config", str(out), "--json", str(bj)]) == 0
    b = json.loads(bj.read_text())
    got = b["scenarios"]["kinematic"]["outliers"]["ekf_b_adp"]["rmse_xy_mean"]
    assert got == pytest.approx(r["best_rmse_xy"], rel=1e-9)


def test_tune_on_a_pose_log(tmp_path):
    """No truth: a pose log (written from a synthetic identified trial) is tuned by the
    predictive log-likelihood; the JSON reports it against the closed-loop defaults."""
    from gcs import datasets as D
    from rover_common.pose_log import write_pose_log

    ds = D.make_dataset("identified", "outliers", 1, 150, 3)
    log = tmp_path / "pose.csv"
    t = np.concatenate([[0.0], ds.t])
    pose = np.concatenate([ds.x0[:1], ds.y[0]])
    u = np.concatenate([ds.u[0, :1], ds.u[0]])
    write_pose_log(log, t, pose, u)
    js = tmp_path / "r.json"
    assert main(["tune", "ekf_iw", "--log", str(log), "--trials", "4", "--storage",
                 f"sqlite:///{tmp_path / 't.db'}", "--json", str(js), "--plots", "",
                 "--quiet"]) == 0
    r = json.loads(js.read_text())
    assert r["kind"] == "logs" and r["n_trials_complete"] == 4
    assert r["best_neg_loglik"] <= r["baseline_neg_loglik"]


def test_plots_and_report(tmp_path):
    """History and importance PNGs; the markdown table generated from the JSON results keeps
    the hand-written text around its markers."""
    jd = tmp_path / "json"
    assert main(["tune", "ekf_iw_adp", "--cell", "identified_large_q/packet_loss", "--trials",
                 "6", "--storage", f"sqlite:///{tmp_path / 't.db'}", "--json-dir", str(jd),
                 "--bench-trials", "2", "--steps", "40", "--plots", str(tmp_path / "p"),
                 "--quiet", "--sampler-seed", "1"]) == 0
    pngs = sorted(p.name for p in (tmp_path / "p").glob("*.png"))
    assert any(n.endswith("_history.png") for n in pngs)
    assert any(n.endswith("_importance.png") for n in pngs)
    md = tmp_path / "T.md"
    md.write_text("# Tuning\n\nmethod text\n")
    assert main(["tune", "--report-from", str(jd), "--report-md", str(md)]) == 0
    assert main(["tune", "--report-from", str(jd), "--report-md", str(md)]) == 0
    text = md.read_text()
    assert text.startswith("# Tuning\n\nmethod text\n")
    assert text.count("BEGIN GENERATED") == 1
    assert "| ekf_iw_adp |" in text and "identified_large_q/packet_loss" in text


@pytest.mark.parametrize("argv,needle", [
    (["tune", "ekf", "--cell", "kinematic/gaussian"], "no hyperparameters"),
    (["tune", "ekf_b", "--cell", "kinematic/rain"], "SCENARIO/DISTURBANCE"),
    (["tune", "nope", "--cell", "kinematic/gaussian"], "unknown filter"),
    (["tune", "ekf_b", "--cell", "kinematic/gaussian", "--trials", "0"], "--trials"),
    (["tune", "ekf_b"], "--cell"),
    (["tune", "ekf_b", "--path", "sine"], "tunes a controller"),
    (["tune", "stanley", "--path", "sine", "--disturbance", "outliers"], "needs --observer"),
    (["tune", "stanley", "--path", "sine", "--duration-s", "nan"], "--duration-s"),
])
def test_bad_arguments_are_one_line_errors(argv, needle, capsys):
    try:
        rc = main(argv + ["--plots", ""])
    except SystemExit as e:  # argparse's own checks
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_a_study_of_another_objective_is_refused(tmp_path):
    from gcs.tune import study as S

    st = S.make_storage(f"sqlite:///{tmp_path / 't.db'}")
    S.open_study(st, "x", {"a": 1})
    with pytest.raises(ConfigError, match="choose another --study"):
        S.open_study(st, "x", {"a": 2})


def test_tune_a_controller_on_a_path(tmp_path):
    """Stanley on a short path with ground-truth feedback (Table 6.1's setting): the result
    beats or equals Table 6.2's gain, and `--out` is a controller config `run` loads."""
    from gcs.controllers import load_controller

    out = tmp_path / "stanley.yaml"
    js = tmp_path / "r.json"
    assert main(["tune", "stanley", "--path", "sine:amplitude=0.5,wavelength=4,length=4",
                 "--trials", "3", "--storage", f"sqlite:///{tmp_path / 't.db'}", "--out",
                 str(out), "--json", str(js), "--plots", "", "--quiet",
                 "--sampler-seed", "0"]) == 0
    r = json.loads(js.read_text())
    assert r["kind"] == "path" and r["baseline_params"] == {"gain": 1.0, "softening_mps": 0.1}
    assert r["best_rmse_lateral"] <= r["baseline_rmse_lateral"]
    spec, prm = load_controller(str(out))
    assert prm.gain == pytest.approx(r["best_params"]["gain"])


def test_run_loads_a_tuned_filter_config(tmp_path):
    """`rover-gcs run --filter FILE.yaml` (and `demo`, which passes --filter on to run) takes
    the filter's name and the tuned parameters from the config file."""
    import argparse

    from gcs.live import run_cmd
    from gcs.live.loop import _FilterRunner

    cfg_file = tmp_path / "tuned.yaml"
    cfg_file.write_text("filter:\n  name: ekf_iw_adp\n  params:\n    nuQ0: 42.5\n    i: 3.0\n")
    p = argparse.ArgumentParser()
    run_cmd.add_arguments(p)
    cfg, _ = run_cmd.build_config(p.parse_args(["--filter", str(cfg_file)]))
    assert cfg.filter == "ekf_iw_adp"
    fr = _FilterRunner(cfg.filter, cfg.filter_params, cfg.vehicle_profile, 0.1)
    assert fr.params.nuQ0 == 42.5 and fr.params.i == 3.0
    assert fr.params.model == "rc_kinematic"  # the closed loop's process model stays


def test_a_trial_killed_before_its_first_heartbeat_is_failed_and_requeued(tmp_path):
    # a worker killed between `ask` and its first beat leaves a running trial with no heartbeat;
    # Optuna never counts it stale, so a restarted study would wait for it for ever
    import optuna
    from optuna.trial import TrialState

    from gcs.tune import study as S

    storage = S.make_storage(f"sqlite:///{tmp_path / 's.db'}")
    storage.no_beat_grace_s = 0.2
    st, _ = S.open_study(storage, "zombie", {"objective": "test"})
    quiet = S._quiet()    # Optuna's notes that heartbeats are experimental, as `work` has them
    try:
        orphan = st.ask({"x": optuna.distributions.FloatDistribution(0.0, 1.0)})
        alive = st.ask({"x": optuna.distributions.FloatDistribution(0.0, 1.0)})
        storage.record_heartbeat(alive._trial_id)
        deadline = time.monotonic() + 20
        while storage.get_trial(orphan._trial_id).state == TrialState.RUNNING:
            assert time.monotonic() < deadline, "the trial without a heartbeat never went stale"
            optuna.storages.fail_stale_trials(st)
            storage.record_heartbeat(alive._trial_id)
            time.sleep(0.05)
    finally:
        quiet.__exit__(None, None, None)
    assert storage.get_trial(orphan._trial_id).state == TrialState.FAIL
    assert storage.get_trial(alive._trial_id).state == TrialState.RUNNING
    waiting = st.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    assert len(waiting) == 1 and waiting[0].params == orphan.params
