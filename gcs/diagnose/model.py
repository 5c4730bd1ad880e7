"""The diagnosis's catalogue view of the one k-step predictor (`gcs.ident.predict`).

`predict_windows` runs many parameter sets (B) over many windows (S) of a prepared log in one
vectorised simulation: the nominal parameters are (B,) arrays, the effect parameters come in
the internal names of `EFFECT_INTERNAL` (inverses where the contract's 'off' value is 0 =
infinity) and map to `gcs.ident.predict.EffectSet`. The names in `STRUCTURAL` (latency, pose
time offset, steering rate limit, tyre saturation, Pacejka peaks, drivetrain fall-off, rolling
friction, motor force, steering drag, viscous friction, axle balance) are scalars of one
predictor call, so parameter sets are grouped by them.

Each window starts from the data-derived body state (`data.GridLog.est`, moved from the
measured point to the CoG for a marker-offset candidate) and the actuator states of the
command history (`gcs.ident.predict.actuator_history`); the wheel history starts at rest
unless the log starts in motion (`_moving_at_start`).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from gcs.ident.predict import (EffectSet, actuator_history, applied_commands, cog_states,
                               predict_windows as predict_shared, window_min_speed)
from rover_model.effects import EFFECT_PARAMS
from rover_model.vehicle import SYSID_PARAMS, VehicleParams

from .data import GridLog

EFFECT_INTERNAL: dict[str, tuple[str, ...]] = {
    "latency": ("delay_s",),
    "steering_rate_limit": ("inv_rate",),
    "steering_nonlinearity": ("inv_dmax",),
    "steering_offset": ("offset_rad",),
    "throttle_deadband": ("deadband",),
    "battery_sag": ("sag_per_s",),
    "tire_saturation": ("inv_fmax",),
    "marker_offset": ("forward_m", "left_m"),
    "steering_asymmetric": ("inv_left", "inv_right", "trim_offset_rad"),
    "tire_pacejka": ("inv_mu_front", "inv_mu_rear"),
    "drivetrain": ("lag_s", "inv_vfree"),
    "pose_time_offset": ("pose_lag_s",),
    "rolling_friction": ("force_n",),
    "motor_force": ("gain_n_per_unit",),
    "steering_drag": ("steer_drag",),
    "viscous_friction": ("viscous",),
    "tire_balance": ("rear_bias",),
}
"""Effect -> its internal parameters (inverses where the contract's 'off' value is 0 = infinity)."""
HELD_INTERNAL: dict[str, dict[str, str]] = {
    "tire_pacejka": {"shape_c": "pacejka_shape_c", "curvature_e": "pacejka_curvature_e",
                     "shape_c_rear": "pacejka_shape_c_rear"},
}
"""Effect -> {contract parameter: internal name} of the parameters the diagnosis never fits but
carries where an effect is held (`Options.fixed`, `diagnose --with-effects`): a held magic
formula keeps its own shape factors (absent: `PACEJKA_SHAPE_C`, curvature 0)."""
STRUCTURAL = ("delay_s", "inv_rate", "inv_fmax", "inv_mu_front", "inv_mu_rear", "inv_vfree",
              "pose_lag_s", "force_n", "gain_n_per_unit", "steer_drag", "viscous", "rear_bias") + \
    tuple(n for names in HELD_INTERNAL.values() for n in names.values())
PACEJKA_SHAPE_C = 1.5
"""The magic formula's shape factor the diagnosis fits the peak coefficients with (curvature
0): one log rarely tells the shape from the peak, and a fixed shape keeps the fit to two
parameters."""


def pacejka_shapes(vals: Mapping[str, float], on: bool) -> dict[str, float]:
    """The contract's `shape_c`, `curvature_e`, `shape_c_rear` of a magic formula that is `on`
    (all 0 when off): the held ones of `vals` (`HELD_INTERNAL` names), else the diagnosis's."""
    if not on:
        return {"shape_c": 0.0, "curvature_e": 0.0, "shape_c_rear": 0.0}
    held = HELD_INTERNAL["tire_pacejka"]
    return {"shape_c": float(vals.get(held["shape_c"], 0.0)) or PACEJKA_SHAPE_C,
            "curvature_e": float(vals.get(held["curvature_e"], 0.0)),
            "shape_c_rear": float(vals.get(held["shape_c_rear"], 0.0))}


def to_contract(effect: str, vals: Mapping[str, float]) -> dict[str, float]:
    """Internal effect parameters -> the contract's (`EFFECT_PARAMS`) names and units: each
    internal name stands for the contract name at its place, an `inv_` one for its inverse
    (0 stays 0: off); the Pacejka shape factors are the held ones of `vals` where given
    (`HELD_INTERNAL`), else the diagnosis's fixed ones."""
    out = {}
    for p_int, p_con in zip(EFFECT_INTERNAL[effect], EFFECT_PARAMS[effect]):
        v = float(vals[p_int])
        out[p_con] = (1.0 / v if v > 1e-9 else 0.0) if p_int.startswith("inv_") else v
    if effect == "tire_pacejka":
        out.update(pacejka_shapes(vals, bool(out["mu_front"] or out["mu_rear"])))
    return out


assert set(EFFECT_INTERNAL) <= set(EFFECT_PARAMS)
# every contract parameter the diagnosis does not fit is carried where its effect is held: one
# left out would be silently replaced by its default in a held effect
assert all(set(EFFECT_PARAMS[e][len(EFFECT_INTERNAL[e]):]) == set(HELD_INTERNAL.get(e, {}))
           for e in EFFECT_INTERNAL), "a contract parameter the diagnosis neither fits nor holds"
DIAGNOSED = tuple(EFFECT_INTERNAL)
"""The catalogue entries the diagnosis fits (every other entry of `EFFECT_PARAMS` it leaves
to the nominal fit and the unexplained gap)."""
ON_REQUEST = ("motor_force", "steering_drag", "viscous_friction", "tire_balance")
"""Entries the diagnosis fits only when named (`rover-gcs diagnose --effects`): `motor_force`
replaces the slip force instead of adding to it, so as a default candidate a weak motor fit
(a proxy for whatever else slows the car) can take the place of a better path; as default
candidates the steering drag, the viscous friction and the axle balance are selected as proxies
on the DART logs (an axle balance of opposite signs on two logs of one car) and take the place
of a better path within the throttle log (`rover-gcs bench dart --effects
+steering_drag,+viscous_friction,+tire_balance`, docs/DIAGNOSIS.md)."""
DEFAULT_CANDIDATES = tuple(e for e in DIAGNOSED if e not in ON_REQUEST)
"""The candidates of a diagnosis that names none."""


def _moving_at_start(g: GridLog, a_max_mps2: float, v_rest_mps: float = 0.05) -> bool:
    """Whether the log starts in motion: its first data-derived speed, which can come a few
    tenths of a second in, could not have been reached from rest at the log start with the
    largest acceleration the drive gives (`a_max_mps2`: C_sigma/m at full slip, or the
    motor force's at full throttle). A rover
    pulling away from rest already does 0.1-0.3 m/s there."""
    fin = np.flatnonzero(np.isfinite(g.est[:, 3]))
    if fin.size == 0:
        return False
    v_f = abs(float(g.est[fin[0], 3]))
    return v_f > v_rest_mps and v_f > a_max_mps2 * (g.t[fin[0]] - g.t[0])


def _inv(x):
    x = np.asarray(x, float)
    return np.where(x > 1e-9, 1.0 / np.maximum(x, 1e-12), 0.0)


def _effect_set(v: Mapping[str, np.ndarray], s_: Mapping[str, float], b: int) -> EffectSet:
    """The predictor's `EffectSet` of one structural group: v maps the non-structural internal
    names -> (B, 1) arrays, s_ the structural names -> scalars."""
    mf, mr = float(_inv(s_["inv_mu_front"])), float(_inv(s_["inv_mu_rear"]))
    zero = np.zeros((b, 1))
    return EffectSet(
        delay_s=s_["delay_s"], pose_lag_s=s_["pose_lag_s"],
        rate_rad_s=float(_inv(s_["inv_rate"])), force_max_n=float(_inv(s_["inv_fmax"])),
        mu_front=mf, mu_rear=mr, **pacejka_shapes(s_, bool(mf or mr)),
        v_free_mps=float(_inv(s_["inv_vfree"])),
        force_n=s_["force_n"], gain_n_per_unit=s_["gain_n_per_unit"],
        force_n_per_rad=s_["steer_drag"], coeff_n_s_per_m=s_["viscous"], rear_bias=s_["rear_bias"],
        delta_max_rad=_inv(v["inv_dmax"]) if "inv_dmax" in v else 0.0,
        offset_rad=v.get("offset_rad", 0.0), deadband_us=v.get("deadband", 0.0),
        rate_per_s=v.get("sag_per_s", 0.0), lag_s=v.get("lag_s", 0.0),
        delta_left_max_rad=_inv(v["inv_left"]) if "inv_left" in v else 0.0,
        delta_right_max_rad=_inv(v["inv_right"]) if "inv_right" in v else 0.0,
        trim_offset_rad=v.get("trim_offset_rad", 0.0),
        forward_m=v.get("forward_m", zero), left_m=v.get("left_m", zero))


def _group_predict(base: VehicleParams, v: dict, g: GridLog, starts: np.ndarray, k_steps: int,
                   s_: Mapping[str, float], x0=None) -> np.ndarray:
    """One structural group: v maps names -> (B, 1) arrays, s_ the group's structural values.
    Returns (B, S, K+1, 3)."""
    nom = {k: v[k] for k in SYSID_PARAMS if k in v}
    params = dataclasses.replace(base, **nom) if nom else base
    b = next(iter(v.values())).shape[0] if v else 1
    eff = _effect_set(v, s_, b)
    ua, rest = applied_commands(g.t, g.u, g.dt, params, eff)
    # the wheel history starts at rest unless the log starts in motion
    # the largest drive force: the slip force at full slip, or the motor's at full throttle
    f_max = float(np.max(params.C_sigma)) if not eff.gain_n_per_unit else \
        eff.gain_n_per_unit * float(np.max(params.throttle_max - params.throttle_trim))
    if _moving_at_start(g, f_max / params.m):
        w0 = np.broadcast_to(params.K_omega * (ua[:, 0, 1] - params.throttle_trim)[:, None],
                             (b, 1))[:, 0]
    else:
        w0 = np.zeros(b)
    # initial body state from the data, moved to the CoG for a marker-offset candidate
    est = g.est[starts]  # (S, 6)
    body = np.broadcast_to(cog_states(est[None], eff.forward_m, eff.left_m), (b, starts.size, 6))
    v_min = window_min_speed(g.est[:, 3], starts, k_steps)
    if x0 is None:
        return predict_shared(g.t, g.u, g.dt, params, eff, starts, k_steps, body, w0, v_min=v_min)
    body = np.array(x0[..., :6], float)
    if x0.shape[-1] <= 6:
        return predict_shared(g.t, g.u, g.dt, params, eff, starts, k_steps, body, w0, v_min=v_min)
    # a seventh column: an offset on the history's wheel speed at the window start
    w_h, _ = actuator_history(np.broadcast_to(ua, (b,) + ua.shape[1:]), g.dt, params, eff, rest,
                              w0, starts)
    return predict_shared(g.t, g.u, g.dt, params, eff, starts, k_steps, body, w0, v_min=v_min,
                          wheel0=w_h + x0[..., 6])


def predict_windows(base: VehicleParams, values: Mapping[str, np.ndarray], g: GridLog,
                    starts, k_steps: int, x0=None) -> np.ndarray:
    """Predicted observed poses (B, S, K+1, 3) for B parameter sets.

    values: name -> (B,) array (nominal names of `SYSID_PARAMS` and the internal effect names of
    `EFFECT_INTERNAL`); names not given keep `base` (nominal) or are off (effects).
    x0: optional (B, S, 6) model (CoG) body states at the window starts instead of the data's;
    (B, S, 7): a seventh column is an offset (rad/s) on the wheel speed of the command history.
    """
    starts = np.asarray(starts, dtype=int)
    vals = {k: np.atleast_1d(np.asarray(a, float)) for k, a in values.items()}
    b = max([a.shape[0] for a in vals.values()] + ([x0.shape[0]] if x0 is not None else []), default=1)
    vals = {k: np.broadcast_to(a, (b,)).copy() for k, a in vals.items()}
    key = np.stack([vals.get(s, np.zeros(b)) for s in STRUCTURAL], axis=1)
    out = np.empty((b, starts.size, k_steps + 1, 3))
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    for gi, row in enumerate(uniq):
        sel = np.flatnonzero(inv == gi)
        sub = {k: a[sel][:, None] for k, a in vals.items() if k not in STRUCTURAL}
        if not sub:
            sub = {"_": np.zeros((sel.size, 1))}
        s_ = dict(zip(STRUCTURAL, (float(r) for r in row)))
        out[sel] = _group_predict(base, sub, g, starts, k_steps, s_,
                                  None if x0 is None else x0[sel])
    return out
