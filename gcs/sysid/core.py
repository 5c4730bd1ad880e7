"""Pure gray-box identification engine (thesis chapter 4), shared with `gcs.diagnose`.

API (stable; other packages call these)
-------------------------------------
``prepare(log, params=None, dt_s=None) -> Prepared``
    Pre-process a `rover_common.pose_log.PoseLog` (thesis 4.1.2: unwrap yaw, moving median,
    fixed-step grid) and flag NaN, duplicate, stale and outlier rows instead of trusting them
    (`Prepared.counts`). The measurements stay at their own stamps (`Prepared.t_meas`,
    `pose_meas`); the model runs on the fixed grid `t_grid` (step `dt_s`) with the commands
    held there (`u_grid`), and predictions are interpolated to the stamps. Nothing
    interpolated is ever treated as data. `Prepared.smooth` is the resampled, smoothed pose
    on the grid (plots, initial states).

``free_spec(names, params, effects=NO_EFFECTS, thesis_guess=True) -> dict[name, (init, lo, hi)]``
    Default initial values and bounds for any `VehicleParams` or `Effects` field names
    (thesis Table 4.1 initial guesses for PWM profiles, the profile's values otherwise).

``fit(prep, params, effects=NO_EFFECTS, free=None, segment_s=DEFAULT_SEGMENT_S (2.5 s),
      loss="soft_l1", f_scale=None, progress=None, max_nfev=200) -> FitResult``
    Multiple-shooting least squares (`scipy.optimize.least_squares(method="trf")`, bounds,
    robust loss scaled by the noise level). `free` maps names of `VehicleParams` AND/OR
    `Effects` fields to ``(init, lo, hi)``; positive-bounded parameters are fitted in log
    space. None means the thesis list `SYSID_PARAMS`; ``{}`` fits only the segment initial
    states (that is how a held-out log is scored with fixed parameters). The log is cut into
    segments of about `segment_s` (and at gaps); each segment's x, y, yaw, vx, vy, yaw_rate
    start values are extra unknowns; wheel speed and steering start values follow from the
    actuator model driven by the command history (a free unknown after a gap, where the
    commands are unknown). A weak Gaussian prior (`PRIOR_STD`) ties the start unknowns to
    the values the data suggest, which only matters where the data cannot (standstill).
    All segments are simulated in one batched `rover_model.dynamics.simulate_grid` call
    (exact latency; whole-step delays are applied by shifting the command grid, dead band
    and battery sag are folded into the commands). Residuals and finite-difference Jacobian
    come from the same batched call (the base run plus the parameter and start-state
    perturbations stacked along the batch axis; fields outside `BATCHABLE_FIELDS` and effect
    parameters cost one extra call each), so every trial point's evaluation also yields its
    Jacobian; the Levenberg-Marquardt damping trials (`LM_BATCH_TRIALS`) share one call and
    the last few evaluations are kept for reuse. The default solver (``method="lm"``) is a
    sparse exact Levenberg-Marquardt over parameters and start unknowns jointly (IRLS weights
    for the robust loss, geodesic acceleration along curved valleys) followed by a short
    `least_squares(method="trf")` polish (``polish`` evaluations), after a few Gauss-Newton
    passes over the start unknowns alone. The cost is kept smooth for the solver: the RK4
    substep count is fixed per segment group and frozen once the fit settles, steering
    transient substeps sit where the command changes. Segments parked at standstill with
    the throttle at trim are left out. `tau_delta` has a weak log-normal prior
    (`PARAM_PRIOR_LOG_STD`) centred on its initial value.

``FitResult``
    ``params`` (VehicleParams), ``effects`` (Effects), ``values``/``stderr`` (dict name ->
    float, stderr from the Jacobian scaled by the robust residual variance and by the
    residual autocorrelation (long-run variance) factor; inf when the data cannot pin it),
    ``corr`` (names, matrix), ``flags`` (dict name -> list of reasons: at_bound,
    large_stderr, ...), ``cost``, ``residuals`` (SegmentResiduals), ``metrics`` (dict
    rmse_xy, rmse_yaw, nrmse_pct), ``x0`` (S, 8) segment start states, ``nfev``, ``success``,
    ``message``, ``elapsed_s``.

``SegmentResiduals`` (also from `predict_segments`)
    ``t`` (M,) stamps of the scored samples, ``seg`` (M,) segment index, ``meas`` (M, 3),
    ``pred`` (M, 3), ``resid`` (M, 3) measured - predicted (yaw wrapped), in m, m, rad.

``predict_segments(prep, params, effects=NO_EFFECTS, segment_s=DEFAULT_SEGMENT_S) -> FitResult``
    Same as ``fit(..., free={})``: best segment start states with the parameters fixed.

``predict_kstep(prep, params, effects=NO_EFFECTS, horizon_s=1.0, stride_s=None) -> KStep``
    k-step-ahead prediction: from every `stride_s` (default `horizon_s`/2) a start state
    derived from the smoothed data (finite differences) and the actuator history, simulated
    `horizon_s` ahead in one batched call. ``KStep.t0`` (S,), ``lag_s`` (M,), ``resid`` (M, 3),
    ``rmse_xy``, ``rmse_yaw``, ``rmse_xy_by_lag`` (list of (lag_s, rmse)).

``free_run(prep, params, effects=NO_EFFECTS, x0=None) -> FreeRun``
    Open-loop simulation of the whole log from the (estimated) initial state (the candidate
    start state that best fits the first 2.5 s): ``t_grid``,
    ``pose_grid`` (N, 3), ``resid`` (M, 3) at the stamps, ``rmse_xy``, ``rmse_yaw``.

``metrics(resid, meas) -> dict(rmse_xy, rmse_yaw, nrmse_pct)``
    rmse_xy = sqrt(mean(ex^2 + ey^2)) (m, Euclidean), rmse_yaw (rad), nrmse_pct = mean over
    x, y, yaw of 100 * rmse / std(measured channel).

``data_states(prep, k_idx) -> (K, 6)``: start states [x, y, yaw, vx, vy, yaw_rate] from a
local quadratic regression of the measurements after grid index k.

Typical diagnose use::

    prep = prepare(read_pose_log(path), params)
    free = free_spec(list(SYSID_PARAMS) + ["delay_s"], params)      # or hand-made bounds
    res = fit(prep, params, NO_EFFECTS, free=free)
    held = prepare(read_pose_log(path2), params)
    ks = predict_kstep(held, res.params, res.effects, horizon_s=1.0)  # ks.rmse_xy, ks.resid
    seg = predict_segments(held, res.params, res.effects)             # seg.metrics

All functions are pure: no I/O, no clocks except the elapsed time in `FitResult`.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg
from scipy.signal import lfilter

from rover_common.angles import wrap_pi
from rover_model.dynamics import actuator_targets, observe_pose, simulate_grid, substeps_for
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import SYSID_PARAMS, VehicleParams

from .preprocess import Prepared, prepare_log

THESIS_INITIAL_GUESS = {"C_alpha": 27.7163, "C_sigma": 4.29394, "mu": 10.0,
                        "K_delta": 0.000835728, "K_omega": 0.1416, "tau_delta": 0.00249688,
                        "tau_omega": 1.81983}
"""Thesis Table 4.1 initial guesses (PWM units)."""
THESIS_RANGE = {"mu": (0.0, 10.0)}
"""Table 4.1 ranges narrower than [0, inf]; reported as a flag, not imposed (a rover with more
drag than 10 kg/m exists, and a bound the truth lies outside of biases every other value)."""

VEHICLE_FIELDS = tuple(f.name for f in dataclasses.fields(VehicleParams))
EFFECT_FIELDS = tuple(f.name for f in dataclasses.fields(Effects))
BATCHABLE_FIELDS = ("C_alpha", "C_sigma", "mu", "K_delta", "K_omega", "tau_omega", "tau_delta",
                    "m", "I_z", "l_f", "l_r", "r_wheel")
"""Vehicle fields the model evaluates elementwise, so their Jacobian perturbations share one
batched simulation (`tau_delta` too: the substep schedule follows the batch's largest value,
the same for the base and the perturbed columns); the others and all effect parameters get
one extra batched call each."""
N_STATE_FREE = 6
"""Segment start unknowns: x, y, yaw, vx, vy, yaw_rate (wheel speed/steer from the actuators)."""
PRIOR_STD = np.array([0.2, 0.2, 0.2, 0.5, 0.3, 1.0])
"""Std of the weak prior tying each segment's start unknowns to the values the data suggest
(m, m, rad, m/s, m/s, rad/s); it only matters where the data cannot pin a start (standstill)."""
WEAK_FIRST: tuple = ()
PROFILE_CHECK = ("tau_delta", "delay_s", "rate_rad_s", "deadband_us")
"""Parameters whose error bar is also checked by a one-sided profile (see `fit`)."""
TAU_DELTA_MAX_S = 0.02
TAU_DELTA_STEP_FRACTION = 1.0
"""`fit` bounds a free tau_delta to this fraction of the model step."""
"""Upper bound of the steering time constant in the default specification (s)."""
DIVERGED_M = 100.0
"""Residuals beyond this (m, rad) or non-finite mean the simulation diverged; clipped here."""
"""Fitted in a second stage only (see `fit`)."""
DEFAULT_SEGMENT_S = 2.5
"""Multiple-shooting segment length (s): long enough to carry the slow (speed) dynamics
(tau_omega is about 1 s) with few start unknowns, short enough that a slightly wrong model
does not diverge. On the 200 s bench log, 4 s segments needed 40 LM iterations (the cost is
far more curved) against 11 for 2.5 s, with the same accuracy."""
DENSE_MAX = 1_500_000
"""Largest dense Jacobian (entries) solved with exact trust-region steps; LSMR beyond."""
_STATE_STEP = np.array([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
_W_STEP = 1e-2
LM_BATCH_TRIALS = 2
GEODESIC = True
GEODESIC_ALPHA = 0.75
"""Levenberg-Marquardt steps get the geodesic-acceleration correction (`fit`) where
2 |a| <= GEODESIC_ALPHA |v| in the Marquardt-scaled norm (Transtrum & Sethna's rule)."""
"""Levenberg-Marquardt damping trials (lambda, 10 lambda, ...) evaluated in one batched run."""
_FD_STATES = (0, 1, 2, 3, 4, 5)
"""Start unknowns differentiated by simulation. The model is translation and rotation invariant,
so x, y, yaw (0, 1, 2) have exact columns when left out here; kept by simulation because the
exact columns move the 200 s bench fit along its flat tau_delta valley (same cost level)."""
_LOG_STEP = 1e-4
PARAM_PRIOR_LOG_STD = {"tau_delta": math.log(2.0)}
"""Weak log-normal priors (std of the natural log) centred on the initial value, for
parameters the data usually cannot pin: a 1-3 ms servo lag is invisible at 50 Hz, and
unconstrained it wanders along a flat valley (up to the 20 ms bound) dragging C_alpha with
it by 10-15 %. Data that do see the lag (faster logs, larger lags) override the prior; the
report lists every prior used (`FitResult.info["priors"]`)."""

FreeSpec = dict  # name -> (init, lo, hi)


def prepare(log, params: Optional[VehicleParams] = None, dt_s: Optional[float] = None,
            **kw) -> Prepared:
    """Pre-process a `PoseLog` (see `gcs.sysid.preprocess`). `params` is accepted for API
    symmetry (the cleaning does not depend on the model)."""
    return prepare_log(log, dt_s=dt_s, **kw)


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


@dataclass(frozen=True)
class _Tr:
    """Internal coordinate of one free parameter (log for positive ones)."""

    name: str
    kind: str  # "vehicle" | "effect"
    log: bool
    lo: float
    hi: float

    def to_int(self, v: float) -> float:
        return math.log(v) if self.log else v

    def to_ext(self, z):
        return np.exp(z) if self.log else z

    def bounds(self) -> tuple[float, float]:
        if self.log:
            return (math.log(self.lo) if self.lo > 0 else -np.inf,
                    math.log(self.hi) if np.isfinite(self.hi) else np.inf)
        return (self.lo, self.hi)

    def step(self) -> float:
        return _LOG_STEP if self.log else 1e-4 * max(1.0, min(self.hi - self.lo, 10.0)) \
            if np.isfinite(self.hi - self.lo) else 1e-4


def _transforms(free: FreeSpec) -> list[_Tr]:
    trs = []
    for n, (init, lo, hi) in free.items():
        kind = "vehicle" if n in VEHICLE_FIELDS else "effect" if n in EFFECT_FIELDS else None
        if kind is None:
            raise ValueError(f"unknown parameter '{n}'")
        if not lo <= init <= hi:
            raise ValueError(f"free parameter '{n}': initial value {init} outside [{lo}, {hi}]")
        trs.append(_Tr(n, kind, bool(init > 0 and lo >= 0), float(lo), float(hi)))
    # batchable vehicle fields first (the Jacobian stacks them), then the others
    bat = [t for t in trs if t.kind == "vehicle" and t.name in BATCHABLE_FIELDS]
    return bat + [t for t in trs if t not in bat]


# --- segments and the batched model ------------------------------------------------------------

@dataclass
class _Problem:
    prep: Prepared
    starts: np.ndarray          # (S,) grid index of each segment start
    n_steps: int                # common simulated length (steps)
    lens: np.ndarray            # (S,) own length (steps)
    w_free: np.ndarray          # (S,) bool: start wheel speed is an unknown
    m_seg: np.ndarray           # (M,) segment of each scored measurement
    m_k: np.ndarray             # (M,) grid step within the segment
    m_lam: np.ndarray           # (M,) interpolation weight
    m_idx: np.ndarray           # (M,) index into prep.t_meas
    sigma: np.ndarray           # (3,) residual scale per channel
    vx_start: float = 0.0       # forward speed at the log start (sets the initial wheel speed)
    groups: tuple = ()          # segment index groups simulated separately (slow / moving)
    group_vmin: tuple = ()      # slowest smoothed data speed in each group (m/s)
    n_frozen: Optional[tuple] = None  # fixed RK4 substeps per group once the fit settles


def _segments(prep: Prepared, segment_s: float, min_s: float = 0.5):
    """Cut the grid into segments of about segment_s, also at gaps (no data, unknown commands)."""
    n = len(prep.t_grid)
    dt = prep.dt_s
    ok = ~prep.gap_after
    starts, lens, after_gap = [], [], []
    k = 0
    seg_steps = max(2, int(round(segment_s / dt)))
    min_steps = max(2, int(round(min_s / dt)))
    first = True
    while k < n:
        if not ok[k]:
            k += 1
            first = False if k > 0 else first
            continue
        j = k
        while j + 1 < n and ok[j + 1]:
            j += 1
        run = j - k  # steps
        gap_before = k > 0 and not ok[k - 1]
        if run >= min_steps:
            m = max(1, int(round(run / seg_steps)))
            b = np.linspace(k, j, m + 1).round().astype(int)
            for i in range(m):
                starts.append(int(b[i]))
                lens.append(int(b[i + 1] - b[i]))
                after_gap.append(bool(i == 0 and (gap_before or (first and k == 0))))
        first = False
        k = j + 1
    return np.array(starts, int), np.array(lens, int), np.array(after_gap, bool)


STANDSTILL_MPS = 0.02
"""A segment whose smoothed speed stays below this (m/s) with the throttle at trim throughout
is parked: it carries no information on the parameters and is not fitted."""


def _grid_speed(prep: Prepared, half_window_s: float = 0.2) -> np.ndarray:
    """(N,) speed (m/s) of the smoothed grid pose, central differences over +-half_window_s."""
    dt = prep.dt_s
    h = max(1, int(round(half_window_s / dt)))
    sm = prep.smooth[:, :2]
    ext = np.concatenate([np.repeat(sm[:1], h, 0), sm, np.repeat(sm[-1:], h, 0)])
    return np.hypot(*((ext[2 * h:] - ext[:-2 * h]) / (2 * h * dt)).T)


def _parked(prep: Prepared, starts, lens, throttle_trim: float) -> np.ndarray:
    """(S,) bool: segments at standstill with the throttle at trim all along."""
    sp = _grid_speed(prep)
    thr = prep.u_grid[:, 1]
    return np.array([sp[a:a + n + 1].max() < STANDSTILL_MPS and
                     bool(np.all(thr[a:a + n + 1] == throttle_trim))
                     for a, n in zip(starts, lens)], bool)


def _build(prep: Prepared, segment_s: float, sigma=None,
           throttle_trim: Optional[float] = None) -> _Problem:
    starts, lens, after_gap = _segments(prep, segment_s)
    if starts.size == 0:
        raise ValueError(f"{prep.source}: no stretch of at least 0.5 s without gaps to fit")
    if throttle_trim is not None:
        parked = _parked(prep, starts, lens, throttle_trim)
        if parked.any() and not parked.all():
            # a parked segment's start marks a fresh start after it (wheel speed from the
            # command history is still right: the throttle was at trim)
            starts, lens, after_gap = starts[~parked], lens[~parked], after_gap[~parked]
    dt = prep.dt_s
    t_s = prep.t_grid[starts]
    t_e = prep.t_grid[starts + lens]
    tm = prep.t_meas
    # each measurement to the segment that contains it (later segment on a shared boundary)
    seg = np.searchsorted(t_s, tm + 1e-9, side="right") - 1
    inside = (seg >= 0)
    seg_c = np.clip(seg, 0, len(starts) - 1)
    inside &= tm <= t_e[seg_c] + 1e-9
    idx = np.flatnonzero(inside)
    seg_c = seg_c[idx]
    tau = (tm[idx] - t_s[seg_c]) / dt
    k = np.clip(np.floor(tau).astype(int), 0, None)
    k = np.minimum(k, lens[seg_c] - 1)
    lam = tau - k
    # first segment: wheel speed free only if the vehicle moves at the start
    w_free = after_gap.copy()
    if starts.size and starts[0] == 0:
        sp = np.hypot(*np.gradient(prep.smooth[:min(len(prep.smooth), 10), :2], dt, axis=0).T)
        w_free[0] = bool(np.median(sp) > 0.05)
    sig = np.maximum(prep.noise_std, [1e-4, 1e-4, 1e-4]) if sigma is None else np.asarray(sigma)
    vx_start = float(data_states(prep, [0])[0, 3])
    # the integrator's substeps follow the stiffest batch member (slow vehicles): simulate the
    # segments that come near standstill apart from the moving ones
    sp = _grid_speed(prep)
    vmin = np.array([sp[a:a + n + 1].min() for a, n in zip(starts, lens)])
    slow = vmin < 0.12
    groups = tuple(g for g in (np.flatnonzero(~slow), np.flatnonzero(slow)) if g.size)
    group_vmin = tuple(float(vmin[g].min()) for g in groups)
    return _Problem(prep, starts, int(lens.max()), lens, w_free, seg_c, k, lam, idx, sig,
                    vx_start, groups, group_vmin)


def _effective_commands(prep: Prepared, params: VehicleParams, effects: Effects):
    """Commands with the latency whole-step shift, dead band and battery sag folded in.

    Returns (u_eff (N, 2), effects for `simulate_grid` with only the fractional delay left).
    Battery sag is applied per grid step (its factor changes by rate*dt within a step).
    """
    u = prep.u_grid
    dt = prep.dt_s
    n = u.shape[0]
    d = float(effects.delay_s)
    m = int(math.floor(d / dt + 1e-9))
    rest = d - m * dt
    if rest < 1e-9:
        rest = 0.0
    src = np.clip(np.arange(n) - m, 0, None)
    ue = u[src].copy()
    e = ue[:, 1] - params.throttle_trim
    if effects.deadband_us > 0:
        e = np.sign(e) * np.maximum(np.abs(e) - effects.deadband_us, 0.0)
    if effects.rate_per_s > 0:
        e = e * np.maximum(1.0 - effects.rate_per_s * prep.t_grid, 0.0)
    ue[:, 1] = params.throttle_trim + e
    eff = effects.replace(delay_s=rest, deadband_us=0.0, rate_per_s=0.0)
    return ue, eff


def _slew(y0, target, tau, rate, elapsed):
    """Exact solution of y' = clip((target - y)/tau, -rate, rate) (as the model's actuator)."""
    e0 = y0 - target
    a = abs(e0)
    s = np.sign(e0)
    band = rate * tau
    t1 = (a - band) / rate
    if elapsed < t1:
        return y0 - s * rate * elapsed
    return target + s * min(a, band) * math.exp(-(elapsed - max(t1, 0.0)) / tau)


def _actuator_history(ue, eff: Effects, params: VehicleParams, dt: float, w0: float):
    """Wheel speed and steering angle (N,) at the grid times from the command history."""
    d_t, w_t = actuator_targets(ue[:, 0], ue[:, 1], params, eff.replace(rate_rad_s=0.0), 0.0)
    d_t = np.broadcast_to(d_t, ue.shape[:1]).astype(float)
    w_t = np.broadcast_to(w_t, ue.shape[:1]).astype(float)
    fa = eff.delay_s
    fb = dt - fa

    def first_order(tgt, tau, y0):
        a = math.exp(-dt / tau)
        prev = np.concatenate([tgt[:1], tgt[:-1]])
        if fa > 0:
            aa, ab = math.exp(-fa / tau), math.exp(-fb / tau)
            b = (1 - aa) * ab * prev + (1 - ab) * tgt
        else:
            b = (1 - a) * tgt
        # y[k+1] = a*y[k] + b[k]
        y = np.empty(tgt.size)
        y[0] = y0
        if tgt.size > 1:
            zi = np.array([a * y0])
            y[1:], _ = lfilter([1.0], [1.0, -a], b[:-1], zi=zi)
        return y

    w = first_order(w_t, float(params.tau_omega), w0)
    if eff.rate_rad_s > 0:
        st = np.empty(d_t.size)
        st[0] = d_t[0]
        tau, rate = float(params.tau_delta), float(eff.rate_rad_s)
        for k in range(d_t.size - 1):
            y = st[k]
            if fa > 0:
                y = _slew(y, d_t[k - 1] if k > 0 else d_t[0], tau, rate, fa)
            st[k + 1] = _slew(y, d_t[k], tau, rate, fb)
    else:
        st = first_order(d_t, float(params.tau_delta), d_t[0])
    return w, st


def _w_steady(vx, params: VehicleParams):
    """Wheel speed (rad/s) whose slip force balances the drag at forward speed vx (eq. 2.3)."""
    vx = np.asarray(vx, float)
    sig = np.clip(params.mu * vx * np.abs(vx) / params.C_sigma, -0.9, 0.9)
    return np.where(vx >= 0, vx / (1 - np.maximum(sig, 0)), vx * (1 + np.minimum(sig, 0))) \
        / params.r_wheel


def data_states(prep: Prepared, k_idx, window_s: float = 0.4,
                effects: Effects = NO_EFFECTS) -> np.ndarray:
    """Start states [x, y, yaw, vx, vy, yaw_rate] (K, 6) at grid indices from the data.

    Local quadratic regression of the kept measurements within +-window_s (the smoothed grid
    pose where too few); body velocities from the world-frame derivatives. With a marker
    offset the CoG is placed behind the marker.
    """
    k_idx = np.asarray(k_idx, int)
    out = np.empty((k_idx.size, 6))
    tm, pm = prep.t_meas, prep.pose_meas
    for i, k in enumerate(k_idx):
        t0 = prep.t_grid[k]
        # forward window: a segment start may follow a gap (nothing trustworthy before it)
        a, b = np.searchsorted(tm, [t0 - 0.1 * window_s, t0 + window_s])
        if b - a >= 6:
            tt = tm[a:b] - t0
            A = np.stack([np.ones_like(tt), tt, tt * tt], axis=1)
            coef, *_ = np.linalg.lstsq(A, pm[a:b], rcond=None)
            p, dp = coef[0], coef[1]
        else:
            lo, hi = max(0, k - 5), min(len(prep.t_grid) - 1, k + 5)
            p = prep.smooth[k]
            dp = (prep.smooth[hi] - prep.smooth[lo]) / max(prep.t_grid[hi] - prep.t_grid[lo], 1e-6)
        c, s = math.cos(p[2]), math.sin(p[2])
        vx = c * dp[0] + s * dp[1]
        vy = -s * dp[0] + c * dp[1]
        x, y = p[0], p[1]
        if effects.forward_m or effects.left_m:
            x -= effects.forward_m * c - effects.left_m * s
            y -= effects.forward_m * s + effects.left_m * c
            vx -= 0.0
            vy -= effects.forward_m * dp[2]
        out[i] = (x, y, p[2], vx, vy, dp[2])
    return out


def _apply(params: VehicleParams, effects: Effects, trs: list[_Tr], z) -> tuple:
    vk = {t.name: float(t.to_ext(zi)) for t, zi in zip(trs, z) if t.kind == "vehicle"}
    ek = {t.name: float(t.to_ext(zi)) for t, zi in zip(trs, z) if t.kind == "effect"}
    return (params.replace(**vk) if vk else params), (effects.replace(**ek) if ek else effects)


def _simulate_batch(pb: _Problem, plist: list[VehicleParams], effects: Effects,
                    xs: np.ndarray, wfree_vals: np.ndarray) -> np.ndarray:
    """Predicted poses (P, M, 3) at the scored stamps.

    plist: P vehicle parameter sets (same effects); xs (P, S, 6) free start states;
    wfree_vals (P, S) start wheel speeds used where `pb.w_free`.
    """
    prep = pb.prep
    dt = prep.dt_s
    P, S = xs.shape[0], xs.shape[1]
    n = pb.n_steps
    nk = len(prep.t_grid)
    x0 = np.empty((P, S, 8))
    x0[..., :6] = xs
    ue, eff = _effective_commands(prep, plist[0], effects)
    for p_i, par in enumerate(plist):
        w_h, st_h = _actuator_history(ue, eff, par, dt, float(_w_steady(pb.vx_start, par)))
        x0[p_i, :, 6] = np.where(pb.w_free, wfree_vals[p_i], w_h[pb.starts])
        x0[p_i, :, 7] = st_h[pb.starts]
    # per-segment command windows (padded with the last command)
    cols = pb.starts[:, None] + np.arange(n)[None, :]
    useg = ue[np.minimum(cols, nk - 1)]
    ub = ue[np.maximum(pb.starts - 1, 0)]
    if P == 1:
        par = plist[0]
    else:
        # stack parameters along the batch axis: fields that differ become (P, 1) arrays
        names = [f for f in VEHICLE_FIELDS if isinstance(getattr(plist[0], f), float)]
        kw = {}
        for f in names:
            vals = np.array([getattr(p, f) for p in plist], float)
            if np.any(vals != vals[0]):
                kw[f] = vals[:, None]
        par = plist[0].replace(**kw) if kw else plist[0]
    states = np.empty((P, S, n + 1, 8))
    # a fixed substep schedule per group (from the group's slowest data speed and the
    # parameters, transients where the steering command changes): the predictions are then
    # smooth in the parameters and start states, which the solver's steps rely on (the
    # state-adaptive rule makes the cost jump and the iterations crawl)
    for i, (g, vmin) in enumerate(zip(pb.groups or (np.arange(S),), pb.group_vmin or (0.0,))):
        n_sub = pb.n_frozen[i] if pb.n_frozen else substeps_for(dt, 0.8 * vmin, 0.0, par)
        # a trial far outside the data's regime may diverge: `_resid` clips it to DIVERGED_M
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            states[:, g] = simulate_grid(
                x0[:, g], np.broadcast_to(useg[g], (P,) + useg[g].shape), dt, par, eff, 0.0,
                np.broadcast_to(ub[g], (P,) + ub[g].shape), n_substeps=n_sub,
                command_transients=True)
    pose = observe_pose(states, effects)  # (P, S, n+1, 3)
    a = pose[:, pb.m_seg, pb.m_k]
    b = pose[:, pb.m_seg, pb.m_k + 1]
    lam = pb.m_lam[None, :, None]
    return (1 - lam) * a + lam * b


def _substeps_now(pb: _Problem, params: VehicleParams) -> tuple:
    """Substeps per group that the stiffness rule asks for at these parameters."""
    return tuple(substeps_for(pb.prep.dt_s, 0.8 * v, 0.0, params)
                 for v in (pb.group_vmin or (0.0,)))


FREEZE_REL = 1e-3
"""`fit` freezes the substep schedule once an iteration gains less than this fraction of the
cost: the schedule follows the parameters (C_alpha sets the stiffness), and a count that flips
between iterations makes the cost jump by more than the last iterations gain."""


def _resid(pb: _Problem, pred: np.ndarray) -> np.ndarray:
    """(..., M, 3) measured - predicted, yaw wrapped."""
    meas = pb.prep.pose_meas[pb.m_idx]
    r = meas - pred
    r[..., 2] = wrap_pi(r[..., 2])
    # a diverged simulation (far outside the data's regime) counts as a large, finite miss
    r = np.where(np.isfinite(r) & (np.abs(r) < DIVERGED_M), r, DIVERGED_M)
    return r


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
    elapsed_s: float
    info: dict = field(default_factory=dict)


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


def _acf_factor(z: np.ndarray, seg: np.ndarray, max_lag: int = 50) -> float:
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

def fit(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
        free: Optional[FreeSpec] = None, segment_s: float = DEFAULT_SEGMENT_S, loss: str = "soft_l1",
        f_scale: Optional[float] = None, progress: Optional[Callable[[str], None]] = None,
        max_nfev: int = 200, x0_states: Optional[np.ndarray] = None,
        reweight: bool = True, debug: bool = False, method: str = "lm",
        polish: int = 3, priors: Optional[dict] = None) -> FitResult:
    """Multiple-shooting gray-box fit; see the module docstring.

    Residuals are divided by the channel noise std (x, y, yaw); `f_scale` (in those units,
    default 3) sets where the robust loss leaves the quadratic regime. When the first pass
    leaves residuals well above the noise (model error), the channels are re-weighted by
    the robust residual std and the fit is repeated from there (`reweight`). `priors` maps
    free log-space parameter names to the std of a log-normal prior centred on the initial
    value (default `PARAM_PRIOR_LOG_STD`; ``{}`` for none; ``method="varpro"`` ignores them).
    """
    t_start = time.perf_counter()
    if free is None:
        free = free_spec(SYSID_PARAMS, params, effects)
    if "tau_delta" in free and free["tau_delta"][2] > TAU_DELTA_STEP_FRACTION * prep.dt_s:
        # a steering lag longer than a fraction of the model step trades off against the tyre
        # and speed parameters (the fit finds false optima there); lags that long
        # are the latency effect's business, and shorter ones are invisible, so the fit ends
        # at the bound and the report says so
        init, lo, hi = free["tau_delta"]
        hi = TAU_DELTA_STEP_FRACTION * prep.dt_s
        lo = min(lo, 0.1 * hi)
        free = {**free, "tau_delta": (min(max(init, lo), 0.5 * hi), lo, hi)}
    trs = _transforms(free)
    base_p, base_e = params, effects
    z0 = np.array([t.to_int(free[t.name][0]) for t in trs], float)
    p_init, e_init = _apply(base_p, base_e, trs, z0)
    pb = _build(prep, segment_s, throttle_trim=float(params.throttle_trim))
    S = pb.starts.size
    xs0 = data_states(prep, pb.starts, effects=e_init) if x0_states is None else x0_states
    ue_i, eff_i = _effective_commands(prep, p_init, e_init)
    w0 = _actuator_history(ue_i, eff_i, p_init, prep.dt_s,
                           float(_w_steady(pb.vx_start, p_init)))[0][pb.starts]
    nw = int(pb.w_free.sum())
    wi = np.flatnonzero(pb.w_free)
    G = len(trs)
    nv = sum(t.kind == "vehicle" and t.name in BATCHABLE_FIELDS for t in trs)

    def unpack(th):
        z = th[:G]
        xs = th[G:G + N_STATE_FREE * S].reshape(S, N_STATE_FREE)
        wv = w0.copy()
        wv[wi] = th[G + N_STATE_FREE * S:]
        return z, xs, wv

    th0 = np.concatenate([z0, xs0.reshape(-1), w0[wi]])
    lb = np.concatenate([[t.bounds()[0] for t in trs], np.full(N_STATE_FREE * S + nw, -np.inf)])
    ub = np.concatenate([[t.bounds()[1] for t in trs], np.full(N_STATE_FREE * S + nw, np.inf)])
    eps = 1e-9 * (1 + np.abs(th0))
    th0 = np.where(np.isfinite(lb), np.maximum(th0, lb + eps), th0)
    th0 = np.where(np.isfinite(ub), np.minimum(th0, ub - eps), th0)
    M = pb.m_idx.size
    counter = {"nfev": 0, "njev": 0, "t_last": t_start}

    def say(msg):
        if progress is not None:
            progress(msg)

    # sparse pattern: every row on its segment's state columns and on all globals
    seg_rows = np.repeat(pb.m_seg, 3)
    rows_all = np.arange(3 * M)

    cache: list = []  # the last few (th, with_globals, sigma, r, J, pred) evaluations

    def cached(th, with_globals=True):
        for c in cache:
            if c[1] == with_globals and np.array_equal(th, c[0]) and \
                    np.array_equal(pb.sigma, c[2]):
                return c
        return None

    def jac(th, with_globals=True):
        c = cached(th, with_globals)
        return c[4] if c is not None else jac_r(th, with_globals)[1]

    def jac_r(th, with_globals=True):
        """(residual, Jacobian) at th from one batched simulation: the base run is the
        batch's first member, so a trial point's evaluation also yields its Jacobian."""
        return jac_rs([th], with_globals)[0]

    def jac_rs(ths, with_globals=True):
        """`jac_r` at several points in one batched simulation (same effects at all)."""
        ins = [_jac_inputs(th, with_globals) for th in ths]
        plist = [p for b in ins for p in b[0]]
        pred = _simulate_batch(pb, plist, ins[0][7], np.concatenate([b[1] for b in ins]),
                               np.concatenate([b[2] for b in ins]))
        out, a = [], 0
        for th, b in zip(ths, ins):
            n_b = len(b[0])
            out.append(_jac_assemble(th, with_globals, pred[a:a + n_b], *b[3:]))
            a += n_b
        return out

    def _jac_inputs(th, with_globals):
        counter["njev"] += 1
        counter["nfev"] += 1
        z, xs, wv = unpack(th)
        p0, e0 = _apply(base_p, base_e, trs, z)
        plist = [p0]
        steps = []
        for i in range(nv if with_globals else 0):
            zz = z.copy()
            h = trs[i].step()
            zz[i] += h
            plist.append(_apply(base_p, base_e, trs, zz)[0])
            steps.append(h)
        P = len(plist) + len(_FD_STATES) + (1 if nw else 0)
        xsb = np.broadcast_to(xs, (P,) + xs.shape).copy()
        wvb = np.broadcast_to(wv, (P,) + wv.shape).copy()
        base = len(plist)
        for k, j in enumerate(_FD_STATES):
            xsb[base + k, :, j] += _STATE_STEP[j]
            plist.append(p0)
        if nw:
            wvb[-1, wi] += _W_STEP
            plist.append(p0)
        return plist, xsb, wvb, steps, z, xs, wv, e0

    def _jac_assemble(th, with_globals, pred, steps, z, xs, wv, e0):
        P = pred.shape[0]
        r = _resid(pb, pred)
        clipped = r[0] == DIVERGED_M               # (M, 3): no derivative there
        r = r / pb.sigma                           # (P, M, 3)
        r0 = r[0].reshape(-1)
        dr = -(r[1:].reshape(P - 1, -1) - r0)      # d(pred)/d, as residual = meas - pred
        Jg = np.zeros((3 * M, G))
        nvb = nv if with_globals else 0
        for i in range(nvb):
            Jg[:, i] = -dr[i] / steps[i]
        for i in range(nv, G if with_globals else nv):
            zz = z.copy()
            h = trs[i].step()
            zz[i] += h
            p1, e1 = _apply(base_p, base_e, trs, zz)
            ri = (_resid(pb, _simulate_batch(pb, [p1], e1, xs[None], wv[None])[0])
                  / pb.sigma).reshape(-1)
            Jg[:, i] = (ri - r0) / h
        cols, vals, rws = [], [], []
        # start position and yaw: the model is invariant to translation and rotation (nothing
        # depends on x, y, yaw but the kinematics), so a start shift moves the whole predicted
        # segment rigidly (the marker too): exact columns, no simulation
        p_b = pred[0]                                             # (M, 3)
        d_rot = np.stack([-(p_b[:, 1] - xs[pb.m_seg, 1]), p_b[:, 0] - xs[pb.m_seg, 0],
                          np.ones(M)], axis=1)
        exact = {0: np.tile([1.0, 0.0, 0.0], (M, 1)), 1: np.tile([0.0, 1.0, 0.0], (M, 1)),
                 2: d_rot}
        for j in range(N_STATE_FREE):
            if j in exact and j not in _FD_STATES:
                d = np.where(clipped, 0.0, -exact[j] / pb.sigma).reshape(-1)
            else:
                d = -dr[nvb + _FD_STATES.index(j)] / _STATE_STEP[j]
            cols.append(G + seg_rows * N_STATE_FREE + j)
            vals.append(d)
            rws.append(rows_all)
        if nw:
            d = -dr[nvb + len(_FD_STATES)] / _W_STEP
            wcol = np.full(S, -1)
            wcol[wi] = G + N_STATE_FREE * S + np.arange(nw)
            c = wcol[seg_rows]
            keep = c >= 0
            cols.append(c[keep])
            vals.append(d[keep])
            rws.append(rows_all[keep])
        Jg_rows = np.repeat(rows_all, G)
        Jg_cols = np.tile(np.arange(G), 3 * M)
        J = scipy.sparse.csr_matrix(
            (np.concatenate([Jg.reshape(-1)] + vals),
             (np.concatenate([Jg_rows] + rws), np.concatenate([Jg_cols] + cols))),
            shape=(3 * M, th.size))
        cache.insert(0, (th.copy(), with_globals, pb.sigma.copy(), r0, J, pred[0]))
        del cache[4:]
        return r0, J

    fs = 3.0 if f_scale is None else float(f_scale)
    say(f"  fitting {G} parameters + {N_STATE_FREE * S + nw} segment start unknowns "
        f"({S} segments) on {M} samples")

    def rho(zr):
        q = (zr / fs) ** 2
        if loss == "soft_l1":
            return 2.0 * (np.sqrt(1.0 + q) - 1.0)
        if loss == "huber":
            return np.where(q <= 1, q, 2.0 * np.sqrt(q) - 1.0)
        return q

    def weights(zr):
        q = (zr / fs) ** 2
        if loss == "soft_l1":
            return 1.0 / np.sqrt(1.0 + q)
        if loss == "huber":
            return np.where(q <= 1, 1.0, 1.0 / np.sqrt(np.maximum(q, 1e-300)))
        return np.ones_like(zr)

    n_st = N_STATE_FREE * S + nw
    # state column -> segment
    col_seg = np.concatenate([np.repeat(np.arange(S), N_STATE_FREE), wi]).astype(int)
    row_seg = np.repeat(pb.m_seg, 3)

    prior = th0[G:].copy()
    w_sd = 0.3 * np.abs(w0[wi]) + 2.0
    prior_prec = np.concatenate([np.tile(1.0 / PRIOR_STD ** 2, S), 1.0 / w_sd ** 2])

    def seg_cost(zr, st):
        pc = (st - prior) ** 2 * prior_prec / fs ** 2
        return np.bincount(row_seg, weights=rho(zr), minlength=S) + \
            np.bincount(col_seg, weights=pc, minlength=S)

    def inner(z, st, iters=8, tol=1e-7):
        """Segment start unknowns for fixed globals z: damped Gauss-Newton (IRLS weights),
        accepted segment by segment (the segments are independent)."""
        th = np.concatenate([z, st])
        r, J = jac_r(th, with_globals=False)
        Js = J[:, G:].tocsr()
        c = seg_cost(r, th[G:])
        lam = np.full(S, 1e-4)
        for _ in range(iters):
            wv_ = weights(r)
            A = (Js.T @ scipy.sparse.diags(wv_) @ Js).tocsc() + scipy.sparse.diags(prior_prec)
            g = Js.T @ (wv_ * r) + prior_prec * (th[G:] - prior)
            dg = A.diagonal()
            A2 = A + scipy.sparse.diags(lam[col_seg] * (dg + 1e-9) + 1e-12)
            step = -scipy.sparse.linalg.spsolve(A2.tocsc(), g)
            th_new = th.copy()
            th_new[G:] += step
            # the trial's residuals and state Jacobian from one batched run; the segments are
            # independent, so the rows of accepted segments come from the trial
            r_new, J_new = jac_r(th_new, with_globals=False)
            c_new = seg_cost(r_new, th_new[G:])
            acc = c_new < c
            th[G:] = np.where(acc[col_seg], th_new[G:], th[G:])
            r = np.where(acc[row_seg], r_new, r)
            ra = acc[row_seg].astype(float)
            Js = (scipy.sparse.diags(ra) @ J_new[:, G:].tocsr()
                  + scipy.sparse.diags(1.0 - ra) @ Js).tocsr()
            gain = np.sum(np.where(acc, c - c_new, 0.0))
            c = np.where(acc, c_new, c)
            lam = np.where(acc, np.maximum(lam / 5, 1e-7), lam * 10)
            if progress is not None and debug:
                say(f"    inner: cost {np.sum(c):.6g} accepted {acc.mean():.2f} gain {gain:.3g}")
            if gain < tol * max(np.sum(c), 1e-12):
                break
        return th[G:], r

    state = {"st": th0[G:].copy(), "z": None, "r": None}

    def ofun(z):
        st, r = inner(z, state["st"].copy(), iters=6 if state["z"] is None else 2)
        state.update(st_try=st, z_try=z.copy(), r_try=r)
        if state["z"] is None:
            state.update(st=st, z=z.copy(), r=r)
        return r

    def ojac(z):
        if state.get("z_try") is not None and np.array_equal(z, state["z_try"]):
            st, r = state["st_try"], state["r_try"]
        else:
            st, r = inner(z, state["st"].copy())
        state.update(st=st, z=z.copy(), r=r)
        th = np.concatenate([z, st])
        J = jac(th, with_globals=True)
        Jg = J[:, :G].toarray()
        Js = J[:, G:].tocsc()
        wv_ = weights(r)
        W = scipy.sparse.diags(wv_)
        A = (Js.T @ W @ Js).tocsc() + scipy.sparse.diags(prior_prec).tocsc()
        B = Js.T @ (wv_[:, None] * Jg)
        X = scipy.sparse.linalg.spsolve(A, B)
        X = np.asarray(X).reshape(n_st, G)
        return Jg - Js @ X   # variable projection (Kaufman): J of the reduced residual

    def solve(z_init):
        if G == 0:
            st, r = inner(z_init, state["st"].copy(), iters=20)
            state.update(st=st, r=r)
            return scipy.optimize.OptimizeResult(
                x=np.concatenate([z_init, st]), fun=r, cost=0.5 * float(np.sum(rho(r))),
                success=True, message="segment starts only")
        res_o = scipy.optimize.least_squares(
            ofun, z_init, jac=ojac, bounds=(lb[:G], ub[:G]), method="trf", loss=loss,
            f_scale=fs, x_scale="jac", max_nfev=max_nfev, tr_solver="exact", xtol=1e-8,
            ftol=1e-9, gtol=1e-8)
        st, r = inner(res_o.x, state["st"].copy(), iters=10)
        return scipy.optimize.OptimizeResult(
            x=np.concatenate([res_o.x, st]), fun=r, cost=0.5 * float(np.sum(rho(r))),
            success=bool(res_o.success), message=str(res_o.message), nfev_outer=res_o.nfev)

    prec_full = np.concatenate([np.zeros(G), prior_prec])
    pri_full = np.concatenate([z0, prior])
    priors_used = {}
    for i, t in enumerate(trs):
        sd = (PARAM_PRIOR_LOG_STD if priors is None else priors).get(t.name)
        if sd is not None and t.log and sd > 0:
            prec_full[i] = 1.0 / sd ** 2
            priors_used[t.name] = {"centre": float(free[t.name][0]), "log_std": float(sd)}

    sq_prec = np.sqrt(prec_full)
    n_data = 3 * M

    def jfun(th):
        # least_squares asks for the Jacobian at accepted points only after their residuals:
        # one batched run gives both (`jac` returns the cached one)
        c = cached(th)
        r = c[3] if c is not None else jac_r(th, with_globals=True)[0]
        return np.concatenate([r, (th - pri_full) * sq_prec])

    def jjac(th):
        J = jac(th, with_globals=True)
        return scipy.sparse.vstack([J, scipy.sparse.diags(sq_prec)]).tocsr()

    dense = (n_data + n_st) * (G + n_st) <= DENSE_MAX

    def solve_joint_n(th_init, n):
        # exact trust-region subproblems (SVD) while the dense Jacobian is small: far fewer
        # iterations than the inexact LSMR steps
        r0 = scipy.optimize.least_squares(
            jfun, th_init, jac=(lambda th: jjac(th).toarray()) if dense else jjac,
            bounds=(lb, ub), method="trf", loss=loss, f_scale=fs, x_scale="jac",
            max_nfev=n, tr_solver="exact" if dense else "lsmr", xtol=1e-8, ftol=1e-8,
            gtol=1e-8)
        r = r0.fun[:n_data]
        return scipy.optimize.OptimizeResult(x=r0.x, fun=r, cost=0.5 * float(np.sum(rho(r))),
                                             success=bool(r0.success), message=str(r0.message))

    def solve_joint(th_init):
        return solve_joint_n(th_init, max_nfev)

    def total_cost(th, r):
        return float(np.sum(rho(r)) + np.sum(prec_full * (th - pri_full) ** 2) / fs ** 2)

    def solve_lm(th, iters=max_nfev, tol=1e-6):
        """Levenberg-Marquardt on parameters and start unknowns jointly with IRLS weights
        for the robust loss; the normal equations are sparse (arrow-shaped: dense in the
        parameters, block-diagonal in the segment starts), so each step is an exact solve."""
        r, J = jac_r(th, with_globals=True)
        c = total_cost(th, r)
        lam = 1e-3
        for it in range(iters):
            J = J.tocsc()
            w_ = weights(r)
            A = (J.T @ scipy.sparse.diags(w_) @ J).tocsc() + scipy.sparse.diags(prec_full)
            b = J.T @ (w_ * r) + prec_full * (th - pri_full)
            dg = A.diagonal()
            improved = False
            tried = 0
            while tried < 6 and not improved:
                # the next damping values in one batched run (each trial's residuals and, used
                # if it is accepted, its Jacobian); the first that decreases the cost wins,
                # as when they are tried one after the other
                k_try = min(LM_BATCH_TRIALS if G == nv else 1, 6 - tried)
                cand, lus, vels = [], [], []
                for q in range(k_try):
                    lam_q = lam * 10.0 ** q
                    A2 = (A + scipy.sparse.diags(lam_q * (dg + 1e-9) + 1e-12)).tocsc()
                    lu = scipy.sparse.linalg.splu(A2)
                    step = -lu.solve(b)
                    lus.append(lu)
                    vels.append(step)
                    cand.append(np.clip(th + step, lb, ub))
                if GEODESIC and G == nv:
                    cand = _geodesic(th, r, J, w_, lus, vels, cand, np.sqrt(dg))
                evs = jac_rs(cand, with_globals=True)
                for th_q, (r_q, J_q) in zip(cand, evs):
                    tried += 1
                    c_q = total_cost(th_q, r_q)
                    if np.isfinite(c_q) and c_q < c:
                        th_new, r_new, J_new, c_new = th_q, r_q, J_q, c_q
                        improved = True
                        break
                    lam *= 10
            if not improved:
                return th, r, f"no further decrease after {it} iterations", True
            th_prev = th
            rel = (c - c_new) / max(c, 1e-12)
            th, r, c, J = th_new, r_new, c_new, J_new
            lam = max(lam / 5, 1e-8)
            say(f"  iteration {it + 1}: cost {c:.6g} (-{100 * rel:.3g} %), "
                f"{time.perf_counter() - t_start:.1f} s")
            if debug:
                say(f"    lam {lam:.2g} dglob {np.round((th_new - th_prev)[:G], 5).tolist()} "
                    f"dstate max {np.abs((th_new - th_prev)[G:]).max():.3g}")
            if pb.n_frozen is None and rel < FREEZE_REL:
                pb.n_frozen = _substeps_now(pb, _apply(base_p, base_e, trs, unpack(th)[0])[0])
                cache.clear()
                r, J = jac_r(th, with_globals=True)
                c = total_cost(th, r)
                say(f"  RK4 substeps per step frozen at {list(pb.n_frozen)} (segment groups by "
                    f"slowest speed {[round(v, 2) for v in pb.group_vmin]} m/s); cost {c:.6g}")
                continue
            if rel < tol:
                return th, r, f"relative cost decrease {rel:.2g} < {tol:g}", True
        return th, r, "iteration limit", False

    def _geodesic(th, r, J, w_, lus, vels, cand, sd):
        """Geodesic acceleration (Transtrum & Sethna 2012): second-order correction of each
        LM step along the curved valleys of the cost, from one residual run per step at a
        tenth of it (batched). Kept where the correction is small against the step."""
        hh = 0.1
        probe = [np.clip(th + hh * v, lb, ub) for v in vels]
        rp = resid_many(probe)
        out = []
        Jd = J.tocsr()
        for v, lu, c0, r_h in zip(vels, lus, cand, rp):
            rvv = (2.0 / hh) * ((r_h - r) / hh - Jd @ v)
            a = -lu.solve(Jd.T @ (w_ * rvv))
            if np.all(np.isfinite(a)) and \
                    2.0 * np.linalg.norm(sd * a) <= GEODESIC_ALPHA * np.linalg.norm(sd * v):
                out.append(np.clip(th + v + 0.5 * a, lb, ub))
            else:
                out.append(c0)
        return out

    def resid_many(ths):
        """Residuals (no Jacobian) at several points with the same effects, one batched run."""
        ins = [unpack(t_) for t_ in ths]
        plist = [_apply(base_p, base_e, trs, z_)[0] for z_, _, _ in ins]
        e0 = _apply(base_p, base_e, trs, ins[0][0])[1]
        pred = _simulate_batch(pb, plist, e0, np.stack([x_ for _, x_, _ in ins]),
                               np.stack([w for _, _, w in ins]))
        counter["nfev"] += len(ths)
        return [(_resid(pb, pred[i]) / pb.sigma).reshape(-1) for i in range(len(ths))]

    def solve_lm_trf(th_init):
        th, r, msg, ok = solve_lm(th_init)
        out = scipy.optimize.OptimizeResult(x=th, fun=r, cost=0.5 * float(np.sum(rho(r))),
                                            success=ok, message="LM: " + msg)
        if polish > 0:
            # the bounded trust-region-reflective solver confirms (and polishes) the optimum
            pol = solve_joint_n(th, polish)
            if pol.cost <= out.cost * (1 + 1e-9):
                pol.message = out.message + "; TRF polish: " + pol.message
                out = pol
        return out

    if G == 0 or method == "varpro":
        res = solve(th0[:G])
    elif method == "lm":
        st, _ = inner(th0[:G], th0[G:].copy(), iters=4)
        th_s = np.concatenate([th0[:G], st])
        weak = [i for i, t in enumerate(trs) if t.name in WEAK_FIRST]
        if weak and G > len(weak):
            # stage 1: hold the parameters 50 Hz data barely see (the 1-ms steering time
            # constant) at their initial values; they open a flat, curved valley that slows
            # every step. Stage 2 frees them from the stage-1 optimum.
            lb_s, ub_s = lb.copy(), ub.copy()
            lb[weak] = th_s[weak] - 1e-12
            ub[weak] = th_s[weak] + 1e-12
            say("  stage 1: " + ", ".join(trs[i].name for i in weak) + " held")
            th1, _, _, _ = solve_lm(th_s, iters=max(5, max_nfev // 2), tol=2e-5)
            lb[:], ub[:] = lb_s, ub_s
            th_s = th1
            say("  stage 2: all free")
        res = solve_lm_trf(th_s)
    else:
        # start from the best segment starts for the initial parameters, then jointly
        st, _ = inner(th0[:G], th0[G:].copy(), iters=4)
        res = solve_joint(np.concatenate([th0[:G], st]))
    reweighted = False
    if reweight and G:
        r = res.fun.reshape(M, 3) * pb.sigma
        rob = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
        if np.any(rob > 1.5 * pb.sigma):
            say("  residuals well above the noise level: re-weighting the channels and refining")
            pb.sigma = np.maximum(rob, pb.sigma)
            state.update(st=res.x[G:].copy(), z=None, z_try=None)
            res = solve(res.x[:G]) if method == "varpro" else \
                solve_lm_trf(res.x) if method == "lm" else solve_joint(res.x)
            reweighted = True
    z, xs, wv = unpack(res.x)
    p_fit, e_fit = _apply(base_p, base_e, trs, z)
    # covariance: Gauss-Newton Hessian of the robust cost, scaled by the robust residual
    # variance and by the residual autocorrelation factor
    J = jac(res.x)
    at_fit = cached(res.x)  # its base prediction gives the residuals below
    zr = res.fun
    s2 = (zr / fs) ** 2
    wts = 1.0 / np.sqrt(1.0 + s2) if loss == "soft_l1" else \
        np.where(np.abs(zr) <= fs, 1.0, fs / np.maximum(np.abs(zr), 1e-12)) if loss == "huber" \
        else np.ones_like(zr)
    Jw = scipy.sparse.diags(np.sqrt(wts)) @ J
    H = (Jw.T @ Jw).toarray()
    H += np.diag(prec_full)
    dof = max(zr.size - res.x.size, 1)
    sigma2 = float(np.sum(wts * zr * zr) / dof)
    acf = _acf_factor(zr.reshape(M, 3), pb.m_seg)
    names = [t.name for t in trs]
    values = {t.name: float(t.to_ext(zi)) for t, zi in zip(trs, z)}
    stderr, flags = {}, {}
    corr = np.zeros((G, G))
    gn = np.zeros(G)
    if G:
        # marginal covariance of the globals: Schur complement of the (block-diagonal) starts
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
        # optimizer stopped short (a long, curved valley), it is added to the error bar
        # instead of reporting a precision the fit has not reached.
        wts_c = wts
        b_c = J.T @ (wts_c * zr)
        b_c = np.asarray(b_c).ravel()
        b_c += prec_full * (res.x - pri_full)
        gn = -(inv @ b_c)[:G]
        short = np.abs(gn) > sd_z
        sd_z = np.sqrt(sd_z ** 2 + gn ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov_z / np.outer(sd_z, sd_z)
        corr[~np.isfinite(corr)] = np.nan
        for i, t in enumerate(trs):
            v = values[t.name]
            stderr[t.name] = float(abs(v) * sd_z[i]) if t.log else float(sd_z[i])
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
    # one-sided profile check of the weakly visible parameters: move one back to its initial
    # value, re-fit only the segment starts; if the cost barely rises, the data do not pin
    # it, whatever the local curvature says (a linearised error bar can be confidently wrong
    # in a curved valley)
    profile = {}
    for i, t in enumerate(trs):
        if t.name not in PROFILE_CHECK or not np.isfinite(stderr.get(t.name, np.inf)):
            continue
        z_alt = z.copy()
        z_alt[i] = t.to_int(free[t.name][0])
        if abs(z_alt[i] - z[i]) < 1e-9:
            continue
        st_alt, r_alt = inner(z_alt, res.x[G:].copy(), iters=6)
        c_fit = total_cost(res.x, res.fun)
        c_alt = total_cost(np.concatenate([z_alt, st_alt]), r_alt)
        d_chi2 = (c_alt - c_fit) * fs ** 2 / max(sigma2 * acf, 1e-12)
        profile[t.name] = {"at": float(free[t.name][0]), "delta_chi2": float(d_chi2)}
        if d_chi2 < 9.0:
            stderr[t.name] = math.inf
            flags.setdefault(t.name, [])
            for f in ("large_stderr",):
                if f in flags[t.name]:
                    flags[t.name].remove(f)
            if "not_identifiable" not in flags[t.name]:
                flags[t.name].append("not_identifiable")
            flags[t.name].append("profile_flat")
    # residuals in physical units
    pred = at_fit[5] if at_fit is not None else \
        _simulate_batch(pb, [p_fit], e_fit, xs[None], wv[None])[0]
    meas = prep.pose_meas[pb.m_idx]
    rr = _resid(pb, pred)
    sres = SegmentResiduals(prep.t_meas[pb.m_idx], pb.m_seg, meas, pred, rr)
    x0_full = np.zeros((S, 8))
    x0_full[:, :6] = xs
    ue, eff = _effective_commands(prep, p_fit, e_fit)
    w_h, st_h = _actuator_history(ue, eff, p_fit, prep.dt_s, float(_w_steady(pb.vx_start, p_fit)))
    x0_full[:, 6] = np.where(pb.w_free, wv, w_h[pb.starts])
    x0_full[:, 7] = st_h[pb.starts]
    out = FitResult(p_fit, e_fit, values, stderr, (names, corr), flags, float(res.cost), sres,
                    metrics(rr, meas), x0_full, prep.t_grid[pb.starts], int(counter["nfev"]),
                    bool(res.success), str(res.message), time.perf_counter() - t_start,
                    {"segments": int(S), "segment_s": float(segment_s), "w_free": int(nw),
                     "sigma_residual_scale": pb.sigma.tolist(), "acf_factor": acf,
                     "residual_variance_factor": sigma2, "reweighted": reweighted,
                     "remaining_gn_step": {t.name: float(g) for t, g in zip(trs, gn)},
                     "profile_check": profile, "priors": priors_used,
                     "njev": int(counter["njev"]), "loss": loss, "f_scale": fs,
                     "initial": {n: float(free[n][0]) for n in names},
                     "bounds": {n: [float(free[n][1]), float(free[n][2])] for n in names}})
    return out


def predict_segments(prep: Prepared, params: VehicleParams, effects: Effects = NO_EFFECTS,
                     segment_s: float = DEFAULT_SEGMENT_S, **kw) -> FitResult:
    """Score fixed parameters by multiple shooting: only the segment starts are fitted."""
    return fit(prep, params, effects, free={}, segment_s=segment_s, reweight=False, **kw)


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
    """Simulate from grid indices `starts` with free states xs (S, 6); returns grid poses
    (S, n+1, 3)."""
    nk = len(prep.t_grid)
    ue, eff = _effective_commands(prep, params, effects)
    w_h, st_h = _actuator_history(ue, eff, params, prep.dt_s,
                                  float(_w_steady(xs[0, 3], params)) if w_start is None else w_start)
    x0 = np.empty((len(starts), 8))
    x0[:, :6] = xs
    x0[:, 6] = w_h[starts]
    x0[:, 7] = st_h[starts]
    cols = np.asarray(starts)[:, None] + np.arange(n_steps)[None, :]
    useg = ue[np.minimum(cols, nk - 1)]
    ub = ue[np.maximum(np.asarray(starts) - 1, 0)]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        states = simulate_grid(x0, useg, prep.dt_s, params, eff, 0.0, ub)
    return observe_pose(states, effects)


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
