"""Shared, resumable studies with real processes: a SIGKILLed `rover-gcs tune` resumes its
SQLite study and re-runs the trial it was killed in; two `rover-gcs tune` processes (one of them
with `--jobs 2`) on one SQLite study lose no trial and run none twice; workers popping one
queue together claim each queued trial once."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.heavy]

CELL = ["--cell", "identified_small_q/outliers", "--bench-trials", "20", "--steps", "300",
        "--plots", "", "--holdout-seed", "-1"]


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", "tune", *args]


def _study(url: str, name: str):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.load_study(study_name=name, storage=url)


def _states(url: str, name: str) -> dict:
    from optuna.trial import TrialState

    try:
        trials = _study(url, name).get_trials(deepcopy=False)
    except Exception:  # not created yet
        return {}
    out: dict = {}
    for t in trials:
        out.setdefault(t.state, []).append(t)
    return {TrialState(k).name: v for k, v in out.items()}


def _wait(proc, deadline_s: float) -> int:
    try:
        return proc.wait(timeout=deadline_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def test_sigkill_then_restart_resumes_the_study(tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    name = "resume"
    argv = _cmd("ekf_iw_adp", *CELL, "--trials", "8", "--storage", url, "--study", name,
                "--sampler-seed", "3", "--quiet")
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 240
        while True:  # kill inside a trial, after some are done
            s = _states(url, name)
            if len(s.get("COMPLETE", [])) >= 2 and s.get("RUNNING"):
                break
            assert p.poll() is None, p.stdout.read().decode()
            assert time.monotonic() < deadline, "the study never got going"
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    killed = _states(url, name)
    n_before = len(killed.get("COMPLETE", []))
    zombies = [t.number for t in killed.get("RUNNING", [])]
    assert n_before < 8
    js = tmp_path / "r.json"
    p2 = subprocess.Popen(argv + ["--json", str(js)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
    assert _wait(p2, 300) == 0, p2.stdout.read().decode()
    r = json.loads(js.read_text())
    s = _states(url, name)
    done = s["COMPLETE"]
    assert len(done) == 8 and r["n_trials_complete"] == 8
    assert sorted(r["trials_run_here"]) == sorted(t.number for t in done
                                                  if t.number not in
                                                  [x.number for x in killed.get("COMPLETE", [])])
    # the trial the kill interrupted is failed and re-run with the parameters it had, not lost
    # (a kill inside `ask` leaves some unsampled: the retry samples those)
    failed = [t.number for t in s.get("FAIL", [])]
    assert failed == zombies
    for z in zombies:
        zt = next(t for t in s["FAIL"] if t.number == z)
        retry = [t for t in done if t.system_attrs.get("failed_trial") == z]
        assert len(retry) == 1 and zt.params.items() <= retry[0].params.items()
    assert not s.get("RUNNING") and not s.get("WAITING")


def test_two_processes_share_one_study(tmp_path):
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    name = "shared"
    n = 14
    procs, outs = [], []
    for i, jobs in enumerate(("2", "1")):
        js = tmp_path / f"w{i}.json"
        outs.append(js)
        procs.append(subprocess.Popen(
            _cmd("ekf_iw", *CELL, "--trials", str(n), "--storage", url, "--study", name,
                 "--jobs", jobs, "--sampler-seed", str(10 * i), "--quiet", "--json", str(js)),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    try:
        for p in procs:
            assert _wait(p, 300) == 0, p.stdout.read().decode()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    r0, r1 = (json.loads(o.read_text()) for o in outs)
    s = _states(url, name)
    done = s["COMPLETE"]
    numbers = sorted(t.number for t in done)
    # every trial ran in exactly one process, and all of them are in the study
    assert not set(r0["trials_run_here"]) & set(r1["trials_run_here"])
    assert sorted(r0["trials_run_here"] + r1["trials_run_here"]) == numbers
    assert r0["trials_run_here"] and r1["trials_run_here"], "one process did all the work"
    assert n <= len(done) <= n + 2          # only simultaneous last starts overshoot
    assert not s.get("FAIL") and not s.get("RUNNING") and not s.get("WAITING")
    # no parameter set evaluated twice, and one warm-start (thesis) trial
    assert len({tuple(sorted(t.params.items())) for t in done}) == len(done)
    assert sum(bool(t.user_attrs.get("baseline")) for t in done) == 1
    assert r0["best_rmse_xy"] == r1["best_rmse_xy"] == min(t.value for t in done)


def _claim_queued(url: str, ready, go, out) -> None:
    """Worker of the test below: pop the study's queue until it is empty."""
    import optuna

    from gcs.tune import study as S

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = optuna.load_study(storage=S.make_storage(url), study_name="queue")
    ready.put(os.getpid())
    go.wait()
    got = []
    while (tid := st._pop_waiting_trial_id()) is not None:
        got.append(tid)
    out.put(got)


def test_a_queued_trial_is_claimed_once(tmp_path):
    # Optuna claims a queued trial by reading its state and then writing it; SQLite has no row
    # lock, so workers popping the queue together can each claim the same trial (with Optuna's
    # own claim this test fails). How the trials split between the workers is the scheduler's:
    # one of them may claim none.
    import multiprocessing as mp

    import optuna

    from gcs.tune import study as S

    url = f"sqlite:///{tmp_path / 'q.db'}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = optuna.create_study(storage=S.make_storage(url), study_name="queue")
    for i in range(60):
        st.enqueue_trial({"x": float(i)})
    ctx = mp.get_context("spawn")
    ready, go, out = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_claim_queued, args=(url, ready, go, out)) for _ in range(3)]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready.get(timeout=120)
        go.set()
        claims = [out.get(timeout=120) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    every = sorted(sum(claims, []))
    assert every == sorted(t._trial_id for t in st.get_trials(deepcopy=False))
