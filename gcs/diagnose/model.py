"""Batched k-step prediction of the RC dynamic model with any catalogue effect (contracts 3).

`predict_windows` runs many parameter sets (B) over many windows (S) of a prepared log in one
vectorised simulation: the nominal parameters are (B, 1) arrays inside `VehicleParams` (the
dynamics broadcast them), the input-side effects (steering nonlinearity and offset, throttle
dead band, battery sag) are applied to the commands exactly (the dynamics only sees commands
whose linear target equals the transformed one), the `latency` effect shifts the command index
and splits each step at the switch instant, `marker_offset` is the output map. Only
`steering_rate_limit`, `tire_saturation` and `latency` are structural for the integrator and
must be scalars per call, so parameter sets are grouped by them.

Each window starts from the data-derived body state (`data.GridLog.est`, moved from the measured
point to the CoG for a marker-offset candidate) and the actuator states implied by the command
history: the wheel speed by the exact first-order recursion over the whole log, the steering by
a warm-up of `STEER_WARMUP_S`.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import numpy as np

from gcs.ident.signals import first_order_zoh, slew, throttle_effective
from rover_model.dynamics import H_MAX_S, local_rate, step_from_targets
from rover_model.effects import EFFECT_PARAMS, Effects
from rover_model.vehicle import ID, IW, SYSID_PARAMS, VehicleParams

from .data import GridLog

STEER_WARMUP_S = 2.5
STIFF_GAIN = 1.0
"""Substep h <= STIFF_GAIN / `dynamics.local_rate` (and <= `dynamics.H_MAX_S`): the diagnosis's
own accuracy rule (RK4 is stable to 2.78; 1.0 keeps the integration error far below the mocap
noise, so the predictions do not depend on any simulator's exact substep count)."""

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
}
"""Effect -> its internal parameters (inverses where the contract's 'off' value is 0 = infinity)."""
STRUCTURAL = ("delay_s", "inv_rate", "inv_fmax", "inv_mu_front", "inv_mu_rear", "inv_vfree",
              "pose_lag_s")
PACEJKA_SHAPE_C = 1.5
"""The magic formula's shape factor the diagnosis fits the peak coefficients with (curvature
0): one log rarely tells the shape from the peak, and a fixed shape keeps the fit to two
parameters."""


def to_contract(effect: str, vals: Mapping[str, float]) -> dict[str, float]:
    """Internal effect parameters -> the contract's (`EFFECT_PARAMS`) names and units."""
    def inv(x):
        return 1.0 / x if x > 1e-9 else 0.0
    if effect == "latency":
        return {"delay_s": float(vals["delay_s"])}
    if effect == "steering_rate_limit":
        return {"rate_rad_s": inv(vals["inv_rate"])}
    if effect == "steering_nonlinearity":
        return {"delta_max_rad": inv(vals["inv_dmax"])}
    if effect == "steering_offset":
        return {"offset_rad": float(vals["offset_rad"])}
    if effect == "throttle_deadband":
        return {"deadband_us": float(vals["deadband"])}
    if effect == "battery_sag":
        return {"rate_per_s": float(vals["sag_per_s"])}
    if effect == "tire_saturation":
        return {"force_max_n": inv(vals["inv_fmax"])}
    if effect == "marker_offset":
        return {"forward_m": float(vals["forward_m"]), "left_m": float(vals["left_m"])}
    if effect == "steering_asymmetric":
        return {"delta_left_max_rad": inv(vals["inv_left"]),
                "delta_right_max_rad": inv(vals["inv_right"]),
                "trim_offset_rad": float(vals["trim_offset_rad"])}
    if effect == "tire_pacejka":
        mf, mr = inv(vals["inv_mu_front"]), inv(vals["inv_mu_rear"])
        return {"mu_front": mf, "mu_rear": mr,
                "shape_c": PACEJKA_SHAPE_C if (mf or mr) else 0.0, "curvature_e": 0.0}
    if effect == "drivetrain":
        return {"lag_s": float(vals["lag_s"]), "v_free_mps": inv(vals["inv_vfree"])}
    if effect == "pose_time_offset":
        return {"pose_lag_s": float(vals["pose_lag_s"])}
    raise KeyError(effect)


assert set(EFFECT_INTERNAL) <= set(EFFECT_PARAMS)
DIAGNOSED = tuple(EFFECT_INTERNAL)
"""The catalogue entries the diagnosis fits (every other entry of `EFFECT_PARAMS` it leaves
to the nominal fit and the unexplained gap)."""


def _step(state, d_tgt, w_tgt, dt_s: float, params: VehicleParams, effects: Effects):
    """`rover_model.dynamics.rc_dynamic_step` given the actuator targets, with batched nominal
    parameters (`dynamics.step_from_targets`) and the substep rule h <= H_MAX_S and
    h * `dynamics.local_rate` <= STIFF_GAIN, applied per bucket of windows with similar
    stiffness (a window at standstill does not force tiny substeps on all the others); the
    short substeps after a steering change use the batch's largest `tau_delta`."""
    if dt_s <= 0:
        return state
    vx = state[..., 3]
    w0 = state[..., IW]
    rate = local_rate(vx, params.r_wheel * np.maximum(np.abs(w0), np.abs(w_tgt)), params, np)
    rate = np.broadcast_to(rate, vx.shape)
    rate_w = np.max(rate.reshape(-1, rate.shape[-1]), axis=0)  # per window (last axis)
    rate_w = np.where(np.isfinite(rate_w), rate_w, 0.0)         # a diverged window: 1 substep
    h_w = np.minimum(H_MAX_S, STIFF_GAIN / np.maximum(rate_w, 1e-12))
    n_w = np.maximum(1, np.ceil(dt_s / h_w - 1e-9)).astype(int)
    bucket = np.ceil(np.log2(n_w)).astype(int)
    out = np.empty_like(state)
    for bk in np.unique(bucket):
        sel = np.flatnonzero(bucket == bk)
        n = int(n_w[sel].max())
        sub = state[..., sel, :]
        out[..., sel, :] = _step_n(sub, d_tgt[..., sel], w_tgt[..., sel], dt_s, n, params, effects)
    return out


def _step_n(state, d_tgt, w_tgt, dt_s, n, params, effects):
    with np.errstate(over="ignore", invalid="ignore"):
        return step_from_targets(state, d_tgt, w_tgt, dt_s, params, effects, n_substeps=n)


def _steer_step(s0, target, tau, inv_rate, h):
    """Exact steering actuator over h seconds with a constant target (slew limit if inv_rate>0)."""
    expo = target + (s0 - target) * np.exp(-h / tau)
    if not np.any(inv_rate > 0):
        return expo
    out = slew(s0, target, tau, 1.0 / np.maximum(inv_rate, 1e-12), h)
    return np.where(inv_rate > 0, out, expo)


def _targets(params: VehicleParams, v: Mapping[str, np.ndarray], g: GridLog):
    """Steering target (B, N) rad and effective throttle (B, N) (after dead band and sag)."""
    us, ut = g.u[:, 0][None, :], g.u[:, 1][None, :]
    d = params.steer_sign * params.K_delta * (us - params.steer_trim)
    inv_dmax = v.get("inv_dmax")
    if inv_dmax is not None:
        on = inv_dmax > 1e-9
        safe = np.where(on, inv_dmax, 1.0)
        d = np.where(on, np.tanh(d * safe) / safe, d)
    if "inv_left" in v or "inv_right" in v or "trim_offset_rad" in v:
        d = d + v.get("trim_offset_rad", 0.0)
        pos = _tanh_limit(d, v.get("inv_left"))
        neg = _tanh_limit(d, v.get("inv_right"))
        d = np.where(d > 0, pos, neg)
    if "offset_rad" in v:
        d = d + v["offset_rad"]
    if "lag_s" in v:
        ut = _lagged(ut, v["lag_s"], g.dt)
    e = throttle_effective(ut - params.throttle_trim, v.get("deadband"), v.get("sag_per_s"),
                           g.t[None, :])
    return d, e


def _tanh_limit(d, inv_lim):
    """L tanh(d / L) with L = 1/inv_lim where inv_lim > 0, else d (`steering_asymmetric`)."""
    if inv_lim is None:
        return d
    on = inv_lim > 1e-9
    safe = np.where(on, inv_lim, 1.0)
    return np.where(on, np.tanh(d * safe) / safe, d)


def _lagged(ut, lag_s, dt_s: float):
    """The `drivetrain` lag: per grid step the mean of the lagged throttle command (what
    `dynamics.lagged_throttle` hands the integrator), settled on the first command.
    ut (1, N); lag_s (B, 1). Returns (B, N)."""
    from scipy.signal import lfilter

    lag = np.asarray(lag_s, float).reshape(-1)
    u = np.asarray(ut, float).reshape(-1)
    out = np.broadcast_to(u, (lag.size, u.size)).copy()
    for i, tl in enumerate(lag):
        if tl <= 1e-9:
            continue
        q = math.exp(-dt_s / tl)
        gm = tl / dt_s * (1.0 - q)
        end, _ = lfilter([1.0 - q], [1.0, -q], u, zi=[q * u[0]])   # lagged command at k + 1
        start = np.concatenate([u[:1], end[:-1]])
        out[i] = u + (start - u) * gm
    return out


def _moving_at_start(g: GridLog, a_max_mps2: float, v_rest_mps: float = 0.05) -> bool:
    """Whether the log starts in motion: its first data-derived speed, which can come a few
    tenths of a second in, could not have been reached from rest at the log start with the
    largest acceleration the tyres give (`a_max_mps2`, C_sigma/m at full slip). A rover
    pulling away from rest already does 0.1-0.3 m/s there."""
    fin = np.flatnonzero(np.isfinite(g.est[:, 3]))
    if fin.size == 0:
        return False
    v_f = abs(float(g.est[fin[0], 3]))
    return v_f > v_rest_mps and v_f > a_max_mps2 * (g.t[fin[0]] - g.t[0])


def _group_predict(base: VehicleParams, v: dict, g: GridLog, starts: np.ndarray, k_steps: int,
                   delay: float, inv_rate: float, inv_fmax: float, x0=None, states_out=False,
                   body: Effects | None = None) -> np.ndarray:
    """One structural group: v maps names -> (B, 1) arrays; `body` the group's structural
    effects of the body derivatives (tyres, drivetrain fall-off). Returns (B, S, K+1, 3)."""
    nom = {k: v[k] for k in SYSID_PARAMS if k in v}
    params = dataclasses.replace(base, **nom) if nom else base
    b = next(iter(v.values())).shape[0] if v else 1
    dt = g.dt
    n = len(g)
    d_tgt, e_eff = _targets(params, v, g)
    d_tgt = np.broadcast_to(d_tgt, (b, n))
    e_eff = np.broadcast_to(e_eff, (b, n))
    m = int(math.floor(delay / dt + 1e-9))
    frac = delay / dt - m
    if frac < 1e-6:
        frac = 0.0

    rows = np.arange(b)[:, None]

    def shifted(arr, j):  # arr (B, N) at index j ((N',) or (1, S)), clipped to the log
        j = np.clip(j, 0, n - 1)
        return arr[:, j] if j.ndim == 1 else arr[rows, j]

    # wheel speed over the whole log: exact first-order recursion w_{k+1} = a w_k + b_k
    tau_w = np.broadcast_to(np.asarray(params.tau_omega, float), (b, 1))[:, 0]
    k_w = np.broadcast_to(np.asarray(params.K_omega, float), (b, 1))[:, 0]
    idx = np.arange(n)
    e2 = shifted(e_eff, idx - m)
    e1 = shifted(e_eff, idx - m - 1) if frac > 0 else e2
    w_hist = np.empty((b, n + 1))
    moving = _moving_at_start(g, float(np.max(params.C_sigma)) / params.m)  # at rest: wheels start stopped
    for i in range(b):
        w0 = k_w[i] * e_eff[i, 0] if moving else 0.0
        w_hist[i] = first_order_zoh(e2[i], e1[i], tau_w[i], frac * dt, (1 - frac) * dt, w0, k_w[i])
    # steering warm-up before each window start
    tau_d = np.broadcast_to(np.asarray(params.tau_delta, float), (b, 1))
    ir = np.full((b, 1), inv_rate)
    nw = int(math.ceil(STEER_WARMUP_S / dt)) if inv_rate > 0 else int(math.ceil(
        min(STEER_WARMUP_S, 8 * float(np.max(tau_d))) / dt))
    st = shifted(d_tgt, starts[None, :] - nw - m)  # (B, S) steady state before the warm-up
    for j in range(-nw, 0):
        gi = starts[None, :] + j
        if frac > 0:
            st = _steer_step(st, shifted(d_tgt, gi - m - 1), tau_d, ir, frac * dt)
        st = _steer_step(st, shifted(d_tgt, gi - m), tau_d, ir, (1 - frac) * dt)
    # initial body state from the data, moved to the CoG for a marker-offset candidate
    est = g.est[starts]  # (S, 6)
    x = np.empty((b, starts.size, 8))
    x[..., :6] = est[None]
    fwd = v.get("forward_m")
    lft = v.get("left_m")
    if fwd is not None or lft is not None:
        f = fwd if fwd is not None else np.zeros((b, 1))
        l_ = lft if lft is not None else np.zeros((b, 1))
        c, s = np.cos(est[None, :, 2]), np.sin(est[None, :, 2])
        x[..., 0] = est[None, :, 0] - f * c + l_ * s
        x[..., 1] = est[None, :, 1] - f * s - l_ * c
        x[..., 3] = est[None, :, 3] + est[None, :, 5] * l_
        x[..., 4] = est[None, :, 4] - est[None, :, 5] * f
    if x0 is not None:
        x[..., :6] = x0[..., :6]
    x[..., IW] = np.take(w_hist, starts, axis=1)
    if x0 is not None and x0.shape[-1] > 6:
        x[..., IW] += x0[..., 6]
    x[..., ID] = st
    eff = (body or Effects()).replace(rate_rad_s=(1.0 / inv_rate if inv_rate > 1e-9 else 0.0),
                                      force_max_n=(1.0 / inv_fmax if inv_fmax > 1e-9 else 0.0))
    w_all = np.broadcast_to(np.asarray(params.K_omega, float), (b, 1)) * e_eff  # (B, N)
    out = np.empty((b, starts.size, k_steps + 1, 8))
    out[:, :, 0] = x
    for k in range(k_steps):
        gi = starts[None, :] + k
        if frac > 0:
            x = _step(x, shifted(d_tgt, gi - m - 1), shifted(w_all, gi - m - 1), frac * dt, params, eff)
        x = _step(x, shifted(d_tgt, gi - m), shifted(w_all, gi - m), (1 - frac) * dt, params, eff)
        out[:, :, k + 1] = x
    if states_out:
        return out
    # output map
    px, py, psi = out[..., 0], out[..., 1], out[..., 2]
    if fwd is not None or lft is not None:
        f = (fwd if fwd is not None else np.zeros((b, 1)))[..., None]
        l_ = (lft if lft is not None else np.zeros((b, 1)))[..., None]
        c, s = np.cos(psi), np.sin(psi)
        px = px + f * c - l_ * s
        py = py + f * s + l_ * c
    return np.stack([px, py, psi], axis=-1)


def _body_effects(s: dict) -> Effects | None:
    """The structural body effects of one group (`tire_pacejka`, the `drivetrain` fall-off)."""
    def inv(x):
        return 1.0 / x if x > 1e-9 else 0.0
    mf, mr, vf = inv(s["inv_mu_front"]), inv(s["inv_mu_rear"]), inv(s["inv_vfree"])
    if not (mf or mr or vf):
        return None
    return Effects(mu_front=mf, mu_rear=mr, shape_c=PACEJKA_SHAPE_C if (mf or mr) else 0.0,
                   v_free_mps=vf)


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
            sub = {}
        if not sub:
            sub = {"_": np.zeros((sel.size, 1))}
        # a pose stream stamped `pose_lag_s` late is, in stamp time, a vehicle whose commands
        # act that late (`pose_time_offset` on the stamps: the delays add, and may be < 0)
        s_ = dict(zip(STRUCTURAL, (float(r) for r in row)))
        res = _group_predict(base, sub, g, starts, k_steps, s_["delay_s"] + s_["pose_lag_s"],
                             s_["inv_rate"], s_["inv_fmax"], None if x0 is None else x0[sel],
                             body=_body_effects(s_))
        out[sel] = res
    return out
