"""Gray-box fitting of nominal + effect parameters on k-step prediction windows.

scipy's TRF (`gcs.ident.solvers.least_squares_trf`, bounds) over normalised parameters z
(`gcs.ident.transform`); the Jacobian is a forward
difference computed as ONE batched simulation of all perturbed parameter sets (nominal
parameters are batched inside `VehicleParams`; the structural effect parameters each add one
group, see `model.predict_windows`). Residuals are the position errors and the yaw error
weighted by `YAW_WEIGHT_M` (metres per radian), divided by `RESID_SCALE_M`, plus a weak prior
pulling the nominal parameters toward the warm start (keeps non-identifiable directions put).
Standard errors are cluster-robust (`cluster_covariance`): a window's residuals and those of
the windows it overlaps are not independent, blocks of one window length nearly are.

This is the diagnosis's own fitter (the sysid package fits the nominal model; this one fits
nominal + effect parameters warm-started from a nominal fit, on the short windows the
diagnosis scores, and is cheap enough to run for the whole catalogue).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rover_common.angles import wrap_pi
from gcs.ident.solvers import least_squares_trf
from gcs.ident.transform import ParamTransform
from rover_model.dynamics_ref import G_MPS2
from rover_model.vehicle import VehicleParams

from .data import GridLog
from .model import EFFECT_INTERNAL, HELD_INTERNAL, predict_windows

YAW_WEIGHT_M = 0.3
RESID_SCALE_M = 0.005
PRIOR_WEIGHT = 1.0
WHEEL_PRIOR = 2e-6
"""Prior on the burn-in's wheel-speed offset (m^2 of residual per (rad/s)^2) after a command
record gap: sigma_pose^2 / sigma_offset^2 with about 2 rad/s at 3 mm pose noise (the error a
switch at the gap's middle leaves after a 0.5 s gap). 1 s of burn-in sees the offset poorly:
a weaker prior lets it take up noise, and even a perfect model then predicts worse."""
BOUND_TOL = 1e-4
"""A fitted parameter within this share of its search range of a bound is at the bound."""
KNOWN_MIN_FRAC = 0.5
"""A window needs a command record over at least this share of its horizon."""


ParamSpec = ParamTransform
"""How one fitted parameter maps to z: value = ref*exp(z) (log) or ref*z (lin)."""


TAU_DELTA_SPAN = 30.0
"""Factor around the profile's `tau_delta` the diagnosis lets the nominal fit move it. 150 let
a free first-order lag absorb a 0.11 s latency of an independent log (found at 0.107 s with
30); 5 made the live no-effect drill (SITL + GCS) select a steering rate limit for the live
loop's own command lag (30: nothing selected, the lag stays in `tau_delta`, at this bound)."""


def nominal_specs(params: VehicleParams, names) -> list[ParamSpec]:
    """Log-parameterised nominal parameters around the profile values."""
    # tau_delta stays within a factor TAU_DELTA_SPAN of the profile: a steering lag far beyond
    # the profile's is what latency and steering_rate_limit model, and a free first-order lag
    # absorbs a pure delay of about its own length (equal-area responses: the paths differ by
    # about a millimetre), which hid a 0.11 s latency completely
    wide = {"tau_delta": (-math.log(TAU_DELTA_SPAN), math.log(TAU_DELTA_SPAN)),
            "tau_omega": (math.log(0.1), math.log(5.0))}
    out = []
    for n in names:
        ref = float(getattr(params, n))
        lo, hi = wide.get(n, (math.log(0.2), math.log(5.0)))
        out.append(ParamSpec(n, "log", ref, lo, hi, 0.01))
    return out


def effect_specs(params: VehicleParams, names) -> list[ParamSpec]:
    """Internal effect parameters (see `model.EFFECT_INTERNAL`), scaled to O(1)."""
    thr_span = float(params.throttle_max - params.throttle_trim)
    w = params.m * G_MPS2 / params.wheelbase
    load_f, load_r = w * params.l_r, w * params.l_f   # static axle loads (N)
    table = {
        "delay_s": ParamSpec("delay_s", "lin", 0.1, 0.0, 4.0, 0.03),
        "inv_rate": ParamSpec("inv_rate", "lin", 1.0, 0.0, 4.0, 0.03),
        "inv_dmax": ParamSpec("inv_dmax", "lin", 10.0, 0.0, 1.0, 0.01),
        "offset_rad": ParamSpec("offset_rad", "lin", 0.05, -4.0, 4.0, 0.01),
        "deadband": ParamSpec("deadband", "lin", 0.1 * thr_span, 0.0, 4.0, 0.02),
        "sag_per_s": ParamSpec("sag_per_s", "lin", 0.001, 0.0, 10.0, 0.05),
        # lateral forces scale with C_alpha (N/rad): F_max >= 0.0025 C_alpha (0.013 N here)
        "inv_fmax": ParamSpec("inv_fmax", "lin", 1.0 / (0.02 * params.C_alpha), 0.0, 8.0, 0.03),
        "forward_m": ParamSpec("forward_m", "lin", 0.05, -6.0, 6.0, 0.01),
        "left_m": ParamSpec("left_m", "lin", 0.05, -6.0, 6.0, 0.01),
        "inv_left": ParamSpec("inv_left", "lin", 10.0, 0.0, 1.0, 0.01),
        "inv_right": ParamSpec("inv_right", "lin", 10.0, 0.0, 1.0, 0.01),
        "trim_offset_rad": ParamSpec("trim_offset_rad", "lin", 0.05, -4.0, 4.0, 0.01),
        # peak forces mu * F_z scale with C_alpha like the force cap's: D >= 0.0025 C_alpha
        "inv_mu_front": ParamSpec("inv_mu_front", "lin", load_f / (0.02 * params.C_alpha), 0.0, 8.0, 0.03),
        "inv_mu_rear": ParamSpec("inv_mu_rear", "lin", load_r / (0.02 * params.C_alpha), 0.0, 8.0, 0.03),
        "lag_s": ParamSpec("lag_s", "lin", 0.1, 0.0, 4.0, 0.03),
        "inv_vfree": ParamSpec("inv_vfree", "lin", 1.0, 0.0, 10.0, 0.03),
        # early stamps only: a late pose stream is a latency on a log (the diagnosis names it so)
        "pose_lag_s": ParamSpec("pose_lag_s", "lin", 0.05, -4.0, 0.0, 0.02),
        # rolling friction scales with the weight: up to 0.5 m g (within the stability bound of
        # `dynamics_ref.RESIST_SIGN_MPS`)
        "force_n": ParamSpec("force_n", "lin", 0.1 * params.m * G_MPS2, 0.0, 5.0, 0.03),
        # the motor's force per throttle unit around the slip force at full throttle
        "gain_n_per_unit": ParamSpec("gain_n_per_unit", "lin", params.C_sigma / thr_span, 0.0, 20.0, 0.02),
        # the steered wheels' drag per radian scales with the weight: up to m g per rad
        "steer_drag": ParamSpec("steer_drag", "lin", 0.1 * params.m * G_MPS2, 0.0, 10.0, 0.03),
        # a viscous friction up to 5 m N s/m (alone, a speed decay rate of 5 1/s)
        "viscous": ParamSpec("viscous", "lin", 0.5 * params.m, 0.0, 10.0, 0.03),
        "rear_bias": ParamSpec("rear_bias", "lin", 0.1, -8.0, 8.0, 0.02),
    }
    return [table[n] for n in names]


@dataclass
class Windows:
    """Prediction windows of a log: start indices (S,) and horizon K steps."""

    g: GridLog
    starts: np.ndarray
    k_steps: int
    x0: np.ndarray | None = None
    """Optional (S, 6) model (CoG) body states at the starts (default: the data-derived ones)."""
    nb: int = 0
    """With x0: the first `nb` steps are the burn-in the start state was estimated from; the fit
    re-estimates the start state for every parameter set (linearised, see `_Problem`)."""
    free_wheel: np.ndarray | None = None
    """With a 7-column x0: (S,) whether the wheel-speed offset is re-estimated too
    (`core.wheel_in_doubt`); elsewhere it stays at its value."""

    def predict(self, base: VehicleParams, vals: dict, b: int) -> np.ndarray:
        x0 = None if self.x0 is None else np.broadcast_to(self.x0[None], (b,) + self.x0.shape)
        return predict_windows(base, vals, self.g, self.starts, self.k_steps, x0=x0)

    def measured(self) -> np.ndarray:
        """(S, K+1, 3) measured poses; NaN where unmeasured and, with a command record gap in
        the window (`GridLog.u_known`), after the gap starts (the prediction there rests on
        commands nobody recorded)."""
        return measured_poses(self.g, self.starts, self.k_steps)


def measured_poses(g: GridLog, starts: np.ndarray, k_steps: int) -> np.ndarray:
    """`Windows.measured` for windows at `starts` of `k_steps`."""
    idx = starts[:, None] + np.arange(k_steps + 1)[None, :]
    meas = g.pose[np.minimum(idx, len(g) - 1)].copy()
    if g.u_known is not None:
        # pose j+1 depends on the command of step j
        unknown = np.concatenate([[False], ~g.u_known])
        cut = np.cumsum(unknown[np.minimum(idx, len(g) - 1)], axis=1) > 0
        meas[cut] = np.nan
    return meas


def make_windows(g: GridLog, horizon_s: float, stride_s: float, blocks=None,
                 min_valid: float = 0.6, state_reach: int | None = 0, known_steps: int | None = None) -> Windows:
    """Windows of `horizon_s` every `stride_s` whose start state is known (a data-derived
    state within `state_reach` steps of the start; None: no check, the caller estimates it);
    with `blocks` (list of (t0, t1)) a window must lie inside one block; commands must be
    recorded over its first `known_steps` steps (default `KNOWN_MIN_FRAC` of it; the rest of
    the window is masked after a record gap, `measured_poses`)."""
    k = max(1, int(round(horizon_s / g.dt)))
    stride = max(1, int(round(stride_s / g.dt)))
    n = len(g)
    cand = np.arange(0, n - k - 1, stride)
    ok = np.ones(cand.size, bool)
    if state_reach is not None:
        fin_est = np.isfinite(g.est).all(axis=1)
        near = np.zeros(cand.size, bool)
        for d in range(-state_reach, state_reach + 1):
            j = cand + d
            near |= (j >= 0) & (j < n) & fin_est[np.clip(j, 0, n - 1)]
        ok &= near
    fin = np.isfinite(g.pose).all(axis=1)
    frac = np.array([fin[s:s + k + 1].mean() for s in cand]) if cand.size else np.zeros(0)
    ok &= frac >= min_valid
    if g.u_known is not None:
        bad = np.concatenate([[0], np.cumsum(~g.u_known)])
        kk = known_steps if known_steps is not None else max(1, int(math.ceil(KNOWN_MIN_FRAC * k)))
        ok &= (bad[np.minimum(cand + kk, n)] - bad[cand]) == 0
    if blocks is not None:
        t0, t1 = g.t[cand], g.t[np.minimum(cand + k, n - 1)]
        inb = np.zeros(cand.size, bool)
        for a, b in blocks:
            inb |= (t0 >= a) & (t1 <= b)
        ok &= inb
    return Windows(g, cand[ok], k)


def window_errors(pred: np.ndarray, meas: np.ndarray) -> np.ndarray:
    """(..., S, K+1, 3) errors pred - meas with yaw wrapped; NaN where not measured."""
    e = pred - meas
    e[..., 2] = wrap_pi(e[..., 2])
    return e


@dataclass
class FitResult:
    values: dict[str, float]
    stderr: dict[str, float]
    cost: float
    nfev: int
    specs: list[ParamSpec] = field(default_factory=list)

    def at_bound(self) -> list[str]:
        """The fitted parameters at a bound of their search range (`at_bounds`): the fit found
        no optimum in them, so their values are the range's, not the data's."""
        z = np.array([s.z_of(self.values[s.name], clip=False) for s in self.specs])
        lo, hi = np.array([s.lo for s in self.specs]), np.array([s.hi for s in self.specs])
        return [s.name for s, b in zip(self.specs, at_bounds(z, lo, hi)) if b]


def at_bounds(z: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each coordinate of z is within `BOUND_TOL` of its search range's bound."""
    return (z - lo <= BOUND_TOL * (hi - lo)) | (hi - z <= BOUND_TOL * (hi - lo))


class _Problem:
    def __init__(self, base: VehicleParams, fixed: dict[str, float], specs: list[ParamSpec],
                 wins: list[Windows], z_prior: np.ndarray):
        self.base, self.fixed, self.specs, self.wins = base, dict(fixed), specs, wins
        self.meas = [w.measured() for w in wins]
        self.masks = [np.isfinite(m).all(axis=-1) for m in self.meas]
        self.z_prior = z_prior
        self.proj = [None] * len(wins)
        self.prior_idx = np.array([i for i, s in enumerate(specs) if s.kind == "log"], dtype=int)
        self._cache: dict[bytes, np.ndarray] = {}
        self.nsim = 0

    def set_projection(self, z: np.ndarray) -> None:
        """Start-state re-estimation for windows with a burn-in (variable projection).

        At the parameters z: J (S, M, n), the sensitivity of each window's scaled residuals to
        its n start states (six body states, and the wheel-speed offset where x0 has it and
        `free_wheel`). Every later residual r(p) is corrected by the Gauss-Newton step of the
        start state on the burn-in rows, r + J dx, dx = -(Jb'Jb)^-1 Jb' rb: the start
        state follows the parameters (to first order) instead of holding the parameters at the
        values it was estimated with."""
        vals = self.values_batch(z[None])
        h = 1e-3
        for i, w in enumerate(self.wins):
            if w.x0 is None or w.nb <= 0:
                continue
            n_x = w.x0.shape[-1]
            hs = np.array([h] * 6 + [10 * h] * (n_x - 6))
            xs = np.repeat(w.x0[None], n_x + 1, axis=0)
            for j in range(n_x):
                xs[j + 1, :, j] += hs[j]
            v7 = {k: np.repeat(a, n_x + 1) for k, a in vals.items()}
            pred = predict_windows(self.base, v7, w.g, w.starts, w.k_steps, x0=xs)
            e = self._scaled(pred, i)                       # (n_x+1, S, M)
            jac = np.moveaxis((e[1:] - e[0][None]) / hs[:, None, None], 0, -1)  # (S, M, n_x)
            mb = (w.nb + 1) * 3
            jb = jac[:, :mb]
            jtj = np.einsum("smi,smj->sij", jb, jb) + 1e-9 * np.eye(n_x)
            if n_x > 6:
                # the wheel-speed offset: held where not in doubt, else with the burn-in's prior
                held = np.ones(w.starts.size, bool) if w.free_wheel is None else ~w.free_wheel
                jac[held, :, 6:] = 0.0
                jb = jac[:, :mb]
                jtj = np.einsum("smi,smj->sij", jb, jb) + 1e-9 * np.eye(n_x)
                jtj[~held, 6, 6] += WHEEL_PRIOR / RESID_SCALE_M ** 2
            try:
                gain = np.linalg.solve(jtj, np.swapaxes(jb, 1, 2))   # (S, n_x, mb)
            except np.linalg.LinAlgError:
                continue
            self.proj[i] = (jac, gain, mb)

    def _scaled(self, pred, i):
        e = window_errors(pred, self.meas[i][None])
        e[..., 2] *= YAW_WEIGHT_M
        e = np.where(self.masks[i][None, ..., None], e, 0.0)
        return e.reshape(pred.shape[0], pred.shape[1], -1) / RESID_SCALE_M

    def clusters(self) -> np.ndarray:
        """A cluster label per residual row: one per block of a window set's windows whose
        starts fall in one window length (`window_clusters`); -1 for the prior rows."""
        labels, off = [], 0
        for w, m in zip(self.wins, self.meas):
            c = window_clusters(w.starts, w.k_steps)
            labels.append(np.repeat(c + off, m.shape[1] * 3))
            off += int(c.max()) + 1 if c.size else 0
        labels.append(np.full(self.prior_idx.size, -1))
        return np.concatenate(labels)

    def values_batch(self, zs: np.ndarray) -> dict[str, np.ndarray]:
        vals = {k: np.full(zs.shape[0], v) for k, v in self.fixed.items()}
        for i, s in enumerate(self.specs):
            vals[s.name] = s.value(zs[:, i])
        return vals

    def residuals_batch(self, zs: np.ndarray) -> np.ndarray:
        vals = self.values_batch(zs)
        outs = []
        for w, meas, mask in zip(self.wins, self.meas, self.masks):
            pred = w.predict(self.base, vals, zs.shape[0])
            self.nsim += 1
            i = len(outs)
            r = self._scaled(pred, i)                        # (B, S, M)
            if self.proj[i] is not None:
                jac, gain, mb = self.proj[i]
                dx = -np.einsum("sim,bsm->bsi", gain, r[..., :mb])
                r = r + np.einsum("smi,bsi->bsm", jac, dx)
            outs.append(r.reshape(zs.shape[0], -1))
        prior = PRIOR_WEIGHT * (zs[:, self.prior_idx] - self.z_prior[self.prior_idx])
        outs.append(prior)
        return np.concatenate(outs, axis=1)

    def fun(self, z):
        key = z.tobytes()
        if key not in self._cache:
            self._cache = {key: self.residuals_batch(z[None])[0]}
        return self._cache[key]

    def jac(self, z):
        steps = np.array([s.step for s in self.specs])
        hi = np.array([s.hi for s in self.specs])
        sign = np.where(z + steps > hi, -1.0, 1.0)
        zs = np.repeat(z[None], len(z) + 1, axis=0)
        zs[1:] += np.diag(sign * steps)
        r = self.residuals_batch(zs)
        self._cache = {z.tobytes(): r[0]}
        d = (r[1:] - r[0][None]) / (sign * steps)[:, None]
        # a step whose simulation diverges (a parameter set far from the data's model) has no
        # derivative: its parameter is held for this iteration (a zero column), the others go
        # on (the solver rejects a non-finite Jacobian, and shrinks its region at a non-finite
        # trial point itself); tests/test_diagnose_model.py guards it
        d[~np.isfinite(d).all(axis=1)] = 0.0
        return d.T


def window_clusters(starts: np.ndarray, k_steps: int) -> np.ndarray:
    """(S,) block labels of windows at `starts` (grid indices) of `k_steps`: one block per
    window length of start times. A window's errors accumulate along it and overlapping windows
    share data, so their residuals are not independent; blocks of a window length are (nearly)."""
    starts = np.asarray(starts, int)
    if starts.size == 0:
        return starts
    return (starts - starts.min()) // (k_steps + 1)


def cluster_covariance(jac: np.ndarray, resid: np.ndarray, cluster: np.ndarray) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of least-squares parameters at their optimum:
    (J'J)^+ (sum_c J_c' r_c r_c' J_c) (J'J)^+ G / (G - 1), G clusters. jac (m, n), resid (m,),
    cluster (m,) labels; rows labelled -1 (priors: no noise of their own) count in J'J only.
    Residuals correlated within a cluster widen it against s^2 (J'J)^-1, which takes every
    residual for an independent one (tests/test_diagnose_model.py checks its coverage)."""
    jac, resid, cluster = np.asarray(jac, float), np.asarray(resid, float), np.asarray(cluster)
    bread = np.linalg.pinv(jac.T @ jac)
    data = cluster >= 0
    labels, inv = np.unique(cluster[data], return_inverse=True)
    g = np.zeros((labels.size, jac.shape[1]))
    np.add.at(g, inv, jac[data] * resid[data, None])   # per cluster J_c' r_c
    n_c = labels.size
    meat = g.T @ g * (n_c / (n_c - 1) if n_c > 1 else 1.0)
    return bread @ meat @ bread


def fit(base: VehicleParams, specs: list[ParamSpec], wins: list[Windows], start: dict[str, float],
        fixed: dict[str, float] | None = None, max_nfev: int = 12) -> FitResult:
    """Fit `specs` from `start` (values by name; missing: nominal = profile, effect = 0)."""
    z0 = np.array([s.z_of(start.get(s.name, s.ref if s.kind == "log" else 0.0)) for s in specs])
    prob = _Problem(base, fixed or {}, specs, wins, z0.copy())
    lo = np.array([s.lo for s in specs])
    hi = np.array([s.hi for s in specs])
    z0 = np.clip(z0, lo, hi)
    prob.set_projection(z0)
    try:
        res = least_squares_trf(prob.fun, prob.jac, z0, lo, hi, max_nfev)
    except ValueError as e:
        # a start whose simulation diverges on some window (an effect's grid point far from
        # the data's model): no fit, an infinite cost, so no caller takes it for a better one
        if "not finite in the initial point" not in str(e):
            raise
        values = {s.name: float(s.value(z0[i])) for i, s in enumerate(specs)}
        values.update(fixed or {})
        return FitResult(values, {s.name: float("nan") for s in specs}, float("inf"), 1, specs)
    z = res.x
    values = {s.name: float(s.value(z[i])) for i, s in enumerate(specs)}
    values.update(fixed or {})
    # a parameter at its search bound has no stderr (NaN): the fit did not find an optimum in
    # it, and the sandwich's gradient terms are not zero there; the others' covariance holds it
    at_bound = at_bounds(z, lo, hi)
    stderr = {s.name: float("nan") for s, b in zip(specs, at_bound) if b}
    try:
        free = np.flatnonzero(~at_bound)
        cov = cluster_covariance(res.jac[:, free], res.fun, prob.clusters())
        for k, i in enumerate(free):
            s = specs[i]
            sz = math.sqrt(max(cov[k, k], 0.0))
            stderr[s.name] = abs(float(s.value(z[i] + sz) - s.value(z[i])))
    except (np.linalg.LinAlgError, ValueError):
        stderr = {s.name: float("nan") for s in specs}
    return FitResult(values, stderr, float(res.cost), int(res.nfev), specs)


def cost_of(base: VehicleParams, values_list: list[dict[str, float]], wins: list[Windows]) -> np.ndarray:
    """Fit cost (0.5 * sum of squared scaled residuals, no prior) of several parameter sets."""
    names = sorted({k for v in values_list for k in v})
    vals = {k: np.array([v.get(k, 0.0) if k in EFFECT_NAMES else v.get(k, getattr(base, k))
                         for v in values_list]) for k in names}
    tot = np.zeros(len(values_list))
    for w in wins:
        meas = w.measured()
        mask = np.isfinite(meas).all(axis=-1)
        pred = w.predict(base, vals, len(values_list))
        e = window_errors(pred, meas[None])
        e[..., 2] *= YAW_WEIGHT_M
        e = np.where(mask[None, ..., None], e, 0.0) / RESID_SCALE_M
        with np.errstate(over="ignore"):   # a diverging parameter set costs inf: never chosen
            tot += 0.5 * np.sum(e.reshape(len(values_list), -1) ** 2, axis=1)
    return tot


EFFECT_NAMES = frozenset(k for names in EFFECT_INTERNAL.values() for k in names) | \
    frozenset(k for names in HELD_INTERNAL.values() for k in names.values())
"""Every internal effect name (absent: off), as against a nominal parameter (absent: the profile's)."""
