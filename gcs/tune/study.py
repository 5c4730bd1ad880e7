"""Optuna studies: storage, the sampler, and the worker loop that processes and machines share.

Storage is any database URL Optuna's RDB storage takes (``sqlite:///FILE`` by default, or
``postgresql://user@host/db``, ``mysql+pymysql://...``): every worker, on this machine or
another, runs `work` against the same study. Trials are created in the database (their number
is unique there), each running trial writes a heartbeat every `HEARTBEAT_S`, and a trial whose
heartbeat is older than `GRACE_S` (its worker was killed), or that never wrote one and started
more than `NO_BEAT_GRACE_S` ago (its worker was killed between creating it and its first beat), is
failed and re-queued with the parameters it has; so killing a worker loses no trial, and
restarting the command continues the study.
A study ends when `n_trials` trials are complete; workers only start a trial while
complete + running < n_trials, so the count can exceed it only when two workers start their
last trials in the same instant.

Sampler: TPE (multivariate, constant liar). The filters' search boxes mix real and integer
parameters (`i` uses only its integer part, `max_run` is an integer), the objective is noisy in
places (a diverging trial) and several workers sample concurrently; TPE handles all three and
costs microseconds per suggestion, and its constant liar keeps concurrent workers from
proposing the same point. A Gaussian-process sampler would model 2 to 5 dimensions well too,
but assumes a smooth objective over continuous parameters and its fit grows cubically with
the trials shared by many machines.
"""
from __future__ import annotations

import math
import re
import sys
import threading
import time
import warnings
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Callable, Optional

import optuna
from optuna.distributions import FloatDistribution, IntDistribution
from optuna.trial import TrialState

from rover_common.config import ConfigError



def _quiet():
    """Silence Optuna's notes that heartbeats are experimental and meant for `optimize`
    (`work` runs the ask/tell loop itself, with its own heartbeat thread)."""
    cm = warnings.catch_warnings()
    cm.__enter__()
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
    return cm

HEARTBEAT_S = 2
GRACE_S = 8
NO_BEAT_GRACE_S = 30
"""A running trial with no heartbeat at all is stale once it started this long ago (s). Optuna
skips such trials (a worker killed between `ask` and its first beat leaves one that waits for
ever, and a restarted study waits with it); the margin is wide because the start stamp is the
creating worker's clock, not the database's (tests/test_tune.py guards it)."""
N_STARTUP = 10
"""Random trials before TPE models the history (Optuna's default)."""


def redact(url: str) -> str:
    """The URL with its password replaced (for logs and JSON)."""
    return re.sub(r"(://[^:/@]+:)[^@]*@", r"\1***@", url)


class _Storage(optuna.storages.RDBStorage):
    """Optuna's RDB storage whose stale trials include the running ones that never wrote a
    heartbeat and started more than `no_beat_grace_s` ago (`NO_BEAT_GRACE_S`), and whose claim
    of a queued trial is one conditional UPDATE."""

    no_beat_grace_s: float = NO_BEAT_GRACE_S

    def set_trial_state_values(self, trial_id: int, state: TrialState,
                               values=None) -> bool:
        """As Optuna's, except that WAITING -> RUNNING (a worker claiming a queued trial) is
        an atomic compare-and-set. Optuna reads the state and then writes it under a row lock
        that SQLite does not have (optuna/optuna#4621), so two workers popping the queue
        together can both claim one trial and run it twice
        (tests/test_tune_storage.py::test_a_queued_trial_is_claimed_once)."""
        if state != TrialState.RUNNING or values is not None:
            return super().set_trial_state_values(trial_id, state, values)
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        with _create_scoped_session(self.scoped_session) as s:
            m = models.TrialModel
            won = (s.query(m).filter(m.trial_id == trial_id, m.state == TrialState.WAITING)
                   .update({m.state: TrialState.RUNNING}, synchronize_session=False))
            trial = m.find_or_raise_by_id(trial_id, s)
            if not won:
                self.check_trial_is_updatable(trial_id, trial.state)
                return False
            trial.datetime_start = datetime.now()
        return True

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        from optuna.storages._rdb import models

        stale = list(super()._get_stale_trial_ids(study_id))
        running = self.get_all_trials(study_id, deepcopy=False, states=(TrialState.RUNNING,))
        if not running:
            return stale
        ids = [t._trial_id for t in running]
        session = self.scoped_session()
        try:
            beating = {tid for (tid,) in session.query(models.TrialHeartbeatModel.trial_id)
                       .filter(models.TrialHeartbeatModel.trial_id.in_(ids))}
        finally:
            session.close()
        # datetime_start is the creating worker's datetime.now(), as Optuna stamps it
        cut = datetime.now() - timedelta(seconds=self.no_beat_grace_s)
        for t in running:
            if (t._trial_id not in beating and t._trial_id not in stale
                    and t.datetime_start is not None and t.datetime_start < cut):
                stale.append(t._trial_id)
        return stale


def make_storage(url: str) -> optuna.storages.RDBStorage:
    """RDB storage with heartbeats and the retry of stale trials; a SQLite file's folder is
    created and its writers wait for the lock instead of failing."""
    kw: dict[str, Any] = {}
    if url.startswith("sqlite:///"):
        path = Path(url[len("sqlite:///"):])
        if str(path) not in ("", ":memory:"):
            path.parent.mkdir(parents=True, exist_ok=True)
        kw["engine_kwargs"] = {"connect_args": {"timeout": 120}}
    cm = _quiet()
    try:
        for attempt in range(6):
            try:
                return _Storage(
                    url, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S,
                    heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                        max_retry=3), **kw)
            except Exception as e:
                # workers started together on a fresh database race to create its schema; the
                # loser sees a unique-constraint error and succeeds once the schema is there
                last = e
                import sqlalchemy.exc as sx

                if not isinstance(e, (sx.IntegrityError, sx.OperationalError)):
                    break
                time.sleep(0.2 * (attempt + 1))
        raise ConfigError(f"--storage {redact(url)}: {type(last).__name__}: "
                          f"{str(last).splitlines()[0]}") from None
    finally:
        cm.__exit__(None, None, None)


def distributions(space: dict) -> dict:
    """Optuna distributions of a filter's declared search space (`filters.registry`)."""
    out = {}
    for k, r in space.items():
        if r.integer:
            out[k] = IntDistribution(int(r.lo), int(r.hi), log=r.log)
        else:
            out[k] = FloatDistribution(float(r.lo), float(r.hi), log=r.log)
    return out


def make_sampler(seed: Optional[int]) -> optuna.samplers.BaseSampler:
    return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True,
                                      n_startup_trials=N_STARTUP)


def open_study(storage, name: str, key: dict, sampler_seed: Optional[int] = None
               ) -> tuple[optuna.Study, bool]:
    """Create or load study `name`; returns (study, created here). A study made for another
    objective is an error. Creation is atomic in the database (unique study name), so of
    several workers started together exactly one is the creator."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = make_sampler(sampler_seed)
    try:
        study = optuna.create_study(storage=storage, study_name=name, direction="minimize",
                                    sampler=sampler)
        created = True
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(storage=storage, study_name=name, sampler=sampler)
        created = False
    have = study.user_attrs.get("objective")
    if have is None:
        study.set_user_attr("objective", key)
    elif have != key:
        raise ConfigError(f"study {name!r} in this storage tunes {have}, not {key}; "
                          "choose another --study name")
    return study, created


def counts(study: optuna.Study) -> dict[str, int]:
    c = {s.name: 0 for s in TrialState}
    for t in study.get_trials(deepcopy=False):
        c[t.state.name] += 1
    return c


class _Heartbeat:
    """Writes the running trial's heartbeat every HEARTBEAT_S on a thread."""

    def __init__(self, storage, trial_id: int) -> None:
        self.storage, self.trial_id = storage, trial_id
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while True:
            try:
                self.storage.record_heartbeat(self.trial_id)
            except Exception:  # a busy database: the next beat retries
                pass
            if self.stop.wait(HEARTBEAT_S):
                return

    def __enter__(self):
        self.storage.record_heartbeat(self.trial_id)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def work(study: optuna.Study, score: Callable[[dict], float], space: dict, n_trials: int,
         on_trial: Optional[Callable[[optuna.Study, Any, float, float], None]] = None,
         poll_s: float = 0.5, max_wait_s: float = 3600.0) -> list[int]:
    """Run trials until the study has `n_trials` complete; returns the numbers this worker ran.

    While the remaining trials are running elsewhere it waits: they complete, or their worker
    died and they go stale, are re-queued (WAITING) and one of the workers runs them.
    """
    dists = distributions(space)
    cm = _quiet()
    try:
        return _work(study, score, dists, n_trials, on_trial, poll_s, max_wait_s)
    finally:
        cm.__exit__(None, None, None)


def _work(study, score, dists, n_trials, on_trial, poll_s, max_wait_s) -> list[int]:
    done: list[int] = []
    storage = study._storage
    waited_since = None
    while True:
        optuna.storages.fail_stale_trials(study)
        c = counts(study)
        if c["COMPLETE"] >= n_trials:
            return done
        if c["COMPLETE"] + c["RUNNING"] >= n_trials and c["WAITING"] == 0:
            waited_since = waited_since or time.monotonic()
            if time.monotonic() - waited_since > max_wait_s:
                return done
            time.sleep(poll_s)
            continue
        waited_since = None
        trial = study.ask(dists)
        t0 = time.perf_counter()
        with _Heartbeat(storage, trial._trial_id):
            try:
                value = float(score(dict(trial.params)))
            except BaseException:
                study.tell(trial, state=TrialState.FAIL)
                raise
        study.tell(trial, value)
        done.append(trial.number)
        if on_trial is not None:
            on_trial(study, trial, value, time.perf_counter() - t0)


def progress_printer(n_trials: int, label: str, stream=None) -> Callable:
    """One line per trial this worker finishes: trial k/N, value, best so far, ETA."""
    stream = stream or sys.stdout
    durs: list[float] = []

    def show(study: optuna.Study, trial, value: float, dt: float) -> None:
        durs.append(dt)
        c = counts(study)
        k = c["COMPLETE"]
        best = study.best_value
        per = sum(durs[-10:]) / len(durs[-10:])
        workers = max(1, c["RUNNING"] + 1)
        eta = max(0, n_trials - k) * per / workers
        print(f"[{label}] trial {k}/{n_trials} (#{trial.number}) rmse {value:.5f}  "
              f"best {best:.5f}  {dt:.2f} s/trial  ETA {int(eta // 60)}:{int(eta % 60):02d}",
              file=stream, flush=True)

    return show


def trial_rows(study: optuna.Study) -> list[dict]:
    """Complete trials as plain rows (number, value, params, seconds)."""
    rows = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        dur = (t.datetime_complete - t.datetime_start).total_seconds() \
            if t.datetime_complete and t.datetime_start else math.nan
        rows.append({"number": t.number, "value": t.value, "params": dict(t.params),
                     "seconds": dur, "baseline": bool(t.user_attrs.get("baseline", False)),
                     "retry_of": t.system_attrs.get("failed_trial")})
    return rows
