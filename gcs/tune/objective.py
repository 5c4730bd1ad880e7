"""What a tuning trial scores: a filter's parameter set on a benchmark cell or on pose logs.

`CellObjective`: mean over the cell's seeded trials of the per-trial X-Y RMSE (eq. 5.1), the
number `rover-gcs bench observers` reports, on the same datasets (`gcs.datasets.make_dataset`
with the bench's trials, steps and seed). A diverged trial has an infinite RMSE; the score
caps the mean at `RMSE_CAP_M` so the sampler still ranks it (worst).

`LogObjective`: recorded pose logs (no truth): minus the censored one-step predictive
log-likelihood per frame (`gcs.tune.likelihood`), with the closed-loop process model (eq. 3.9 on
the logged PWM commands).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

import numpy as np

from filters import registry
from filters import thesis_params as T
from rover_common.config import ConfigError

RMSE_CAP_M = 1e3


def parse_cell(cell: str) -> tuple[str, str]:
    """'SCENARIO/DISTURBANCE' -> (scenario, disturbance); a ConfigError names what is wrong."""
    parts = cell.split("/")
    if len(parts) != 2 or parts[0] not in T.SCENARIOS or parts[1] not in T.DISTURBANCES:
        raise ConfigError(f"--cell {cell!r}: expected SCENARIO/DISTURBANCE with SCENARIO in "
                          f"{{{', '.join(T.SCENARIOS)}}} and DISTURBANCE in "
                          f"{{{', '.join(T.DISTURBANCES)}}}")
    return parts[0], parts[1]


def all_cells() -> list[str]:
    return [f"{s}/{d}" for s in T.SCENARIOS for d in T.DISTURBANCES]


def baseline_values(name: str, scenario: str | None, disturbance: str | None) -> dict[str, Any]:
    """The reference parameters of the searched keys: the thesis's tables for its filters in a
    chapter-5 cell, the closed-loop set (Table 6.2 / ours) otherwise."""
    p = registry.default_params(name, scenario, disturbance)
    return {k: getattr(p, k) for k in registry.search_space(name)}


@dataclass
class CellObjective:
    """Score of a parameter set on one chapter-5 cell (lower is better, metres)."""

    name: str
    scenario: str
    disturbance: str
    trials: int = 100
    steps: int = 1000
    seed: int = 0
    ds: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from gcs import datasets as D
        from gcs.bench.observers import SCENARIO_DATA

        if self.ds is None:
            self.ds = D.make_dataset(SCENARIO_DATA[self.scenario], self.disturbance,
                                     self.trials, self.steps, self.seed)

    @property
    def key(self) -> dict[str, Any]:
        """What fixes the objective; a study is only resumed with the same key."""
        return {"kind": "cell", "filter": self.name, "cell": f"{self.scenario}/{self.disturbance}",
                "trials": self.trials, "steps": self.steps, "seed": self.seed}

    def params(self, values: Mapping[str, Any]):
        return registry.params_for(self.name, dict(values), self.scenario, self.disturbance)

    def rmse_per_trial(self, values: Mapping[str, Any]) -> np.ndarray:
        from gcs.bench.observers import run_filter, xy_errors

        est, _ = run_filter(self.name, self.params(values), self.ds)
        return xy_errors(est, self.ds.truth)[0]

    def score(self, values: Mapping[str, Any]) -> float:
        m = float(np.mean(self.rmse_per_trial(values)))
        return m if math.isfinite(m) and m < RMSE_CAP_M else RMSE_CAP_M


@dataclass
class LogObjective:
    """Minus the mean censored predictive log-likelihood per frame over pose logs (lower is
    better, nats per frame)."""

    name: str
    logs: list[str]
    vehicle: str = "dcsc_rover"
    data: list = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        from rover_common.pose_log import read_pose_log

        if not self.data:
            for path in self.logs:
                lg = read_pose_log(path)
                if lg.units != "pwm":
                    raise ConfigError(f"{path}: tuning needs PWM command columns "
                                      "(steer_pwm, throttle_pwm)")
                pose = lg.pose
                good = np.flatnonzero(np.all(np.isfinite(pose), axis=1))
                if len(good) < 10:
                    raise ConfigError(f"{path}: fewer than 10 valid poses")
                i0 = int(good[0])
                t = lg.t[i0:]
                dt = np.diff(t)
                if np.any(~np.isfinite(dt)) or np.any(dt <= 0):
                    keep = np.concatenate([[True], np.isfinite(dt) & (dt > 0)])
                    t, sel = t[keep], np.arange(i0, len(lg))[keep]
                else:
                    sel = np.arange(i0, len(lg))
                y = pose[sel][1:][None]
                u = lg.u[sel][1:][None]
                self.data.append((pose[i0][None], y, u, np.diff(t)))

    @property
    def key(self) -> dict[str, Any]:
        return {"kind": "logs", "filter": self.name, "logs": [str(p) for p in self.logs],
                "vehicle": self.vehicle}

    def params(self, values: Mapping[str, Any]):
        return registry.params_from_dict(dict(values),
                                         base=registry.default_params(self.name, vehicle=self.vehicle))

    def score(self, values: Mapping[str, Any]) -> float:
        from .likelihood import predictive_loglik

        p = self.params(values)
        lls, ns = [], []
        for x0, y, u, dt in self.data:
            lls.append(float(predictive_loglik(self.name, p, x0, y, u, dt)[0]))
            ns.append(y.shape[1])
        m = float(np.average(lls, weights=ns))
        return -m if math.isfinite(m) else 1e6


UNFINISHED_RMSE_M = 1.0
"""A closed-loop trial that does not reach the path's end within the time limit is charged at
least this lateral RMSE, so a controller cannot score well by stalling or wandering off."""


@dataclass
class PathObjective:
    """Mean lateral RMSE (interpolated path, `gcs.metrics`) of a controller's closed loops on a
    path (lower is better, metres): ground-truth feedback as in Table 6.1 when `observer` is
    None, else the filter in the loop on disturbed mocap as in `rover-gcs bench tracking`'s
    grid (Table 6.2 priors, process noise 1e-5 I, seeded trials)."""

    controller: str
    path: str = "winding"
    observer: Optional[str] = None
    disturbance: Optional[str] = None
    trials: int = 1
    seed: int = 0
    duration_s: float = 100.0
    vehicle: str = "dcsc_rover"
    _setup: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from rover_model.vehicle import load_vehicle

        from gcs.command_map import make_command_map
        from gcs.paths import make_path

        veh = load_vehicle(self.vehicle)
        pth = make_path(self.path)
        obs = dist = None
        if self.observer is not None:
            from mocap_bridge.disturbances import load_disturbance

            from gcs.bench import tracking as TR

            registry.get(self.observer)
            q = TR.SMALL_Q if self.observer in TR.ADAPTIVE else TR.PRIOR_Q
            obs = TR.make_observer(self.observer, q, self.vehicle)
            dist = load_disturbance(self.disturbance or "gaussian")
        dur = self.duration_s if self.observer else max(self.duration_s, 1.5 * pth.length / 0.4)
        self._setup = (veh, pth, make_command_map(veh), obs, dist, dur)

    @property
    def key(self) -> dict[str, Any]:
        return {"kind": "path", "controller": self.controller, "path": self.path,
                "observer": self.observer, "disturbance": self.disturbance,
                "trials": self.trials, "seed": self.seed, "duration_s": self.duration_s}

    def lateral_rmse(self, values: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        from gcs import controllers as ctl
        from gcs.bench import tracking as TR
        from gcs.closed_loop import TrialGroup, run_closed_loop

        veh, pth, cmap, obs, dist, dur = self._setup
        prm = ctl.controller_params(self.controller, veh, dict(values))
        g = TrialGroup(self.controller, self.trials, prm, dist, "tune", observer=obs,
                       seed=(self.seed, 0, 0))
        res = run_closed_loop(pth, [g], veh, cmap=cmap, rng=np.random.default_rng(self.seed),
                              max_duration_s=dur,
                              process_noise_var=None if obs is None else [TR.SIM_PROCESS_NOISE] * 3)
        return np.asarray(res.rmse("lateral_m"), float), np.asarray(res.finished, bool)

    def score(self, values: Mapping[str, Any]) -> float:
        lat, fin = self.lateral_rmse(values)
        lat = np.where(np.isfinite(lat), lat, RMSE_CAP_M)
        lat = np.where(fin, lat, np.maximum(lat, UNFINISHED_RMSE_M))
        return float(min(np.mean(lat), RMSE_CAP_M))


def controller_baseline(controller: str) -> dict[str, Any]:
    """Table 6.2's values (the registry defaults) of the searched keys."""
    from gcs import controllers as ctl

    p = ctl.controller_params(controller)
    return {k: getattr(p, k) for k in ctl.SEARCH_SPACE[controller]}
