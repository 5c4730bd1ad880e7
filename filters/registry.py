"""Filter registry: names -> `FilterSpec`, and default parameter sets.

`get(name)` returns the spec (``init``, ``step``); `default_params(name, scenario, disturbance)`
the thesis's tuned parameters for the thesis filters in a chapter-5 cell (Tables 5.3/5.6/5.8),
Table 6.2's for the closed loop when no cell is given, and our single fixed set for `ekf`,
`wolf` and `ekf_aqr`. The scenario fixes the process model, the assumed Q and R.

Every registered step is guarded (`guard_step`): a belief that is not finite after a step (an
absurd but finite observation can overflow a filter's statistics), or a step that raises an
arithmetic error, is re-initialised row by row from the observation (or the last finite state)
with the observation noise R as covariance and fresh statistics; `Info.reinit` marks the rows
(None when nothing was re-initialised), so callers count and report re-initialisations. A filter's output is finite for any finite input.
"""
from __future__ import annotations

import functools
from typing import Any, Mapping

import numpy as np

from . import thesis_params as T
from .algorithms import EKF, EKF_B, EKF_B_ADP, EKF_IW, EKF_IW_ADP, WOLF
from .core import Belief, FilterSpec, Info, spec
from .ours import OURS
from .params import FilterParams, params_from_dict

def _finite_rows(bel: Belief) -> np.ndarray:
    """(B,) True where x and P are finite."""
    b = bel.x.shape[0]
    return np.isfinite(bel.x).all(axis=1) & np.isfinite(bel.P.reshape(b, -1)).all(axis=1)


def _reinit_rows(init, bad: np.ndarray, good: Belief | None, prev: Belief, y, params) -> Belief:
    """`good` with its `bad` rows replaced by a fresh belief at the observation (if finite), else
    the previous state (if finite), else the origin; covariance R, statistics as at init."""
    b = prev.x.shape[0]
    ya = np.broadcast_to(np.asarray(y, dtype=float).reshape(-1, 3), (b, 3))
    px = np.asarray(prev.x, dtype=float)
    x0 = np.where(np.isfinite(ya).all(axis=1, keepdims=True), ya,
                  np.where(np.isfinite(px).all(axis=1, keepdims=True), px, 0.0))
    r = params.r_matrix()
    fresh = init(x0, r if np.isfinite(r).all() else np.eye(3), params)
    if good is None or bad.all():
        return fresh
    out = {}
    for f in Belief._fields:
        g, n = getattr(good, f), getattr(fresh, f)
        if g is None or n is None:
            out[f] = g
            continue
        m = bad.reshape((b,) + (1,) * (np.ndim(g) - 1))
        out[f] = np.where(m, n, g)
    return Belief(**out)


def guard_step(fs: FilterSpec) -> FilterSpec:
    """`fs` with its step re-initialising non-finite rows (see the module docstring)."""
    import dataclasses

    raw_step, init = fs.step, fs.init

    def step(belief, y, u, dt, params):
        try:
            bel, info = raw_step(belief, y, u, dt, params)
        except (ArithmeticError, ValueError):   # ZeroDivisionError, OverflowError, math domain
            b = belief.x.shape[0]
            bad = np.ones(b, bool)
            bel = _reinit_rows(init, bad, None, belief, y, params)
            nan = np.full(b, np.nan)
            return bel, Info(nan, nan, bad)
        # fast path: the sum of finite entries minus itself is 0; inf - inf and NaN are NaN
        tot = float(bel.x.sum()) + float(bel.P.sum())
        if tot - tot == 0.0:
            return bel, info
        ok = _finite_rows(bel)   # a sum can overflow on huge finite entries: check exactly
        if ok.all():
            return bel, info
        bad = ~ok
        bel = _reinit_rows(init, bad, bel, belief, y, params)
        return bel, Info(np.where(bad, np.nan, info.inlier_prob), info.q_norm, bad)

    step.__doc__ = raw_step.__doc__
    return dataclasses.replace(fs, step=step, raw_step=raw_step)


_SPECS = {
    "ekf": spec("ekf", "EKF", EKF, "extended Kalman filter (thesis 2.3.3)"),
    "ekf_iw": spec("ekf_iw", "EKF-IW", EKF_IW, "Alg. 1, Agamennoni et al. 2012 (IW on R)"),
    "ekf_b": spec("ekf_b", "EKF-B", EKF_B, "Alg. 2, Wang et al. 2018 (Beta-Bernoulli outliers)"),
    "ekf_b_adp": spec("ekf_b_adp", "EKF-B-adp", EKF_B_ADP, "Alg. 3, the thesis proposal"),
    "ekf_iw_adp": spec("ekf_iw_adp", "EKF-IW-adp", EKF_IW_ADP, "Alg. 4 (IW on Q and R)"),
    "wolf": spec("wolf", "WoLF", WOLF, "Duran-Martin et al. 2024, IMQ on the S-whitened residual"),
    "ekf_aqr": spec("ekf_aqr", "EKF-AQR (ours)", OURS,
                    "ours: adaptive Q, isolated-outlier rejection, stale-frame recognition"),
}
_SPECS = {k: guard_step(v) for k, v in _SPECS.items()}

THESIS_FILTERS = ("ekf", "ekf_iw", "ekf_b", "ekf_b_adp", "ekf_iw_adp")
NAMES = tuple(_SPECS)
OURS_NAME = "ekf_aqr"

OUR_PARAMS: dict[str, dict[str, Any]] = {
    "ekf": {},
    "wolf": {"imq_c": 3.0},
    "ekf_aqr": {"gate": 16.27, "max_run": 2, "lam": 0.98, "stale_gap_s": 0.5, "margin": 0.25},
}
"""One fixed parameter set per non-thesis filter, used in every cell."""


def names() -> tuple[str, ...]:
    return NAMES


def get(name: str) -> FilterSpec:
    try:
        return _SPECS[name]
    except KeyError:
        raise KeyError(f"unknown filter '{name}' (available: {', '.join(NAMES)})") from None


@functools.lru_cache(maxsize=4)
def rc_map_params(vehicle: str = "dcsc_rover") -> dict[str, float]:
    """k_v, v0, k_delta, delta0, wheelbase_m of eq. 3.6/3.7 fitted to the vehicle's dynamics."""
    from rover_model.rc_maps import fit_rc_maps
    from rover_model.vehicle import load_vehicle

    m = fit_rc_maps(load_vehicle(vehicle))
    veh = load_vehicle(vehicle)
    return {"k_v": m.k_v, "v0": m.v0, "k_delta": m.k_delta, "delta0": m.delta0,
            "wheelbase_m": m.wheelbase_m, "throttle_trim": veh.throttle_trim,
            "throttle_lin_lo": m.throttle_fit_range[0]}


def scenario_params(scenario: str | None, vehicle: str = "dcsc_rover") -> dict[str, Any]:
    """Model, Q, R of a chapter-5 scenario; None: the closed loop's (Table 6.2, RC inputs)."""
    if scenario is None:
        out: dict[str, Any] = {"model": "rc_kinematic", "Q": 1e-3, "R": T.SCENARIO_R}
    else:
        if scenario not in T.SCENARIOS:
            raise KeyError(f"unknown scenario '{scenario}' (available: {', '.join(T.SCENARIOS)})")
        out = {"model": T.SCENARIO_MODEL[scenario], "Q": T.SCENARIO_Q[scenario],
               "R": T.SCENARIO_R}
    if out["model"] == "rc_kinematic":
        out.update(rc_map_params(vehicle))
    else:
        out["wheelbase_m"] = 0.33
    return out


def default_params(name: str, scenario: str | None = None, disturbance: str | None = None,
                   vehicle: str = "dcsc_rover") -> FilterParams:
    """Parameters of `name` for a chapter-5 cell (thesis tables), or the closed-loop defaults."""
    get(name)
    d = scenario_params(scenario, vehicle)
    if name in OUR_PARAMS:
        d.update(OUR_PARAMS[name])
    elif scenario is not None and disturbance is not None:
        if disturbance not in T.DISTURBANCES:
            raise KeyError(f"unknown disturbance '{disturbance}' "
                           f"(available: {', '.join(T.DISTURBANCES)})")
        d.update(T.TABLES[scenario][disturbance][name])
    else:
        d.update(T.FRAMEWORK[name])
    return params_from_dict(d)


def params_for(name: str, overrides: Mapping[str, Any] | None = None,
               scenario: str | None = None, disturbance: str | None = None) -> FilterParams:
    """`default_params` with a small mapping of overrides (the GCS's YAML `filter:` section)."""
    return params_from_dict(overrides or {}, base=default_params(name, scenario, disturbance))


def load_filter_config(name_or_path: str, vehicle: str = "dcsc_rover"):
    """(name, FilterParams) from `config/filters/<name>.yaml` or a YAML path.

    The file holds ``filter: {name: NAME, params: {...}}``; params not given keep
    `default_params(NAME)`; ``model: rc_kinematic`` without maps takes the vehicle's.
    """
    from rover_common.config import ConfigError, load_yaml, resolve_named

    path = resolve_named("filters", name_or_path)
    data = load_yaml(path)
    if not isinstance(data, Mapping) or not isinstance(data.get("filter"), Mapping):
        raise ConfigError(f"{path}: missing top-level key 'filter'")
    sec = data["filter"]
    unknown = set(sec) - {"name", "params"}
    if unknown:
        raise ConfigError(f"{path}: unknown key 'filter.{sorted(unknown)[0]}'")
    name = sec.get("name")
    if name not in _SPECS:
        raise ConfigError(f"{path}: key 'filter.name': unknown filter {name!r} "
                          f"(available: {', '.join(NAMES)})")
    over = dict(sec.get("params") or {})
    base = default_params(name, vehicle=vehicle)
    if over.get("model", base.model) == "rc_kinematic":
        for k, v in rc_map_params(vehicle).items():
            over.setdefault(k, v)
    try:
        return name, params_from_dict(over, base=base)
    except ConfigError as e:
        raise ConfigError(f"{path}: filter.params: {e}") from None
