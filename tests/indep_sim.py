"""Independent simulator of the RC rover with the sim-to-real effects (test tool).

Written only from the text of ``shared/design/contracts.md`` sections 2-5, without reading or
importing the project's own simulator, effects, disturbance, sysid or diagnosis code, so that
``rover-gcs diagnose`` can be tested on logs it did not produce itself.

Model (contracts section 2), state ``[X, Y, psi, vx, vy, yaw_rate, wheel_speed, steer]``:
fixed-step RK4 (step <= 1 ms) on the full state including the two actuator ODEs; commands are a
zero-order hold.  The integration runs from breakpoint to breakpoint (command switch instants,
shifted by the latency effect, and observation instants), each interval split into the fewest
equal steps of at most 1 ms, so a command switch never falls inside an RK4 step and latency is
exact in continuous time.  With commands and observations on a 1 ms grid and no latency, every
step is exactly 1 ms (what the shared reference vectors use).

Low speed (our own choice, the contract leaves it to the implementation):
- slip ratio: ``sigma = (r*w - vx) / max(|r*w|, |vx|, EPS_SLIP)`` clipped to [-1, 1]; for
  ``r*w, vx >= 0`` this is exactly the two-branch formula of eq. 2.3 (denominator ``r*w`` when
  ``r*w >= vx``, else ``vx``) as long as one of them exceeds ``EPS_SLIP = 0.05 m/s``.  The floor
  keeps it finite at standstill (0/0 -> 0) and non-stiff.  Its value is not in the contract: it
  was inferred from the first rows of the shared reference vector21 (the implied slip of the
  first 50 ms is (r*w - vx)/0.05); with it both vectors agree to the CSV rounding (1e-6), with
  a 1e-3 floor they differ by 5 mm/s at t = 0.05 s and 1.8 mm in position.
- lateral dynamics: with ``w = clip((vx - V_LO)/(V_HI - V_LO), 0, 1)``, ``V_LO = 0.02``,
  ``V_HI = 0.05`` m/s, the tyre lateral forces are multiplied by ``w`` (everywhere, also in the
  ``vx_dot`` term) and ``vy``, ``yaw_rate`` additionally relax with weight ``1 - w`` and time
  constant ``TAU_KIN = 0.02 s`` towards the kinematic bicycle values
  ``yaw_rate_k = vx*tan(steer)/L``, ``vy_k = l_r*yaw_rate_k``.  Below 2 cm/s the model is the
  kinematic bicycle (no stiff 1/vx tyre terms); above 5 cm/s it is exactly the contract model.

Effects (contracts section 3), nested dict ``{name: {param: value}}``, each off at 0:
latency (command schedule shifted by ``delay_s``, trim before the first command), steering_rate_limit
(steer_dot clipped), steering_nonlinearity (tanh on the linear target), steering_offset (added to
the target *after* the tanh when both are on), throttle_deadband (on ``e = pwm - trim``),
battery_sag (``K_omega*max(1 - rate*t, 0)``, ``t`` = simulation time from log start),
tire_saturation (both lateral forces), marker_offset (reported point = CoG + R(psi)(fwd, left)).
The structure of real cars (the project's docs/MODEL.md catalogue): steering_asymmetric (the
linear target plus ``trim_offset_rad`` through ``L tanh(./L)``, L the left limit for a positive
argument and the right one otherwise, before the symmetric tanh and the offset); tire_pacejka
(magic formula on each axle with a peak coefficient, D = mu * static axle load, B = C_alpha/(C D),
before the force cap); drivetrain (the throttle command through a first-order lag, integrated
here as a ninth ODE state starting at the trim, ahead of the dead band; the driving force times
``max(1 - |vx|/v_free, 0)`` when it acts along vx); pose_time_offset (the pose stamped t is the
state at t - pose_lag_s, the start state before 0); rolling_friction (``force_n*tanh(vx/0.1)``
against the motion on the longitudinal force); motor_force (the longitudinal force is
``gain_n_per_unit * om / K_omega`` of the wheel-speed state, no slip); steering_drag
(``force_n_per_rad*|steer|*tanh(vx/0.1)`` against the motion on the longitudinal force);
viscous_friction (``coeff_n_s_per_m*vx`` against the motion); tire_balance (cornering stiffness
``C_alpha*(1 - rear_bias)`` front and ``C_alpha*(1 + rear_bias)`` rear, also the magic formula's
slope).  ``--catalogue full`` adds their single cases to a set.

CLI: ``python tests/indep_sim.py --out DIR --seed S [--duration 90] [--catalogue full]`` writes a
case set.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
VEHICLE_YAML = REPO / "config" / "vehicles" / "dcsc_rover.yaml"

EPS_SLIP = 0.05
V_LO = 0.02
V_HI = 0.05
TAU_KIN = 0.02
H_MAX = 1e-3

EFFECT_PARAMS = {
    "latency": ("delay_s",),
    "steering_rate_limit": ("rate_rad_s",),
    "steering_nonlinearity": ("delta_max_rad",),
    "steering_offset": ("offset_rad",),
    "throttle_deadband": ("deadband_us",),
    "battery_sag": ("rate_per_s",),
    "tire_saturation": ("force_max_n",),
    "marker_offset": ("forward_m", "left_m"),
    "steering_asymmetric": ("delta_left_max_rad", "delta_right_max_rad", "trim_offset_rad"),
    "tire_pacejka": ("mu_front", "mu_rear", "shape_c", "curvature_e", "shape_c_rear"),
    "drivetrain": ("lag_s", "v_free_mps"),
    "pose_time_offset": ("pose_lag_s",),
    "rolling_friction": ("force_n",),
    "motor_force": ("gain_n_per_unit",),
    "steering_drag": ("force_n_per_rad",),
    "viscous_friction": ("coeff_n_s_per_m",),
    "tire_balance": ("rear_bias",),
}
BASE_EFFECTS = ("latency", "steering_rate_limit", "steering_nonlinearity", "steering_offset",
                "throttle_deadband", "battery_sag", "tire_saturation", "marker_offset")
GRAVITY = 9.81
SCALED_PARAMS = ("C_alpha", "C_sigma", "mu", "K_delta", "K_omega", "tau_delta", "tau_omega")


# ----------------------------------------------------------------------------------------------
# parameters
def load_params(path: str | Path = VEHICLE_YAML) -> dict:
    """Vehicle parameters from a profile YAML (``vehicle:`` section), I_z defaulted to m*l_f*l_r."""
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    v = dict(doc.get("vehicle", doc))
    p = {k: float(v[k]) for k in ("m", "C_alpha", "C_sigma", "mu", "K_delta", "K_omega",
                                   "tau_delta", "tau_omega", "l_f", "l_r", "r_wheel",
                                   "steer_trim", "throttle_trim", "steer_sign")}
    p["I_z"] = float(v["I_z"]) if v.get("I_z") is not None else p["m"] * p["l_f"] * p["l_r"]
    return p


def effect_value(effects: dict | None, name: str, param: str) -> float:
    if not effects:
        return 0.0
    e = effects.get(name) or {}
    return float(e.get(param, 0.0) or 0.0)


def _check_effects(effects: dict | None) -> None:
    for name, ps in (effects or {}).items():
        if name not in EFFECT_PARAMS:
            raise ValueError(f"unknown effect {name!r}")
        for k in (ps or {}):
            if k not in EFFECT_PARAMS[name]:
                raise ValueError(f"unknown parameter {k!r} of effect {name!r}")


# ----------------------------------------------------------------------------------------------
# dynamics
def _make_deriv(p: dict, effects: dict | None):
    """Return f(t, state8, steer_pwm, throttle_pwm) -> tuple of 8 derivatives (math floats)."""
    m, Iz = p["m"], p["I_z"]
    Ca, Cs, mu = p["C_alpha"], p["C_sigma"], p["mu"]
    Kd, Kw = p["K_delta"], p["K_omega"]
    td, tw = p["tau_delta"], p["tau_omega"]
    lf, lr, r = p["l_f"], p["l_r"], p["r_wheel"]
    L = lf + lr
    s_trim, t_trim, s_sign = p["steer_trim"], p["throttle_trim"], p["steer_sign"]
    rate_lim = effect_value(effects, "steering_rate_limit", "rate_rad_s")
    dmax = effect_value(effects, "steering_nonlinearity", "delta_max_rad")
    off = effect_value(effects, "steering_offset", "offset_rad")
    db = effect_value(effects, "throttle_deadband", "deadband_us")
    sag = effect_value(effects, "battery_sag", "rate_per_s")
    fmax = effect_value(effects, "tire_saturation", "force_max_n")
    lim_l = effect_value(effects, "steering_asymmetric", "delta_left_max_rad")
    lim_r = effect_value(effects, "steering_asymmetric", "delta_right_max_rad")
    trim_off = effect_value(effects, "steering_asymmetric", "trim_offset_rad")
    mu_f = effect_value(effects, "tire_pacejka", "mu_front")
    mu_r = effect_value(effects, "tire_pacejka", "mu_rear")
    mf_c = effect_value(effects, "tire_pacejka", "shape_c")
    mf_e = effect_value(effects, "tire_pacejka", "curvature_e")
    mf_c_rear = effect_value(effects, "tire_pacejka", "shape_c_rear") or mf_c
    lag = effect_value(effects, "drivetrain", "lag_s")
    v_free = effect_value(effects, "drivetrain", "v_free_mps")
    f_roll = effect_value(effects, "rolling_friction", "force_n")
    motor = effect_value(effects, "motor_force", "gain_n_per_unit")
    s_drag = effect_value(effects, "steering_drag", "force_n_per_rad")
    visc = effect_value(effects, "viscous_friction", "coeff_n_s_per_m")
    bias = effect_value(effects, "tire_balance", "rear_bias")
    ca_f, ca_r = Ca * (1.0 - bias), Ca * (1.0 + bias)
    # magic-formula peaks on the static axle loads (front axle carries m g l_r / L)
    peak_f = mu_f * m * GRAVITY * lr / L
    peak_r = mu_r * m * GRAVITY * lf / L
    sin, cos, atan2, tanh, tan = math.sin, math.cos, math.atan2, math.tanh, math.tan
    dv = V_HI - V_LO

    def magic(alpha, peak, ca, c):
        b = ca / (c * peak)
        x = b * alpha
        return peak * sin(c * math.atan(x - mf_e * (x - math.atan(x))))

    def deriv(t, X, Y, psi, vx, vy, wz, om, st, thf, spwm, tpwm):
        # actuators (eq. 3.5 + effects)
        d = s_sign * Kd * (spwm - s_trim)
        if lim_l or lim_r or trim_off:
            d = d + trim_off
            lim = lim_l if d > 0.0 else lim_r
            if lim > 0.0:
                d = lim * tanh(d / lim)
        if dmax > 0.0:
            d = dmax * tanh(d / dmax)
        d = d + off
        sd = (d - st) / td
        if rate_lim > 0.0:
            if sd > rate_lim:
                sd = rate_lim
            elif sd < -rate_lim:
                sd = -rate_lim
        e = (thf if lag > 0.0 else tpwm) - t_trim
        if db > 0.0:
            a = abs(e) - db
            e = (a if e > 0 else -a) if a > 0.0 else 0.0
        kw = Kw
        if sag > 0.0:
            kw = Kw * max(1.0 - sag * t, 0.0)
        omd = (kw * e - om) / tw
        # longitudinal slip (eq. 2.3), finite at standstill
        rw = r * om
        den = max(abs(rw), abs(vx), EPS_SLIP)
        sig = (rw - vx) / den
        if sig > 1.0:
            sig = 1.0
        elif sig < -1.0:
            sig = -1.0
        Fx = Cs * sig if motor <= 0.0 else motor * om / Kw
        if v_free > 0.0 and Fx * vx > 0.0:
            Fx *= max(1.0 - abs(vx) / v_free, 0.0)
        if f_roll > 0.0:
            Fx -= f_roll * tanh(vx / 0.1)
        if s_drag > 0.0:
            Fx -= s_drag * abs(st) * tanh(vx / 0.1)
        if visc > 0.0:
            Fx -= visc * vx
        # lateral tyre forces (eq. 2.2/2.4), blended off below V_HI
        w = (vx - V_LO) / dv
        if w > 1.0:
            w = 1.0
        cst, sst = cos(st), sin(st)
        if w > 0.0:
            af = st - atan2(vy + lf * wz, vx)
            ar = -atan2(vy - lr * wz, vx)
            Fyf = magic(af, peak_f, ca_f, mf_c) if mu_f > 0.0 else ca_f * af
            Fyr = magic(ar, peak_r, ca_r, mf_c_rear) if mu_r > 0.0 else ca_r * ar
            if fmax > 0.0:
                Fyf = fmax * tanh(Fyf / fmax)
                Fyr = fmax * tanh(Fyr / fmax)
            Fyf *= w
            Fyr *= w
            vxd = (Fx - Fyf * sst - mu * vx * abs(vx)) / m + wz * vy
            vyd = (Fyf * cst + Fyr) / m - wz * vx
            wzd = (lf * Fyf * cst - lr * Fyr) / Iz
            if w < 1.0:
                wk = vx * tan(st) / L
                k = (1.0 - w) / TAU_KIN
                vyd += k * (lr * wk - vy)
                wzd += k * (wk - wz)
        else:
            vxd = (Fx - mu * vx * abs(vx)) / m + wz * vy
            wk = vx * tan(st) / L
            vyd = (lr * wk - vy) / TAU_KIN - wz * vx
            wzd = (wk - wz) / TAU_KIN
        # kinematics (eq. 2.12)
        cp, sp = cos(psi), sin(psi)
        thd = (tpwm - thf) / lag if lag > 0.0 else 0.0
        return (vx * cp - vy * sp, vx * sp + vy * cp, wz, vxd, vyd, wzd, omd, sd, thd)

    return deriv


def simulate(cmd_t, cmd_u, out_t, params: dict, effects: dict | None = None, x0=None,
             h_max: float = H_MAX) -> np.ndarray:
    """Integrate the model; return the (len(out_t), 8) state at the times ``out_t``.

    ``cmd_t`` (K,) increasing command send times, ``cmd_u`` (K, 2) [steer_pwm, throttle_pwm],
    held until the next one; before ``cmd_t[0]`` (plus latency) the trims are applied.  The
    simulation starts at t = 0 from ``x0`` (default rest at the origin, psi = 0); ``out_t`` >= 0.
    """
    _check_effects(effects)
    cmd_t = np.asarray(cmd_t, float)
    cmd_u = np.asarray(cmd_u, float)
    out_t = np.asarray(out_t, float)
    delay = effect_value(effects, "latency", "delay_s")
    f = _make_deriv(params, effects)
    trim = (params["steer_trim"], params["throttle_trim"])
    # applied command schedule: switch at cmd_t + delay
    app_t = [float(x) + delay for x in cmd_t]
    app_u = [(float(a), float(b)) for a, b in cmd_u]
    t_end = float(out_t.max()) if out_t.size else 0.0
    # breakpoints: applied switch instants and output instants, sorted, merged within 1e-9
    ev = sorted(set([0.0] + [x for x in app_t if 0.0 < x < t_end] + [float(x) for x in out_t]))
    bps = [ev[0]]
    for x in ev[1:]:
        if x - bps[-1] > 1e-9:
            bps.append(x)
    state = list(map(float, x0)) if x0 is not None else [0.0] * 8
    thf = trim[1]  # the lagged throttle (drivetrain), at the trim before any command
    out = {}
    ci = -1  # index of the applied command in effect
    ncmd = len(app_t)
    for j, a in enumerate(bps):
        out[a] = tuple(state)
        if j + 1 == len(bps):
            break
        b = bps[j + 1]
        while ci + 1 < ncmd and app_t[ci + 1] <= a + 1e-9:
            ci += 1
        su, tu = app_u[ci] if ci >= 0 else trim
        n = max(1, math.ceil((b - a) / h_max - 1e-6))
        h = (b - a) / n
        X, Y, ps, vx, vy, wz, om, st = state
        th = thf
        for i in range(n):
            t = a + i * h
            h2 = 0.5 * h
            k1 = f(t, X, Y, ps, vx, vy, wz, om, st, th, su, tu)
            k2 = f(t + h2, X + h2 * k1[0], Y + h2 * k1[1], ps + h2 * k1[2], vx + h2 * k1[3],
                   vy + h2 * k1[4], wz + h2 * k1[5], om + h2 * k1[6], st + h2 * k1[7],
                   th + h2 * k1[8], su, tu)
            k3 = f(t + h2, X + h2 * k2[0], Y + h2 * k2[1], ps + h2 * k2[2], vx + h2 * k2[3],
                   vy + h2 * k2[4], wz + h2 * k2[5], om + h2 * k2[6], st + h2 * k2[7],
                   th + h2 * k2[8], su, tu)
            k4 = f(t + h, X + h * k3[0], Y + h * k3[1], ps + h * k3[2], vx + h * k3[3],
                   vy + h * k3[4], wz + h * k3[5], om + h * k3[6], st + h * k3[7],
                   th + h * k3[8], su, tu)
            h6 = h / 6.0
            X += h6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            Y += h6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            ps += h6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            vx += h6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
            vy += h6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
            wz += h6 * (k1[5] + 2 * k2[5] + 2 * k3[5] + k4[5])
            om += h6 * (k1[6] + 2 * k2[6] + 2 * k3[6] + k4[6])
            st += h6 * (k1[7] + 2 * k2[7] + 2 * k3[7] + k4[7])
            th += h6 * (k1[8] + 2 * k2[8] + 2 * k3[8] + k4[8])
        state = [X, Y, ps, vx, vy, wz, om, st]
        thf = th
    res = np.empty((out_t.size, 8))
    keys = np.array(bps)
    k = np.clip(np.searchsorted(keys, out_t), 1, len(keys) - 1) if len(keys) > 1 else \
        np.zeros(out_t.size, int)
    if len(keys) > 1:
        k = np.where(np.abs(keys[k - 1] - out_t) <= np.abs(keys[k] - out_t), k - 1, k)
    for i, kk in enumerate(k):
        res[i] = out[bps[int(kk)]]
    return res


def reported_pose(state: np.ndarray, effects: dict | None = None) -> np.ndarray:
    """(N, 3) pose reported by the marker: CoG + R(psi) (forward_m, left_m), yaw unchanged."""
    state = np.asarray(state, float)
    fw = effect_value(effects, "marker_offset", "forward_m")
    lf = effect_value(effects, "marker_offset", "left_m")
    psi = state[:, 2]
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([state[:, 0] + fw * c - lf * s, state[:, 1] + fw * s + lf * c, psi], axis=1)


def wrap_pi(a):
    """Wrap to (-pi, pi]."""
    a = np.asarray(a, float)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w <= -np.pi, w + 2 * np.pi, w)


def zoh(cmd_t, cmd_u, t, before=(1500.0, 1500.0)) -> np.ndarray:
    """Command in effect (last sent at or before) at each time ``t``."""
    cmd_t = np.asarray(cmd_t, float)
    idx = np.searchsorted(cmd_t, np.asarray(t, float) + 1e-9, side="right") - 1
    u = np.asarray(cmd_u, float)[np.clip(idx, 0, None)]
    u[idx < 0] = before
    return u


# ----------------------------------------------------------------------------------------------
# manoeuvre and disturbances
def make_manoeuvre(rng: np.random.Generator, duration_s: float, cmd_rate_hz: float,
                   steer_lim=(1100, 1900)) -> tuple[np.ndarray, np.ndarray]:
    """Random open-loop commands: steering holds/steps/ramps/sines/straights, throttle holds
    mostly in 1540..1800 with occasional stops at 1500. Integer PWM, sent at ``cmd_rate_hz``."""
    n = int(round(duration_s * cmd_rate_hz))
    t = np.arange(n) / cmd_rate_hz
    steer = np.empty(n)
    thr = np.empty(n)
    lo, hi = steer_lim
    # steering
    i = 0
    last = 1500.0
    while i < n:
        seg = int(rng.uniform(1.5, 7.0) * cmd_rate_hz)
        seg = max(1, min(seg, n - i))
        ts = np.arange(seg) / cmd_rate_hz
        kind = rng.choice(["hold", "step", "ramp", "sine", "straight"], p=[.2, .2, .2, .25, .15])
        if kind == "straight":
            v = np.full(seg, 1500.0)
        elif kind in ("hold", "step"):
            tgt = rng.uniform(lo, hi) if kind == "hold" else \
                float(np.clip(last + rng.choice([-1, 1]) * rng.uniform(150, 400), lo, hi))
            v = np.full(seg, tgt)
        elif kind == "ramp":
            v = np.linspace(last, rng.uniform(lo, hi), seg)
        else:
            amp = rng.uniform(100, 400)
            c = float(np.clip(rng.uniform(1350, 1650), lo + amp, hi - amp))
            per = rng.uniform(1.5, 8.0)
            v = c + amp * np.sin(2 * np.pi * ts / per + rng.uniform(0, 2 * np.pi))
        steer[i:i + seg] = v
        last = float(v[-1])
        i += seg
    # throttle
    i = 0
    first = True
    while i < n:
        if not first and rng.random() < 0.15:
            seg, v = int(rng.uniform(1.5, 4.0) * cmd_rate_hz), 1500.0
        else:
            seg, v = int(rng.uniform(3.0, 10.0) * cmd_rate_hz), rng.uniform(1540, 1800)
        first = False
        seg = max(1, min(seg, n - i))
        thr[i:i + seg] = v
        i += seg
    u = np.stack([np.clip(np.round(steer), lo, hi), np.round(thr)], axis=1)
    return t, u


def disturb(rng: np.random.Generator, t: np.ndarray, pose: np.ndarray, noise_xy: float,
            noise_yaw: float, outlier_p: float, outlier_var: float, loss_p: float,
            loss_dur=(0.2, 0.5)):
    """Section 4 disturbances on the reported pose at the regular stamps ``t``.

    Gaussian noise; outliers (Bernoulli ``outlier_p``) replace the noise by N(0, outlier_var);
    packet loss: from a Connect sample, with probability ``loss_p`` the link drops: that
    sample's observation is stored and not delivered, nothing is delivered for the loss duration,
    and at the first sample at/after the end the stored stale observation is delivered with that
    sample's stamp. Returns (t_rows, pose_rows, row_index_of_stamp, info)."""
    n = len(t)
    obs = pose.copy()
    obs[:, :2] += rng.normal(0.0, noise_xy, (n, 2))
    obs[:, 2] += rng.normal(0.0, noise_yaw, n)
    is_out = rng.random(n) < outlier_p
    k = int(is_out.sum())
    obs[is_out] = pose[is_out] + rng.normal(0.0, math.sqrt(outlier_var), (k, 3))
    rows_t, rows_p, rows_i = [], [], []
    gaps = []
    i = 0
    u_loss = rng.random(n)
    durs = rng.uniform(*loss_dur, n)
    while i < n:
        if i > 0 and u_loss[i] < loss_p:
            stored = obs[i].copy()
            t_end = t[i] + durs[i]
            j = i + 1
            while j < n and t[j] < t_end - 1e-9:
                j += 1
            if j >= n:
                break
            gaps.append((float(t[i]), float(t[j])))
            rows_t.append(t[j]); rows_p.append(stored); rows_i.append(j)
            i = j + 1
            continue
        rows_t.append(t[i]); rows_p.append(obs[i]); rows_i.append(i)
        i += 1
    out = np.array(rows_p)
    out[:, 2] = wrap_pi(out[:, 2])
    info = {"n_outliers": k, "gaps": gaps}
    return np.array(rows_t), out, np.array(rows_i, int), info


def make_log(effects: dict | None, seed: int, duration_s: float = 90.0, obs_rate_hz: float = 100.0,
             cmd_rate_hz: float | None = None, disturbances: bool = True, scale_params: bool = True,
             params: dict | None = None):
    """Simulate one log. Returns (t, pose (N,3), u (N,2), truth_info).

    The random draws (parameter factors, manoeuvre, heading, disturbances) depend on ``seed``
    only, never on ``effects``, so runs differing only in effects share everything else.
    ``truth_info`` is JSON-serialisable except the key ``arrays`` (clean truth)."""
    _check_effects(effects)
    rng = np.random.default_rng(seed)
    base = dict(params or load_params())
    factors = {k: float(rng.uniform(0.9, 1.1)) for k in SCALED_PARAMS}
    p = dict(base)
    if scale_params:
        for k, fct in factors.items():
            p[k] = base[k] * fct
    else:
        factors = {k: 1.0 for k in SCALED_PARAMS}
    rate = cmd_rate_hz if cmd_rate_hz is not None else float(rng.choice([10.0, 20.0]))
    psi0 = float(rng.uniform(-np.pi, np.pi))
    cmd_t, cmd_u = make_manoeuvre(rng, duration_s, rate)
    nobs = int(round(duration_s * obs_rate_hz))
    t_obs = np.arange(nobs + 1) / obs_rate_hz
    x0 = [0.0, 0.0, psi0, 0, 0, 0, 0, 0]
    pose_lag = effect_value(effects, "pose_time_offset", "pose_lag_s")
    if pose_lag:
        both = simulate(cmd_t, cmd_u, np.concatenate([t_obs, np.maximum(t_obs - pose_lag, 0.0)]),
                        p, effects, x0)
        state, shown = both[:t_obs.size], both[t_obs.size:]
    else:
        state = shown = simulate(cmd_t, cmd_u, t_obs, p, effects, x0)
    pose_true = reported_pose(shown, effects)
    drng = np.random.default_rng([seed, 7])
    dist = {
        "noise_xy_std_m": float(drng.uniform(0.001, 0.003)),
        "noise_yaw_std_rad": float(drng.uniform(0.001, 0.003)),
        "outlier_p": float(drng.uniform(0.005, 0.015)) if disturbances else 0.0,
        "outlier_var": 0.1,
        "loss_p_per_sample": float(drng.uniform(0.001, 0.003)) if disturbances else 0.0,
        "loss_duration_s": [0.2, 0.5],
    }
    if not disturbances:
        dist["noise_xy_std_m"] = dist["noise_yaw_std_rad"] = 0.0
    t_rows, pose_rows, idx, dinfo = disturb(
        drng, t_obs, pose_true, dist["noise_xy_std_m"], dist["noise_yaw_std_rad"],
        dist["outlier_p"], dist["outlier_var"], dist["loss_p_per_sample"])
    u_rows = zoh(cmd_t, cmd_u, t_rows, (base["steer_trim"], base["throttle_trim"]))
    info = {
        "seed": int(seed),
        "effects": {k: dict(v) for k, v in (effects or {}).items()
                    if any(float(x) != 0.0 for x in v.values())},
        "params": {k: p[k] for k in ("m", "I_z", "l_f", "l_r", "r_wheel") + SCALED_PARAMS},
        "param_factors": factors,
        "duration_s": float(duration_s),
        "obs_rate_hz": float(obs_rate_hz),
        "cmd_rate_hz": float(rate),
        "psi0_rad": psi0,
        "disturbances": dist,
        "n_rows": int(len(t_rows)),
        "n_outliers": dinfo["n_outliers"],
        "loss_gaps": dinfo["gaps"],
        "low_speed": {"eps_slip": EPS_SLIP, "v_lo": V_LO, "v_hi": V_HI, "tau_kin": TAU_KIN},
        "simulator": "tests/indep_sim.py (independent of sitl_rover)",
        "arrays": {"t": t_obs, "state": state, "pose_true": pose_true, "cmd_t": cmd_t,
                   "cmd_u": cmd_u, "row_index": idx},
    }
    return t_rows, pose_rows, u_rows, info


# ----------------------------------------------------------------------------------------------
# case set
RANGES = {
    "latency": {"delay_s": (0.05, 0.2, False)},
    "steering_rate_limit": {"rate_rad_s": (0.5, 1.5, False)},
    "steering_nonlinearity": {"delta_max_rad": (0.14, 0.28, False)},
    "steering_offset": {"offset_rad": (0.02, 0.06, True)},
    "throttle_deadband": {"deadband_us": (25.0, 70.0, False)},
    "battery_sag": {"rate_per_s": (0.0015, 0.004, False)},
    "tire_saturation": {"force_max_n": (0.15, 0.35, False)},
    "marker_offset": {"forward_m": (0.06, 0.15, True), "left_m": (-0.04, 0.04, False)},
    "steering_asymmetric": {"delta_left_max_rad": (0.12, 0.25, False),
                            "delta_right_max_rad": (0.12, 0.25, False),
                            "trim_offset_rad": (0.01, 0.03, True)},
    "tire_pacejka": {"mu_front": (0.012, 0.025, False), "mu_rear": (0.006, 0.012, False),
                     "shape_c": (1.2, 1.6, False), "curvature_e": (-0.5, 0.5, False)},
    "drivetrain": {"lag_s": (0.08, 0.25, False), "v_free_mps": (0.6, 1.2, False)},
    "pose_time_offset": {"pose_lag_s": (-0.1, -0.03, False)},  # early: late ones are latency
    "rolling_friction": {"force_n": (1.0, 3.0, False)},
    "motor_force": {"gain_n_per_unit": (0.005, 0.01, False)},
    "steering_drag": {"force_n_per_rad": (3.0, 8.0, False)},
    "viscous_friction": {"coeff_n_s_per_m": (2.0, 5.0, False)},
    "tire_balance": {"rear_bias": (0.2, 0.4, True)},
}


def draw_effect(rng: np.random.Generator, name: str) -> dict:
    out = {}
    for k, (lo, hi, signed) in RANGES[name].items():
        v = float(rng.uniform(lo, hi))
        if signed and rng.random() < 0.5:
            v = -v
        out[k] = v
    return out


def case_plan(seed: int, catalogue: str = "base") -> list[dict]:
    """2 nominal cases, one per single effect, 3 with two distinct random effects of the base
    catalogue; ``full`` appends one single case per effect of the real-car structure."""
    rng = np.random.default_rng([seed, 99])
    names = list(BASE_EFFECTS)
    plan = [{}, {}]
    plan += [{n: draw_effect(rng, n)} for n in names]
    for _ in range(3):
        a, b = rng.choice(len(names), 2, replace=False)
        plan.append({names[a]: draw_effect(rng, names[a]), names[b]: draw_effect(rng, names[b])})
    if catalogue == "full":
        xrng = np.random.default_rng([seed, 98])
        plan += [{n: draw_effect(xrng, n)} for n in EFFECT_PARAMS if n not in BASE_EFFECTS]
    return plan


def write_set(out_dir: str | Path, seed: int, duration_s: float = 90.0, log=print,
              catalogue: str = "base") -> dict:
    from rover_common.pose_log import write_pose_log

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = case_plan(seed, catalogue)
    index = {"seed": int(seed), "duration_s": float(duration_s), "cases": []}
    t_all = time.perf_counter()
    for i, eff in enumerate(plan):
        t0 = time.perf_counter()
        case_seed = int(seed) * 1000 + i
        t, pose, u, info = make_log(eff, case_seed, duration_s)
        name = f"case_{i:02d}"
        write_pose_log(out / f"{name}.csv", t, pose, u, "pwm")
        info = {k: v for k, v in info.items() if k != "arrays"}
        info["case"] = name
        info["effect_names"] = sorted(info["effects"])
        dt = time.perf_counter() - t0
        info["gen_time_s"] = round(dt, 3)
        (out / f"{name}.json").write_text(json.dumps(info, indent=2))
        index["cases"].append({"case": name, "log": f"{name}.csv", "truth": f"{name}.json",
                               "effects": info["effects"], "seed": case_seed})
        log(f"[{i + 1}/{len(plan)}] {name}: {', '.join(info['effect_names']) or 'none'} "
            f"({len(t)} rows, {dt:.1f} s)")
    index["elapsed_s"] = round(time.perf_counter() - t_all, 2)
    (out / "index.json").write_text(json.dumps(index, indent=2))
    log(f"wrote {len(plan)} logs to {out} in {index['elapsed_s']:.1f} s")
    return index


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=90.0, help="log duration (s)")
    ap.add_argument("--catalogue", choices=("base", "full"), default="base",
                    help="full: also one case per real-car structure effect")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    write_set(a.out, a.seed, a.duration, catalogue=a.catalogue)
    return 0


if __name__ == "__main__":
    sys.exit(main())
