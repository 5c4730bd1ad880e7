"""Gray-box identification of the RC dynamic model (thesis chapter 4) on `gcs.ident`.

API (stable; the CLI, the bench and the report call these)
-------------------------------------------------------
``prepare(log, params=None, dt_s=None) -> Prepared``
    Pre-process a `rover_common.pose_log.PoseLog` (`gcs.ident.prepare`, the preparation the
    diagnosis shares, viewed by `gcs.sysid.preprocess`: unwrap yaw, leave-one-out outlier
    test, fixed-step grid; NaN, duplicate, stale and outlier rows are counted in
    `Prepared.counts`). Measurements stay at their own stamps; the model runs on the grid
    and predictions are interpolated to the stamps. Nothing interpolated is treated as data.

``free_spec(names, params, effects=NO_EFFECTS, thesis_guess=True) -> dict[name, (init, lo, hi)]``
    Default initial values and bounds for any `VehicleParams` or `Effects` field names
    (thesis Table 4.1 initial guesses for PWM profiles, the profile's values otherwise).

``fit(prep, params, effects=NO_EFFECTS, free=None, segment_s=DEFAULT_SEGMENT_S, loss="soft_l1",
      f_scale=None, progress=None, max_nfev=200, method="lm", intervals=False) -> FitResult``
    Multiple-shooting least squares (`gcs.ident.shooting.ShootingProblem`): `free` maps
    names of `VehicleParams` and/or `Effects` fields to ``(init, lo, hi)`` (positive ones in
    log space, `gcs.ident.transform`); None means the thesis list `SYSID_PARAMS`; ``{}`` fits
    only the segment start states (how a held-out log is scored with fixed parameters). Each
    segment of about `segment_s` has its x, y, yaw, vx, vy, yaw_rate start values as extra
    unknowns; wheel speed and steering start values follow from the actuator model driven by
    the command history (a free unknown after a gap). A weak Gaussian prior ties the start
    unknowns to the data's values, and `tau_delta` has a weak log-normal prior
    (`PARAM_PRIOR_LOG_STD`). Solver: `gcs.ident.solvers.solve` (Levenberg-Marquardt with a
    TRF polish; ``method="trf"`` for scipy's TRF alone), after a few Gauss-Newton passes
    over the start unknowns alone; the channels are re-weighted once when the residuals sit
    well above the noise (model error). Segments parked at standstill are left out.

``FitResult``
    ``params``, ``effects``, ``values``/``stderr`` (dict name -> float; linearised standard
    error scaled by the robust residual variance and the residual autocorrelation factor,
    widened by the remaining Gauss-Newton step; inf when the data cannot pin it),
    ``intervals`` (name -> (lo, hi), 95 %: the profile-likelihood interval of
    `gcs.ident.intervals` joined with the linearised one in solver coordinates; the bounds of
    the search range where the data do not pin a parameter),
    ``corr`` (names, matrix), ``flags`` (name -> reasons: at_lower_bound, not_identifiable,
    large_stderr, not_converged, profile_flat, outside_thesis_range), ``cost``,
    ``residuals`` (SegmentResiduals), ``metrics``, ``x0`` (S, 8) segment start states,
    ``seg_t0``, ``nfev``, ``success``, ``message``, ``info``.

``predict_segments``, ``predict_kstep``, ``free_run``, ``metrics``, ``data_states``: scoring
with fixed parameters (multiple shooting, k-step-ahead from data-derived states, one open-loop
run of the whole log).

All functions are pure: no I/O, no clocks (the shell times the fit and stamps the
`gcs.ident.solvers.Timed` progress lines).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import scipy.optimize
import scipy.sparse

from gcs.ident.intervals import profile_intervals
from gcs.ident.losses import get_loss
from gcs.ident.predict import EffectSet, predict_windows, window_min_speed
from gcs.ident.shooting import (DIVERGED_M, EFFECT_FIELDS, VEHICLE_FIELDS,
                                BATCHABLE_FIELDS, ShootingProblem, actuator_history,
                                apply_values, build_segments, data_states, effective_commands,
                                grid_speed, residuals, w_steady)
from rover_common.angles import wrap_pi
from gcs.ident.solvers import fit_starts, solve
from gcs.ident.transform import ParamTransform, from_value_bounds
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import SYSID_PARAMS, VehicleParams

from .preprocess import Prepared, prepare_log

__all__ = ["prepare", "free_spec", "fit", "FitResult", "SegmentResiduals", "predict_segments",
           "predict_kstep", "KStep", "free_run", "FreeRun", "metrics", "data_states",
           "DEFAULT_SEGMENT_S", "SYSID_PARAMS"]

THESIS_INITIAL_GUESS = {"C_alpha": 27.7163, "C_sigma": 4.29394, "mu": 10.0,
                        "K_delta": 0.000835728, "K_omega": 0.1416, "tau_delta": 0.00249688,
                        "tau_omega": 1.81983}
"""Thesis Table 4.1 initial guesses (PWM units)."""
THESIS_RANGE = {"mu": (0.0, 10.0)}
"""Table 4.1 ranges narrower than [0, inf]; reported as a flag, not imposed (a rover with more
drag than 10 kg/m exists, and a bound the truth lies outside of biases every other value)."""
PROFILE_CHECK = ("tau_delta", "delay_s", "rate_rad_s", "deadband_us")
"""Parameters whose error bar is also checked by a one-sided profile back to the initial
value (see `fit`)."""
TAU_DELTA_MAX_S = 0.02
"""Upper bound of the steering time constant in the default specification (s)."""
TAU_DELTA_STEP_FRACTION = 1.0
"""`fit` bounds a free tau_delta to this fraction of the model step."""
DEFAULT_SEGMENT_S = 2.5
"""Multiple-shooting segment length (s): long enough to carry the slow (speed) dynamics
(tau_omega is about 1 s) with few start unknowns, short enough that a slightly wrong model
does not diverge; longer segments make the cost far more curved (many more iterations)."""
PARAM_PRIOR_LOG_STD = {"tau_delta": math.log(2.0)}
"""Weak log-normal priors (std of the natural log) centred on the initial value, for
parameters the data usually cannot pin: a 1-3 ms servo lag is invisible at 50 Hz, and
unconstrained it wanders along a flat valley (up to its bound) dragging C_alpha with it.
Data that do see the lag override the prior; the report lists every prior used
(`FitResult.info["priors"]`), and the profile-likelihood intervals leave the priors out."""
REWEIGHT_RATIO = 1.5
"""Channels are re-weighted when the robust residual std exceeds this multiple of the noise."""
CI_LEVEL = 0.95
SECOND_START_GAIN = 0.02
"""A fit from the profile's values replaces a suspect fit from the initial guesses when its
nrmse is lower by more than this fraction (closer, both found one basin)."""

FreeSpec = dict  # name -> (init, lo, hi)


def prepare(log, params: Optional[VehicleParams] = None, dt_s: Optional[float] = None) -> Prepared:
    """Pre-process a `PoseLog` (see `gcs.sysid.preprocess`). `params` is accepted for API
    symmetry (the cleaning does not depend on the model)."""
    return prepare_log(log, dt_s=dt_s)


# --- parameter specifications ------------------------------------------------------------------

def _effect_default(name: str, params: VehicleParams) -> tuple[float, float, float]:
    norm = params.input_units == "normalized"
    return {
        "delay_s": (0.02, 0.0, 0.5),
        "rate_rad_s": (5.0, 0.05, 200.0),
        "delta_max_rad": (0.5, 0.02, 1.5),
        "offset_rad": (0.0, -0.3, 0.3),
        "deadband_us": ((0.05, 0.0, 0.5) if norm else (10.0, 0.0, 200.0)),
        "rate_per_s": (1e-3, 0.0, 0.05),
        "force_max_n": (2.0, 0.01, 200.0),
        "forward_m": (0.0, -0.5, 0.5),
        "left_m": (0.0, -0.5, 0.5),
    }[name]


def _profile_start(free: FreeSpec, params: VehicleParams, effects: Effects) -> Optional[FreeSpec]:
    """The free parameters of `free` as `free_spec` starts them from the profile's values, or
    None when `free` already starts there (every initial value within 5 %)."""
    try:
        alt = free_spec(list(free), params, effects, thesis_guess=False)
    except ValueError:
        return None
    same = all(free[n][0] > 0 and abs(math.log(alt[n][0] / free[n][0])) <= math.log(1.05)
               if alt[n][0] > 0 else alt[n][0] == free[n][0] for n in free)
    return None if same else alt


def _suspect(res: FitResult) -> str:
    """Why a fit may sit in a wrong basin ("" when nothing): the parameters it pinned on a
    bound (the solver's iteration limit alone is no sign: a short budget ends most fits)."""
    return ", ".join(sorted(n for n, fl in res.flags.items()
                            if {"at_lower_bound", "at_upper_bound"} & set(fl)))


def free_spec(names, params: VehicleParams, effects: Effects = NO_EFFECTS,
              thesis_guess: bool = True) -> FreeSpec:
    """Initial values and bounds for the named `VehicleParams`/`Effects` fields.

    Vehicle parameters: the thesis Table 4.1 initial guesses for PWM profiles (when
    `thesis_guess`), else the profile's values; bounds [init/1000, init*1000] (log space).
    Effects: their current value if non-zero, else a small typical value; physical bounds.
    """
    out: FreeSpec = {}
    for n in names:
        if n in VEHICLE_FIELDS:
            v = float(getattr(params, n))
            if thesis_guess and params.input_units == "pwm" and n in THESIS_INITIAL_GUESS:
                v = THESIS_INITIAL_GUESS[n]
            if v <= 0:
                raise ValueError(f"free parameter '{n}': needs a positive initial value")
            lo, hi = v / 1000.0, v * 1000.0
            if n == "C_alpha":
                hi = min(hi, 40.0 * params.m)   # stiffer tyres only cost substeps
            if n == "tau_delta":
                # beyond ~one 50 Hz step a steering lag is a delay (the latency effect), and
                # the 1-ms thesis value is invisible: bounded so the report says "at bound"
                hi = min(hi, TAU_DELTA_MAX_S)
                v = min(v, 0.5 * hi)
            out[n] = (v, lo, hi)
        elif n in EFFECT_FIELDS:
            init, lo, hi = _effect_default(n, params)
            cur = float(getattr(effects, n))
            if cur != 0:
                init = min(max(cur, lo), hi)
            out[n] = (init, lo, hi)
        else:
            raise ValueError(f"unknown parameter '{n}' (not a VehicleParams or Effects field)")
    return out


def transforms(free: FreeSpec) -> list[ParamTransform]:
    """Solver coordinates of the free parameters: batchable vehicle fields first (the
    Jacobian stacks them in one simulation), then the others."""
    trs = []
    for n, (init, lo, hi) in free.items():
        group = "vehicle" if n in VEHICLE_FIELDS else "effect" if n in EFFECT_FIELDS else None
        if group is None:
            raise ValueError(f"unknown parameter '{n}'")
        trs.append(from_value_bounds(n, float(init), float(lo), float(hi), group))
    bat = [t for t in trs if t.group == "vehicle" and t.name in BATCHABLE_FIELDS]
    return bat + [t for t in trs if t not in bat]


def _bound_tau_delta(free: FreeSpec, dt_s: float) -> FreeSpec:
    """A steering lag longer than a fraction of the model step trades off against the tyre
    and speed parameters (a false optimum near 15 ms at 50 Hz); lags that long are the latency
    effect's business and shorter ones are invisible, so the fit ends at the bound and the
    report says so."""
    if "tau_delta" not in free or free["tau_delta"][2] <= TAU_DELTA_STEP_FRACTION * dt_s:
        return free
    init, lo, hi = free["tau_delta"]
    hi = TAU_DELTA_STEP_FRACTION * dt_s
    lo = min(lo, 0.1 * hi)
    return {**free, "tau_delta": (min(max(init, lo), 0.5 * hi), lo, hi)}


# --- results -----------------------------------------------------------------------------------

@dataclass
class SegmentResiduals:
    t: np.ndarray
    seg: np.ndarray
    meas: np.ndarray
    pred: np.ndarray
    resid: np.ndarray


@dataclass
class FitResult:
    params: VehicleParams
    effects: Effects
    values: dict
    stderr: dict
    corr: tuple
    flags: dict
    cost: float
    residuals: SegmentResiduals
    metrics: dict
    x0: np.ndarray
    seg_t0: np.ndarray
    nfev: int
    success: bool
    message: str
    info: dict = field(default_factory=dict)
    intervals: dict = field(default_factory=dict)


def metrics(resid: np.ndarray, meas: np.ndarray) -> dict:
    """rmse_xy (Euclidean, m), rmse_yaw (rad), nrmse_pct (mean over x, y, yaw of rmse/std)."""
    resid = np.asarray(resid, float)
    ok = np.all(np.isfinite(resid), axis=1)
    r, mz = resid[ok], np.asarray(meas)[ok]
    if r.shape[0] == 0:
        return {"rmse_xy": math.nan, "rmse_yaw": math.nan, "nrmse_pct": math.nan, "n": 0}
    rm = np.sqrt(np.mean(r ** 2, axis=0))
    sd = np.maximum(np.std(mz, axis=0), 1e-9)
    return {"rmse_xy": float(np.sqrt(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2))),
            "rmse_yaw": float(rm[2]), "nrmse_pct": float(100 * np.mean(rm / sd)),
            "n": int(r.shape[0])}


def acf_factor(z: np.ndarray, seg: np.ndarray, max_lag: int = 50) -> float:
    """Long-run variance factor 1 + 2 sum (1 - k/(L+1)) rho_k of the residual series
    (pooled over segments and channels, Bartlett weights); 1 for white residuals."""
    num = np.zeros(max_lag + 1)
    den = 0.0
    for s in np.unique(seg):
        zs = z[seg == s]
        if zs.shape[0] < 4:
            continue
        zs = zs - zs.mean(axis=0)
        den += float(np.sum(zs * zs))
        for k in range(0, min(max_lag, zs.shape[0] - 1) + 1):
            num[k] += float(np.sum(zs[k:] * zs[:zs.shape[0] - k]))
    if den <= 0:
        return 1.0
    rho = num / den
    L = max_lag
    f = 1.0 + 2.0 * sum((1 - k / (L + 1)) * rho[k] for k in range(1, L + 1))
    return float(max(f, 1.0))


# --- the fit -----------------------------------------------------------------------------------

def _param_priors(trs, free: FreeSpec, priors: Optional[dict]):
    """(G,) prior precisions in z and the report of the priors used."""
    prec = np.zeros(len(trs))
    used = {}
    for i, t in enumerate(trs):
        sd = (PARAM_PRIOR_LOG_STD if priors is None else priors).get(t.name)
        if sd is not None and t.log and sd > 0:
            prec[i] = 1.0 / sd ** 2
            used[t.name] = {"centre": float(free[t.name][0]), "log_std": float(sd)}
    return prec, used


def _covariance(pb: ShootingProblem, res):
    """Linearised covariance of the parameters at the fit (Schur complement of the block-
    diagonal start unknowns, robust weights) and the remaining Gauss-Newton step.

    Returns (cov_z (G, G), sd_z (G,) widened by the remaining step, gn (G,), sigma2, acf)."""
    G, M = pb.G, pb.M
    J = pb.jac(res.x)
    zr = res.fun
    wts = pb.weights(zr)
    Jw = scipy.sparse.diags(np.sqrt(wts)) @ J
    H = (Jw.T @ Jw).toarray()
    H += np.diag(pb.prec)
    dof = max(zr.size - res.x.size, 1)
    sigma2 = float(np.sum(wts * zr * zr) / dof)
    acf = acf_factor(zr.reshape(M, 3), pb.sg.m_seg)
    if not G:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), sigma2, acf
    # a direction the data do not constrain gives a huge (not a dropped) variance
    dH = np.maximum(np.diag(H), 1e-300)
    Dn = 1.0 / np.sqrt(dH)
    Hn = H * np.outer(Dn, Dn)
    ev, V = np.linalg.eigh(Hn)
    ev = np.maximum(ev, 1e-14 * max(ev.max(), 1e-300))
    inv = ((V / ev) @ V.T) * np.outer(Dn, Dn)
    cov_z = inv[:G, :G] * sigma2 * acf
    sd_z = np.sqrt(np.maximum(np.diag(cov_z), 0))
    sd_z[np.diag(H)[:G] <= 0] = np.inf
    # distance to the optimum that remains: the undamped Gauss-Newton step. Where the
    # optimizer stopped short (a long, curved valley), it is added to the error bar instead
    # of reporting a precision the fit has not reached.
    b_c = np.asarray(J.T @ (wts * zr)).ravel()
    b_c += pb.prec * (res.x - pb.prior_mean)
    gn = -(inv @ b_c)[:G]
    return cov_z, sd_z, gn, sigma2, acf


def _flags(trs, z, values, sd_z, sd_w, gn, stderr) -> dict:
    """Reasons to distrust each value; sd_z: linearised std, sd_w: widened by the step gn."""
    flags = {}
    short = np.abs(gn) > sd_z
    sd_z = sd_w
    for i, t in enumerate(trs):
        v = values[t.name]
        fl = []
        b_lo, b_hi = t.bounds()
        if np.isfinite(b_lo) and z[i] - b_lo < 1e-3 * max(1, abs(b_lo)):
            fl.append("at_lower_bound")
        if np.isfinite(b_hi) and b_hi - z[i] < 1e-3 * max(1, abs(b_hi)):
            fl.append("at_upper_bound")
        if any(f.startswith("at_") for f in fl):
            # the linearised error bar means nothing on a bound: the data do not pin it
            stderr[t.name] = math.inf
        rel = sd_z[i] if t.log else (sd_z[i] / abs(v) if v != 0 else np.inf)
        if not np.isfinite(stderr[t.name]):
            rel = np.inf
        if short[i]:
            fl.append("not_converged")
        if not np.isfinite(sd_z[i]) or rel > 1.0:
            fl.append("not_identifiable")
        elif rel > 0.1:
            fl.append("large_stderr")
        if t.name in THESIS_RANGE and not THESIS_RANGE[t.name][0] <= v <= THESIS_RANGE[t.name][1]:
            fl.append("outside_thesis_range")
        if fl:
            flags[t.name] = fl
    return flags


def _profile_check(pb, res, z, free, stderr, flags, sigma2, acf) -> dict:
    """One-sided profile check of the weakly visible parameters: move one back to its
    initial value and re-fit only the segment starts; if the cost barely rises, the data do
    not pin it, whatever the local curvature says (a linearised error bar can be confidently
    wrong in a curved valley)."""
    G = pb.G
    profile = {}
    for i, t in enumerate(pb.trs):
        if t.name not in PROFILE_CHECK or not np.isfinite(stderr.get(t.name, np.inf)):
            continue
        z_alt = z.copy()
        z_alt[i] = t.z_of(free[t.name][0], clip=False)
        if abs(z_alt[i] - z[i]) < 1e-9:
            continue
        st_alt, r_alt = fit_starts(pb, z_alt, res.x[G:].copy(), iters=6)
        c_fit = pb.total_cost(res.x, res.fun)
        c_alt = pb.total_cost(np.concatenate([z_alt, st_alt]), r_alt)
        d_chi2 = (c_alt - c_fit) * pb.fs ** 2 / max(sigma2 * acf, 1e-12)
        profile[t.name] = {"at": float(free[t.name][0]), "delta_chi2": float(d_chi2)}
        if d_chi2 < 9.0:
            stderr[t.name] = math.inf
            fl = flags.setdefault(t.name, [])
            if "large_stderr" in fl:
                fl.remove("large_stderr")
            if "not_identifiable" not in fl:
                fl.append("not_identifiable")
            fl.append("profile_flat")
    return profile


def fit(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
        free: Optional[FreeSpec] = None, segment_s: float = DEFAULT_SEGMENT_S, loss: str = "soft_l1",
        f_scale: Optional[float] = None, progress: Optional[Callable[[str], None]] = None,
        max_nfev: int = 200, x0_states: Optional[np.ndarray] = None,
        reweight: bool = True, method: str = "lm", polish: int = 3,
        priors: Optional[dict] = None, intervals: bool = False,
        second_start: bool = True) -> FitResult:
    """Multiple-shooting gray-box fit; see the module docstring.

    A fit from initial values other than the profile's (the thesis guesses) that ends suspect
    (`_suspect`: a parameter on a bound) is tried again from the profile's values (`second_start`), and that fit kept when its nrmse
    is lower by more than `SECOND_START_GAIN` (`info["starts"]` records both): from the
    thesis guesses the solver can settle in a basin far from the truth, with tau_delta on its
    bound (an independent-simulator log of `tests/test_sysid_coverage.py`).

    Residuals are divided by the channel noise std (x, y, yaw); `f_scale` (in those units,
    default 3) sets where the robust loss leaves the quadratic regime. When the first pass
    leaves residuals well above the noise (model error), the channels are re-weighted by
    the robust residual std and the fit is repeated from there (`reweight`). `priors` maps
    free log-space parameter names to the std of a log-normal prior centred on the initial
    value (default `PARAM_PRIOR_LOG_STD`; ``{}`` for none). `intervals` adds the 95 %
    interval of every free parameter (`FitResult.intervals`; `rover-gcs sysid` asks for
    them; they cost a few profile fits per parameter).
    """
    def say(msg):
        if progress is not None:
            progress(msg)

    if free is None:
        free = free_spec(SYSID_PARAMS, params, effects)
    alt = _profile_start(free, params, effects) if second_start else None
    if alt is not None:
        kw = dict(segment_s=segment_s, loss=loss, f_scale=f_scale, progress=progress, max_nfev=max_nfev,
                  x0_states=x0_states, reweight=reweight, method=method, polish=polish, priors=priors,
                  intervals=intervals, second_start=False)
        first = fit(prep, params, effects, free=free, **kw)
        why = _suspect(first)
        if not why:
            return first
        say(f"  the fit from the initial guesses ends on a bound ({why}): fitting again from the profile's values")
        second = fit(prep, params, effects, free=alt, **kw)
        n1, n2 = (r.metrics.get("nrmse_pct", math.inf) for r in (first, second))
        # within SECOND_START_GAIN both found one basin: the first fit stands
        best = second if n2 < (1.0 - SECOND_START_GAIN) * n1 else first
        best.info["starts"] = [{"start": name, "nrmse_pct": r.metrics.get("nrmse_pct"), "cost": r.cost,
                                "suspect": _suspect(r) or None, "kept": r is best}
                               for name, r in (("initial guesses", first), ("profile", second))]
        say(f"  kept the fit from the {'profile' if best is second else 'initial guesses'} "
            f"(nrmse {first.metrics.get('nrmse_pct', math.nan):.2f} % from the guesses, "
            f"{second.metrics.get('nrmse_pct', math.nan):.2f} % from the profile)")
        return best
    free = _bound_tau_delta(free, prep.dt_s)
    trs = transforms(free)
    G = len(trs)
    z0 = np.array([t.z_of(free[t.name][0], clip=False) for t in trs], float)
    p_init, e_init = apply_values(params, effects, trs, z0)
    sg = build_segments(prep, segment_s, throttle_trim=float(params.throttle_trim))
    xs0 = data_states(prep, sg.starts, effects=e_init) if x0_states is None else x0_states
    fs = 3.0 if f_scale is None else float(f_scale)
    param_prec, priors_used = _param_priors(trs, free, priors)
    pb = ShootingProblem(sg, params, effects, trs, z0, xs0, get_loss(loss), fs, param_prec)
    S, M = pb.S, pb.M
    say(f"  fitting {G} parameters + {pb.n_st} segment start unknowns ({S} segments) on "
        f"{M} samples")
    if G == 0:
        st, r = fit_starts(pb, pb.th0[:G], pb.th0[G:].copy(), iters=20)
        res = scipy.optimize.OptimizeResult(
            x=np.concatenate([pb.th0[:G], st]), fun=r, cost=0.5 * float(np.sum(pb.rho(r))),
            success=True, message="segment starts only")
    else:
        st, _ = fit_starts(pb, pb.th0[:G], pb.th0[G:].copy(), iters=4)
        res = solve(pb, np.concatenate([pb.th0[:G], st]), method, max_nfev, polish, say)
    reweighted = False
    if reweight and G:
        r = res.fun.reshape(M, 3) * sg.sigma
        rob = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
        if np.any(rob > REWEIGHT_RATIO * sg.sigma):
            say("  residuals well above the noise level: re-weighting the channels and refining")
            sg.sigma = np.maximum(rob, sg.sigma)
            res = solve(pb, res.x, method, max_nfev, polish, say)
            reweighted = True
    z, xs, wv = pb.unpack(res.x)
    p_fit, e_fit = pb.models(z)
    at_fit = pb.cached(res.x)
    cov_z, sd_z, gn, sigma2, acf = _covariance(pb, res)
    names = [t.name for t in trs]
    values = {t.name: float(t.value(zi)) for t, zi in zip(trs, z)}
    stderr, flags, profile, ci = {}, {}, {}, {}
    corr = np.zeros((G, G))
    if G:
        sd_w = np.sqrt(sd_z ** 2 + gn ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov_z / np.outer(sd_w, sd_w)
        corr[~np.isfinite(corr)] = np.nan
        for i, t in enumerate(trs):
            v = values[t.name]
            stderr[t.name] = float(abs(v) * sd_w[i]) if t.log else float(sd_w[i])
        flags = _flags(trs, z, values, sd_z, sd_w, gn, stderr)
        profile = _profile_check(pb, res, z, free, stderr, flags, sigma2, acf)
        if intervals:
            say(f"  profile-likelihood {CI_LEVEL:.0%} intervals of {G} parameters")
            # from the fit plus its remaining Gauss-Newton step: the best point known
            prof = profile_intervals(pb, res.x, sd_w, cov_z, sigma2 * acf, CI_LEVEL, say=say)
            for i, t in enumerate(trs):
                # the union with the linearised interval in z (widened by the remaining
                # Gauss-Newton step): a profile point from a few iterations can only
                # overestimate the profile cost, so the profile may widen an interval, never
                # narrow it
                lo_z, hi_z, _ = prof[i]
                half = 1.96 * sd_w[i] if np.isfinite(sd_w[i]) and np.isfinite(stderr[t.name]) \
                    else math.inf
                lo_z = max(min(lo_z, z[i] - half), t.lo)
                hi_z = min(max(hi_z, z[i] + half), t.hi)
                ci[t.name] = (float(t.value(lo_z)), float(t.value(hi_z)))
                if "at_lower_bound" in flags.get(t.name, ()):
                    ci[t.name] = (float(t.value(t.lo)), ci[t.name][1])
                if "at_upper_bound" in flags.get(t.name, ()):
                    ci[t.name] = (ci[t.name][0], float(t.value(t.hi)))
            profile_ci = {trs[i].name: prof[i][2] for i in prof}
        else:
            profile_ci = {}
    else:
        profile_ci = {}
    pred = at_fit[5] if at_fit is not None else pb.predict(res.x)
    meas = prep.pose_meas[sg.m_idx]
    rr = residuals(sg, pred)
    sres = SegmentResiduals(prep.t_meas[sg.m_idx], sg.m_seg, meas, pred, rr)
    x0_full = np.zeros((S, 8))
    x0_full[:, :6] = xs
    ue, eff = effective_commands(prep, p_fit, e_fit)
    w_h, st_h = actuator_history(ue, eff, p_fit, prep.dt_s, float(w_steady(sg.vx_start, p_fit)),
                                 sg.starts)
    x0_full[:, 6] = np.where(sg.w_free, wv, w_h)
    x0_full[:, 7] = st_h
    return FitResult(p_fit, e_fit, values, stderr, (names, corr), flags, float(res.cost), sres,
                     metrics(rr, meas), x0_full, prep.t_grid[sg.starts], int(pb.nfev),
                     bool(res.success), str(res.message),
                     {"segments": int(S), "segment_s": float(segment_s), "w_free": int(pb.nw),
                      "sigma_residual_scale": sg.sigma.tolist(), "acf_factor": acf,
                      "residual_variance_factor": sigma2, "reweighted": reweighted,
                      "remaining_gn_step": {t.name: float(g) for t, g in zip(trs, gn)},
                      "profile_check": profile, "priors": priors_used,
                      "intervals_method": ("profile likelihood (priors left out), joined with the "
                                           "linearised interval in solver coordinates") if ci else None,
                      "interval_level": CI_LEVEL, "interval_profile": profile_ci,
                      "njev": int(pb.njev), "loss": loss, "f_scale": fs, "method": method,
                      "initial": {n: float(free[n][0]) for n in names},
                      "bounds": {n: [float(free[n][1]), float(free[n][2])] for n in names}},
                     ci)


def predict_segments(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
                     segment_s: float = DEFAULT_SEGMENT_S, **kw) -> FitResult:
    """Score fixed parameters by multiple shooting: only the segment starts are fitted."""
    return fit(prep, params, effects, free={}, segment_s=segment_s, reweight=False,
               intervals=False, **kw)


# --- k-step-ahead and free run -----------------------------------------------------------------

@dataclass
class KStep:
    horizon_s: float
    t0: np.ndarray
    lag_s: np.ndarray
    t: np.ndarray
    resid: np.ndarray
    rmse_xy: float
    rmse_yaw: float
    rmse_xy_by_lag: list


def _open_loop(prep: Prepared, params, effects, starts, n_steps, xs, w_start=None):
    """Simulate from grid indices `starts` with free states xs (S, 6) (`gcs.ident.predict`,
    the substeps per window at its slowest data speed); returns grid poses (S, n+1, 3)."""
    starts = np.asarray(starts, int)
    w0 = float(w_steady(xs[0, 3], params)) if w_start is None else w_start
    v_min = window_min_speed(grid_speed(prep), starts, n_steps)
    return predict_windows(prep.t_grid, prep.u_grid, prep.dt_s, params, EffectSet.of(effects),
                           starts, n_steps, np.asarray(xs, float)[None], np.array([w0]),
                           v_min=v_min)[0]


def _at_stamps(prep, starts, n_steps, pose_grid, t_lo=None):
    """Interpolate (S, n+1, 3) grid poses to the measurement stamps inside each window."""
    dt = prep.dt_s
    out_t, out_r, out_lag, out_s = [], [], [], []
    for s, k0 in enumerate(starts):
        t0 = prep.t_grid[k0]
        a, b = np.searchsorted(prep.t_meas, [t0, t0 + n_steps * dt + 1e-9])
        if b <= a:
            continue
        tt = prep.t_meas[a:b]
        tau = (tt - t0) / dt
        k = np.minimum(np.floor(tau).astype(int), n_steps - 1)
        lam = (tau - k)[:, None]
        pred = (1 - lam) * pose_grid[s, k] + lam * pose_grid[s, k + 1]
        r = prep.pose_meas[a:b] - pred
        r[:, 2] = wrap_pi(r[:, 2])
        r = np.where(np.isfinite(r) & (np.abs(r) < DIVERGED_M), r, DIVERGED_M)
        out_t.append(tt)
        out_r.append(r)
        out_lag.append(tt - t0)
        out_s.append(np.full(tt.size, s))
    if not out_t:
        z = np.zeros((0, 3))
        return np.zeros(0), z, np.zeros(0), np.zeros(0, int)
    return np.concatenate(out_t), np.concatenate(out_r), np.concatenate(out_lag), \
        np.concatenate(out_s)


def predict_kstep(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
                  horizon_s: float = 1.0, stride_s: Optional[float] = None) -> KStep:
    """k-step-ahead prediction error over `horizon_s` from start states taken from the data."""
    dt = prep.dt_s
    n = max(1, int(round(horizon_s / dt)))
    stride = max(1, int(round((stride_s or horizon_s / 2) / dt)))
    nk = len(prep.t_grid)
    cand = np.arange(0, max(nk - n, 1), stride)
    # a window must not contain a gap (unknown commands)
    gap_cum = np.concatenate([[0], np.cumsum(prep.gap_after)])
    ok = (gap_cum[np.minimum(cand + n + 1, nk)] - gap_cum[cand]) == 0
    starts = cand[ok]
    if starts.size == 0:
        return KStep(horizon_s, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)),
                     math.nan, math.nan, [])
    xs = data_states(prep, starts, effects=effects)
    pose = _open_loop(prep, params, effects, starts, n, xs)
    t, r, lag, _ = _at_stamps(prep, starts, n, pose)
    m = metrics(r, np.zeros_like(r) + 1)
    bins = np.linspace(0, horizon_s, 6)
    by = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (lag > lo) & (lag <= hi + 1e-9)
        if sel.any():
            by.append((float(hi), float(np.sqrt(np.mean(r[sel, 0] ** 2 + r[sel, 1] ** 2)))))
    return KStep(horizon_s, prep.t_grid[starts], lag, t, r, m["rmse_xy"], m["rmse_yaw"], by)


@dataclass
class FreeRun:
    t_grid: np.ndarray
    pose_grid: np.ndarray
    t: np.ndarray
    resid: np.ndarray
    rmse_xy: float
    rmse_yaw: float
    nrmse_pct: float


FREE_RUN_PICK_S = 2.5
"""`free_run` picks its start state by the open-loop error over the log's first seconds."""


def free_run(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
             x0: Optional[np.ndarray] = None, candidates: tuple = ()) -> FreeRun:
    """Open-loop run over the whole log from x0 (6 free states). Default: of the data-derived
    state, the same at rest, and any `candidates` (e.g. the first segment's fitted state), the
    one whose open-loop run best fits the first `FREE_RUN_PICK_S`: a local regression at the
    log's first sample has its largest error at that edge, and a 0.2 m/s it invents at
    standstill sends a 60 s run metres off."""
    nk = len(prep.t_grid)
    if x0 is None:
        xd = data_states(prep, [0], effects=effects)[0]
        cands = [xd, np.concatenate([xd[:3], np.zeros(3)])] + \
            [np.asarray(c, float)[:6] for c in candidates]
        n_pick = max(1, min(nk - 1, int(round(FREE_RUN_PICK_S / prep.dt_s))))
        errs = []
        for c in cands:
            pose = _open_loop(prep, params, effects, np.array([0]), n_pick, c[None])
            r = _at_stamps(prep, np.array([0]), n_pick, pose)[1]
            errs.append(float(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2)) if r.size else math.inf)
        xs = cands[int(np.argmin(errs))][None]
    else:
        xs = np.asarray(x0, float)[None, :6]
    pose = _open_loop(prep, params, effects, np.array([0]), nk - 1, xs)
    t, r, _, _ = _at_stamps(prep, np.array([0]), nk - 1, pose)
    meas = prep.pose_meas[np.searchsorted(prep.t_meas, t)]
    m = metrics(r, meas)
    return FreeRun(prep.t_grid, pose[0], t, r, m["rmse_xy"], m["rmse_yaw"], m["nrmse_pct"])
