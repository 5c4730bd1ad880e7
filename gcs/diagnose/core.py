"""The sim-to-real gap diagnosis: where it lies, which effect causes it, how far it shrinks.

Pure (no I/O, no clocks except `elapsed_s`; an optional `progress(str)` callback). The
independent fits go through an optional `pmap` (`PMap`; the CLI passes a process pool's map),
in a fixed order, so the result does not depend on it.

Method (research note section 7, condensed to what runs in seconds):

1. Split: identification data and held-out data (the `--validate` log, else every third block
   of `BLOCK_S` seconds of the log is held out, so a time trend such as battery sag is seen
   on both sides).
2. Nominal fit of the seven `SYSID_PARAMS` on k-step windows of the identification data
   (`fit.fit`; `tau_delta` within a factor `fit.TAU_DELTA_SPAN` of the profile, since a free
   steering lag absorbs latency and slew limits): first from the data-derived start states, then (`NOMINAL_BURN_PASSES`) on
   windows whose start state the model estimates from their first `BURN_S` (re-estimated,
   linearised, for every parameter set: fitting from the noisy data-derived states biases the
   parameters, errors in variables). Baseline gap on the held-out windows: k-step-ahead
   prediction (default 2 s, windows every 0.25 s, each from a burn-in state estimate; after a
   gap in the command record a window is masked, and it needs the first half), RMS of
   the position error over all predicted samples (`rmse_xy`, m) and of the yaw error
   (`rmse_yaw`, rad); also "free run" = 10 s open-loop segments. The k-step noise floor
   (`kstep_floor`: what a perfect model scores under this log's noise, from a noise twin) gives
   the model-attributable gap `gap_xy = sqrt(rmse_xy^2 - floor^2)`; `shrink_pct` is its shrink
   (headline), `shrink_raw_pct` that of `rmse_xy`.
3. Where: body-frame channels (longitudinal, lateral, heading), regimes (windows split by
   |steering|, steering changes, throttle level and changes, speed, lateral acceleration,
   time in run: share of the squared error against share of the time), time bins, and the
   0.5 s-ahead residual's whiteness and its cross-correlation with the inputs (peak lag).
4. Which: every catalogue effect (`model.EFFECT_INTERNAL`) is fitted together with the nominal
   parameters, warm-started from the best point of a coarse profile of the effect parameter
   (around the nominal fit, around it with the profile's `tau_delta`, and around the profile's
   own values when the nominal fit left them far behind, whose grid points get burn-in start
   states of their own); scored on the
   held-out windows. Relevant when the raw held-out shrink is at least `MIN_SHRINK_PCT`, the
   removed error sqrt(MSE_before - MSE_after) at least `min_removed` (max(1 mm, 0.3 x k-step
   floor)) and the fitted value is physically 'on' (`_material`); significant when, besides,
   the block bootstrap of the held-out improvement (blocks of overlapping windows, at least
   12 blocks) gives p < alpha / (number of relevant candidates). Greedy forward selection
   adds effects while the gain over the current model passes the same rule. A second path
   starts from the best relevant single effect that is not the first pick (two effects acting
   together can each fit poorly alone, and a third effect can be the best single proxy); its
   pair replaces the first path when it beats it on held-out data (p < alpha), and beats the
   nominal model and each of its two effects' single fits (each effect is needed). When no
   single effect is significant, a third path grows a pair the same way from the single that
   fits the identification data best (latency and a slew limit together: each alone
   overshoots and loses on held-out data). An addition must also beat the current model
   refitted from the addition's fit without it (its gain may be the other parameters'), and
   an effect parameter pinned at the end of its search range does not count (`_on`). A
   selected set of two or more effects is refitted at the end as long as a refined single
   effect (`Options.nominal_nfev`), and kept when it predicts the held-out data better (not
   when the gap left is below `min_removed`).
5. How far: held-out rmse before/after per candidate and for the selected set.
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np

from rover_model.dynamics_ref import G_MPS2
from rover_model.effects import EFFECT_PARAMS
from rover_model.vehicle import SYSID_PARAMS, VehicleParams

from . import fit as F
from .data import GridLog
from .model import DEFAULT_CANDIDATES, EFFECT_INTERNAL, HELD_INTERNAL, STRUCTURAL, predict_windows, to_contract

BLOCK_S = 20.0
N_BOOT = 2000
ALPHA = 0.05
MIN_SHRINK_PCT = 5.0
"""Minimum raw held-out rmse shrink (%) for an effect to count (besides the bootstrap p)."""
MIN_REMOVED_M = 0.001
MIN_REMOVED_FLOOR_FRAC = 0.3
"""Materiality in absolute terms: the held-out error an effect removes, sqrt(MSE_before -
MSE_after) (m, xy), must reach max(MIN_REMOVED_M, MIN_REMOVED_FLOOR_FRAC * k-step noise floor).
A statistically significant but sub-millimetre improvement (a timing artefact of the log, an
integrator detail of the simulator that wrote it) is not an effect worth reporting."""


def removed_xy(ref: "Score", new: "Score") -> float:
    """Held-out xy error removed by `new` over `ref` (m): sqrt(max(MSE_ref - MSE_new, 0))."""
    a = ref.sse_xy.sum() / max(ref.count.sum(), 1)
    b = new.sse_xy.sum() / max(new.count.sum(), 1)
    return float(math.sqrt(max(a - b, 0.0)))


def min_removed(floor: float) -> float:
    return max(MIN_REMOVED_M, MIN_REMOVED_FLOOR_FRAC * (floor if np.isfinite(floor) else 0.0))


PROXY_RATIO = 0.5
"""A selected effect counts as a cause of the gap only if the held-out error it removed when
it was added, sqrt(MSE_before - MSE_after), is at least this multiple of the model-
attributable gap the whole selection leaves (`gap_xy` of the final model); the others are
refused as proxies (`_prune_proxies`) and the rest of the gap is reported as unexplained. The
cause of a gap removes most of it (a withheld effect, alone or in a pair, leaves a gap at the
noise floor, so the ratio is large); an effect that removes a sliver of a gap the catalogue
cannot explain is a proxy: its fitted form correlates with part of a structure it does not
describe (a forward 'marker offset' of several centimetres standing in for a tyre or a
drivetrain the model lacks), and its parameter is no estimate. The test is against the gap
the selection leaves, not the one in front of the addition: a real effect that opens the way
for another (each removing a part of a large gap) is kept when together they leave less."""


def is_proxy(removed: float, gap_left: float) -> bool:
    """An effect that removed `removed` (m) of a gap of which `gap_left` (m) stays unexplained
    is a proxy (`PROXY_RATIO`)."""
    return removed < PROXY_RATIO * gap_left


NOTHING_LEFT_FLOOR_FRAC = 0.75
"""Nothing is left to explain when the model-attributable gap is below max(`min_removed`,
this share of the k-step noise floor): the held-out error is then within 25 % of what a
perfect model shows under the log's noise."""
UNEXPLAINED_PCT = 50.0
"""Below this shrink of the model-attributable gap (and with a gap above 'nothing left') the
gap counts as unexplained (the catalogue explains less than half of it); any rest above
'nothing left' is reported with where it lies and what it correlates with."""


def nothing_left(gap_xy: float, floor: float) -> bool:
    f = floor if np.isfinite(floor) else 0.0
    return gap_xy <= max(min_removed(floor), NOTHING_LEFT_FLOOR_FRAC * f)


MAX_EFFECTS = 3
SCREEN_TOP = 2
"""Forward selection fits only the best `SCREEN_TOP` additions of a profile screen."""
REFINE_TOP = 2
SCREEN_NFEV = 3
SCREEN_WINDOWS = 30
"""The short screening fits of forward selection use this many identification windows."""
MAX_EVAL_WINDOWS = 120
"""Held-out windows at most (the stride grows beyond `Options.eval_stride_s` on long logs)."""
LAG_HINT_FACTOR = 10.0
"""A nominal `tau_delta` above this multiple of the profile's (and above two grid steps, where
it starts to show) gets a sentence: a steering lag the profile lacks (a short latency or slew
limit absorbed by the free time constant)."""
NOMINAL_BURN_PASSES = 2
"""Nominal fit: from the data-derived start states, then this many passes on burn-in states."""
WEAK_SINGLE_PCT = 50.0
"""A selected single effect removing less of the gap than this (%) may stand in for two effects
acting together: the pair path from the best identification fit is tried against it."""

PMap = Callable[[Callable, list], "Iterable"]
"""`pmap(fn, tasks)`: fn applied to each task, results in task order (the builtin `map`, or a
process pool's `map`: the shell's choice; every task is a pure function of picklable data)."""

PROFILE_GRID: dict[str, list[dict[str, float]]] = {
    "latency": [{"delay_s": v} for v in (0.03, 0.07, 0.12, 0.2, 0.3)],
    "steering_rate_limit": [{"inv_rate": v} for v in (0.25, 0.5, 1.0, 2.0, 3.0)],
    "steering_nonlinearity": [{"inv_dmax": v} for v in (2.5, 4.0, 6.0, 8.0)],
    "steering_offset": [{"offset_rad": v} for v in (-0.04, 0.0, 0.04)],
    "throttle_deadband": [],   # filled per profile (units)
    "battery_sag": [{"sag_per_s": v} for v in (0.0005, 0.0015, 0.003)],
    "tire_saturation": [],     # filled per profile (mass)
    "marker_offset": [{"forward_m": f, "left_m": 0.0} for f in (-0.08, 0.0, 0.08)],
    "steering_asymmetric": [{"inv_left": a, "inv_right": b, "trim_offset_rad": 0.0}
                            for a, b in ((3.0, 3.0), (2.5, 5.0), (5.0, 2.5), (4.0, 7.0), (7.0, 4.0))],
    "tire_pacejka": [],        # filled per profile (mass, axle loads)
    "rolling_friction": [],    # filled per profile (weight)
    "motor_force": [],         # filled per profile (slip force, units)
    "steering_drag": [],       # filled per profile (weight)
    "viscous_friction": [],    # filled per profile (mass)
    "tire_balance": [{"rear_bias": b} for b in (-0.3, 0.15, 0.3, 0.5)],
    "drivetrain": [{"lag_s": lag, "inv_vfree": iv} for lag, iv in
                   ((0.05, 0.0), (0.15, 0.0), (0.0, 0.8), (0.1, 1.5))],
    "pose_time_offset": [{"pose_lag_s": v} for v in (-0.03, -0.07, -0.12)],
}
NESTED: dict[str, tuple[str, ...]] = {
    "steering_asymmetric": ("steering_nonlinearity", "steering_offset"),
    "tire_pacejka": ("tire_saturation",),
}
"""A generalisation -> the simpler entries it contains (or nearly: a Pacejka curve and a
tanh-capped linear tyre): it is significant only when it also beats each of them that is
significant on held-out data (p < ALPHA), so the simpler entry is reported when it suffices."""


@dataclass
class Options:
    horizon_s: float = 2.0
    eval_stride_s: float = 0.25
    fit_horizon_s: float = 2.0
    fit_stride_s: float = 1.0
    max_fit_windows: int = 60
    nominal_nfev: int = 25
    effect_nfev: int = 10
    seed: int = 0
    effects: tuple = DEFAULT_CANDIDATES
    burn_s: float = 1.0
    fixed: dict = field(default_factory=dict)
    """Effects held in the model (internal names, `EFFECT_INTERNAL`; `fixed_internal` converts
    the contract's): the nominal model is the profile with these, and the diagnosis looks for
    what is left beyond them."""
    measured: dict = field(default_factory=dict)
    """Effects measured on the identification data outside the fit ({effect: contract
    parameters}, e.g. the drive from the force balance, `gcs.ident.drive_force`): tried as one
    step before the catalogue's candidates (the nominal refitted around it), judged by the
    selection rule against the nominal model; when it passes, the catalogue's selection also
    runs on top of it, and that path is kept when its final model predicts the held-out data
    better than the selection without it."""
    measured_label: str = "the measured effects"
    """How the sentences name `measured`."""


def fixed_internal(effects: dict[str, dict[str, float]]) -> dict[str, float]:
    """{effect: {contract parameter: value}} -> internal values (`EFFECT_INTERNAL`; the
    parameters correspond in order, an `inv_` one is the reciprocal, 0 = off = infinity), and
    the held-only parameters (`HELD_INTERNAL`) by name."""
    out = {}
    for eff, params in effects.items():
        for p_int, p_con in zip(EFFECT_INTERNAL[eff], _CONTRACT[eff]):
            v = float(params.get(p_con, 0.0))
            out[p_int] = (1.0 / v if v > 0 else 0.0) if p_int.startswith("inv_") else v
        for p_con, p_int in HELD_INTERNAL.get(eff, {}).items():
            out[p_int] = float(params.get(p_con, 0.0))
    return out


def fixed_contract(fixed: dict[str, float]) -> dict[str, dict[str, float]]:
    """Internal values of whole effects -> {effect: contract parameters}."""
    return {eff: to_contract(eff, {k: fixed[k] for k in names + tuple(HELD_INTERNAL.get(eff, {}).values())
                                   if k in fixed})
            for eff, names in EFFECT_INTERNAL.items() if all(k in fixed for k in names)}


def _profile_grid(effect: str, base: VehicleParams) -> list[dict[str, float]]:
    if effect == "throttle_deadband":
        span = base.throttle_max - base.throttle_trim
        return [{"deadband": f * span} for f in (0.05, 0.1, 0.2)]
    if effect == "tire_saturation":
        return [{"inv_fmax": 1.0 / (f * base.C_alpha)} for f in (0.02, 0.04, 0.08, 0.16)]
    if effect == "tire_pacejka":
        # peaks of f times the profile's C_alpha per axle (its linear force at a slip of f
        # rad), up to half a radian: from low peaks only, the fit can stay in a soft-tyre basin
        # (C_alpha soft, peaks a fraction of the load) beside a better fit of the identification
        # data with peaks near the load, which a start from a high peak finds
        w = base.m * G_MPS2 / base.wheelbase
        return [{"inv_mu_front": w * base.l_r / (f * base.C_alpha),
                 "inv_mu_rear": w * base.l_f / (f * base.C_alpha)} for f in (0.03, 0.06, 0.12, 0.25, 0.5)]
    if effect == "rolling_friction":
        return [{"force_n": f * base.m * G_MPS2} for f in (0.02, 0.05, 0.1, 0.2)]
    if effect == "motor_force":
        span = base.throttle_max - base.throttle_trim
        return [{"gain_n_per_unit": f * base.C_sigma / span} for f in (1.0, 2.0, 4.0, 8.0)]
    if effect == "steering_drag":
        return [{"steer_drag": f * base.m * G_MPS2} for f in (0.1, 0.3, 0.6)]
    if effect == "viscous_friction":
        return [{"viscous": f * base.m} for f in (0.2, 0.5, 1.0, 2.0)]
    return PROFILE_GRID[effect]


def split_blocks(g: GridLog) -> tuple[list, list]:
    """A log diagnosed on its own: its identification and held-out blocks, [(t0, t1) (s), ...]
    on the log's clock (every third of about `BLOCK_S` held out)."""
    t0, t1 = float(g.t[0]), float(g.t[-1])
    nb = max(3, int(round((t1 - t0) / BLOCK_S)))
    edges = np.linspace(t0, t1 + 1e-9, nb + 1)
    ident, held = [], []
    for i in range(nb):
        (held if i % 3 == 1 else ident).append((float(edges[i]), float(edges[i + 1])))
    return ident, held


def _thin(w: F.Windows, n_max: int) -> F.Windows:
    if w.starts.size <= n_max:
        return w
    idx = np.round(np.linspace(0, w.starts.size - 1, n_max)).astype(int)
    return F.Windows(w.g, w.starts[idx], w.k_steps, None if w.x0 is None else w.x0[idx], w.nb,
                     None if w.free_wheel is None else w.free_wheel[idx])


# --- scoring -------------------------------------------------------------------------------

@dataclass
class Score:
    """Held-out k-step errors of one model. Per window: sse_xy, sse_yaw, count (S,);
    err (S, K+1, 3) world-frame errors (NaN unmeasured)."""

    sse_xy: np.ndarray
    sse_yaw: np.ndarray
    count: np.ndarray
    err: np.ndarray

    @classmethod
    def of_errors(cls, err: np.ndarray) -> "Score":
        """The score of window errors (S, K+1, 3) (NaN samples not counted)."""
        ok = np.isfinite(err).all(axis=-1)
        e0 = np.where(ok[..., None], err, 0.0)
        # a diverging candidate's finite but huge errors square to inf: it scores infinitely
        # badly, which is what it is (no warning)
        with np.errstate(over="ignore"):
            return cls(np.sum(e0[..., 0] ** 2 + e0[..., 1] ** 2, axis=1), np.sum(e0[..., 2] ** 2, axis=1),
                       ok.sum(axis=1).astype(float), err)

    def take(self, mask: np.ndarray) -> "Score":
        """The score of the windows of `mask` only."""
        return Score(self.sse_xy[mask], self.sse_yaw[mask], self.count[mask], self.err[mask])

    @property
    def rmse_xy(self) -> float:
        return float(math.sqrt(self.sse_xy.sum() / max(self.count.sum(), 1)))

    def gap_xy(self, floor: float) -> float:
        """Model-attributable part: sqrt(MSE - floor^2), floor = measurement noise RMS (m)."""
        mse = self.sse_xy.sum() / max(self.count.sum(), 1)
        return float(math.sqrt(max(mse - (floor ** 2 if np.isfinite(floor) else 0.0), 0.0)))

    @property
    def rmse_yaw(self) -> float:
        return float(math.sqrt(self.sse_yaw.sum() / max(self.count.sum(), 1)))


BURN_S = 1.0
"""Each held-out window's start state is estimated by the model itself from the preceding
`BURN_S` of data (Gauss-Newton on the six body states, from the data-derived state), so the
k-step prediction after it starts from a model-consistent, low-noise state."""


GUESS_REACH = 8
"""A burn-in starts from the nearest data-derived state within this many grid steps."""


def _guess_index(g: GridLog, sb: np.ndarray, reach: int = GUESS_REACH) -> np.ndarray:
    """Nearest index to each sb (within `reach`) with a data-derived state; -1 if none."""
    fin = np.isfinite(g.est).all(axis=1)
    out = np.full(sb.shape, -1)
    for d in sorted(range(-reach, reach + 1), key=abs):
        j = sb + d
        ok = (out < 0) & (j >= 0) & (j < len(g))
        ok[ok] = fin[j[ok]]
        out[ok] = j[ok]
    return out


WHEEL_PRIOR_FIXED = 1e3
"""Elsewhere: the offset is held at 0 (the command history is recorded)."""
WHEEL_STEP_MAX = 20.0


def wheel_in_doubt(base, vals, g: GridLog, sb: np.ndarray) -> np.ndarray:
    """(S,) where the wheel speed the model carries over from the command history is in doubt:
    within three wheel time constants after a gap of the command record across which the
    throttle changed. Only there is the burn-in's wheel-speed offset free: elsewhere it would
    only add start-state noise (1 s of burn-in sees it poorly)."""
    tau_w = float(np.asarray(vals.get("tau_omega", [base.tau_omega]))[0])
    n_mem = int(math.ceil(3.0 * tau_w / g.dt))
    doubt = np.zeros(sb.shape, bool)
    if g.throttle_changed_unseen is not None:
        unk = np.concatenate([[0], np.cumsum(g.throttle_changed_unseen)])
        doubt |= unk[np.minimum(sb + 1, len(g))] - unk[np.clip(sb - n_mem, 0, len(g))] > 0
    return doubt


def burnin_guess(g: GridLog, sb: np.ndarray) -> np.ndarray:
    """(S, 6) first guesses of the measured point's state at `sb`: the nearest data-derived
    state (`_guess_index`), moved to `sb` along its own velocity."""
    gi = _guess_index(g, sb)
    est = g.est[gi].copy()
    dtg = (sb - gi) * g.dt
    c0, s0 = np.cos(est[:, 2]), np.sin(est[:, 2])
    est[:, 0] += (c0 * est[:, 3] - s0 * est[:, 4]) * dtg
    est[:, 1] += (s0 * est[:, 3] + c0 * est[:, 4]) * dtg
    est[:, 2] += est[:, 5] * dtg
    return est


def _burnin_states(base, vals, g: GridLog, sb: np.ndarray, nb: int, iters: int = 3) -> np.ndarray:
    """(S, 7) start states at `sb` estimated by the model `vals` from the `nb` steps after:
    the six body states (CoG) and an offset on the wheel speed (rad/s, `model.predict_windows`)."""
    est = burnin_guess(g, sb)
    f = float(vals.get("forward_m", np.zeros(1))[0])
    l_ = float(vals.get("left_m", np.zeros(1))[0])
    x = est.copy()
    if f or l_:
        c, s_ = np.cos(est[:, 2]), np.sin(est[:, 2])
        x[:, 0] = est[:, 0] - f * c + l_ * s_
        x[:, 1] = est[:, 1] - f * s_ - l_ * c
        x[:, 3] = est[:, 3] + est[:, 5] * l_
        x[:, 4] = est[:, 4] - est[:, 5] * f
    # the seventh state: an offset on the wheel speed the model carries over from the log's
    # command history (wrong after a gap in the command record, or when a rover at rest at the
    # log start was taken for moving)
    x = np.concatenate([x, np.zeros((x.shape[0], 1))], axis=1)
    meas = g.pose[sb[:, None] + np.arange(nb + 1)[None, :]]
    h = np.array([1e-3] * 6 + [1e-2])
    lim = np.array([0.5] * 6 + [WHEEL_STEP_MAX])
    prior = np.zeros((sb.size, h.size))
    prior[:, 6] = np.where(wheel_in_doubt(base, vals, g, sb), F.WHEEL_PRIOR, WHEEL_PRIOR_FIXED)
    return gauss_newton_states(x, lambda xs: predict_windows(base, vals, g, sb, nb, x0=xs), meas, h,
                               lim, prior, iters)


def gauss_newton_states(x: np.ndarray, poses_of: Callable[[np.ndarray], np.ndarray], meas: np.ndarray,
                        h: np.ndarray, lim: np.ndarray, prior: np.ndarray, iters: int = 3) -> np.ndarray:
    """The burn-in's start-state estimate: Gauss-Newton from x (S, n) on the measured poses
    `meas` (S, M, 3) of each window, `poses_of(xs)` the predicted poses (V, S, M, 3) of V state
    sets (V, S, n); forward-difference Jacobian (steps `h` (n,)), steps clipped to `lim` (n,),
    cost the squared pose error (yaw in `F.YAW_WEIGHT_M` m/rad) plus sum(prior * x^2) (prior
    (S, n)). Returns the best iterate of each window."""
    mask = np.isfinite(meas).all(axis=-1)
    n_x = h.size
    best_x, best_c = x.copy(), np.full(x.shape[0], np.inf)
    # a parameter set far from the data's diverges on some windows: their costs are inf or nan,
    # never better, and their Gauss-Newton steps are zeroed, so the overflow is no news
    with np.errstate(over="ignore", invalid="ignore"):
        for it in range(iters + 1):
            xs = np.repeat(x[None], n_x + 1 if it < iters else 1, axis=0)
            for j in range(n_x if it < iters else 0):
                xs[j + 1, :, j] += h[j]
            e = F.window_errors(poses_of(xs), meas[None])
            e[..., 2] *= F.YAW_WEIGHT_M
            e = np.where(mask[None, ..., None], e, 0.0).reshape(xs.shape[0], x.shape[0], -1)
            c = np.sum(e[0] ** 2, axis=1) + np.sum(prior * x ** 2, axis=1)
            better = c < best_c
            best_x[better], best_c[better] = x[better], c[better]
            if it == iters:
                break
            jac = (e[1:] - e[0][None]) / h[:, None, None]          # (n, S, M)
            jtj = np.einsum("isk,jsk->sij", jac, jac) + (prior + 1e-6)[:, :, None] * np.eye(n_x)[None]
            jtr = np.einsum("isk,sk->si", jac, e[0]) + prior * x
            step = np.linalg.solve(jtj, jtr[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            x = x - np.clip(step, -lim, lim)
    return best_x


DIVERGED_ERR_M = 10.0
"""The position error (m, per axis) a diverged prediction counts as (`score`)."""


def score(base: VehicleParams, values: dict[str, float], wins: list[F.Windows], burn_s: float = BURN_S) -> Score:
    vals = {k: np.array([v]) for k, v in values.items()}
    parts = []
    for w in wins:
        nb = int(round(burn_s / w.g.dt)) if burn_s > 0 else 0
        if nb > 0:
            sb = w.starts - nb
            x0 = _burnin_states(base, vals, w.g, sb, nb)
            pred = predict_windows(base, vals, w.g, sb, nb + w.k_steps, x0=x0[None])[0][:, nb:]
        else:
            pred = predict_windows(base, vals, w.g, w.starts, w.k_steps)[0]
        parts.append(scored_errors(pred, w.measured()))
    return Score.of_errors(np.concatenate(parts, axis=0) if len(parts) > 1 else parts[0])


def scored_errors(pred: np.ndarray, meas: np.ndarray) -> np.ndarray:
    """(S, K+1, 3) errors of predicted window poses against the measured ones, as the held-out
    score counts them: NaN where unmeasured and at the start sample (the data itself); a
    prediction that diverged where the pose is measured is an error, not a gap in the data:
    counted as DIVERGED_ERR_M, so a diverging model never scores better."""
    e = F.window_errors(pred, meas)
    bad = ~np.isfinite(pred).all(axis=-1) & np.isfinite(meas).all(axis=-1)
    e[bad] = (DIVERGED_ERR_M, DIVERGED_ERR_M, math.pi)
    e[:, 0] = np.nan
    return e


N_TWINS = 2
"""Noise twins averaged for the k-step floor (`kstep_floor`)."""


def kstep_floor(base: VehicleParams, values: dict, wins: list[F.Windows], rng: np.random.Generator,
                burn_s: float = BURN_S, n_twins: int = N_TWINS) -> float:
    """The held-out k-step error (m, RMS xy) of a PERFECT model under this log's noise.

    A noise twin: the model `values` is simulated open loop on the log's own (gridded) commands,
    sampled at the log's own pose stamps with Gaussian noise of the raw rows' robust noise std
    (`GridLog.row_noise_std`; `noise_std` if absent), the twin
    goes through the same preparation (outlier rejection, data-derived states) and the same
    scoring (burn-in state estimate, k-step windows at the same indices) with the generating
    model. Its error is what no model can remove: the pose noise (sqrt(2) sigma) plus the
    start-state error the noise causes, which grows along the horizon. 0 for noise-free logs.
    """
    from rover_model.dynamics import simulate_grid

    from .data import prepare

    g = wins[0].g
    raw = g.row_t is not None and g.row_noise_std is not None and np.all(np.isfinite(g.row_noise_std))
    sd = np.asarray(g.row_noise_std if raw else np.nan_to_num(np.asarray(g.noise_std, float), nan=0.0), float)
    if not np.any(sd > 0):
        return 0.0
    nom = {k: v for k, v in values.items() if k in SYSID_PARAMS}
    # the twin at the log's own pose stamps (the grid interpolation is part of the processing);
    # simulated on a 2x finer grid: linear interpolation to the stamps then errs by < 0.2 mm
    sub = 2
    u_f = np.repeat(g.u, sub, axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        states = simulate_grid(np.zeros(8), u_f, g.dt / sub, base.replace(**nom))
    t_f = g.t[0] + np.arange(states.shape[0]) * (g.dt / sub)
    if raw:
        t_rows = g.row_t[(g.row_t >= t_f[0]) & (g.row_t <= t_f[-1])]
    else:
        t_rows = np.concatenate([g.t, g.t[-1:] + g.dt])
    pose = np.stack([np.interp(t_rows, t_f, states[:, j]) for j in range(3)], axis=1)
    u_rows = g.u[np.clip(np.searchsorted(g.t, t_rows + 1e-9, side="right") - 1, 0, len(g) - 1)]
    if not np.isfinite(pose).all():
        return float("nan")
    # the command record as the log had it: rows without a pose at the grid steps whose
    # commands were recorded (the log's own rows of dropped stale frames still carried them)
    known = (g.u_known if g.u_known is not None else np.ones(len(g), bool)) & (g.t > t_rows[0]) & (g.t < t_rows[-1])
    t_all = np.concatenate([t_rows, g.t[known]])
    order = np.argsort(t_all, kind="stable")
    t_all = t_all[order]
    u_all = np.concatenate([u_rows, g.u[known]])[order]
    mse = []
    for _ in range(n_twins):
        noisy = pose + rng.normal(size=pose.shape) * sd[None, :]
        noisy_all = np.concatenate([noisy, np.full((int(known.sum()), 3), np.nan)])[order]
        try:
            tw = prepare(t_all - t_rows[0], noisy_all, u_all, g.units, dt_s=g.dt)
        except ValueError:
            return float("nan")
        off = int(round((t_rows[0] - g.t[0]) / g.dt))
        if off < 0 or abs(t_rows[0] - g.t[0] - off * g.dt) > 1e-6 or off + len(tw) < len(g) - 1:
            return float("nan")
        tws = []
        for w in wins:
            st = w.starts - off
            keep = (st - int(round(burn_s / g.dt)) >= 0) & (st + w.k_steps < len(tw))
            tws.append(F.Windows(tw, st[keep], w.k_steps))
        sc = score(base, nom, tws, burn_s)
        mse.append(sc.sse_xy.sum() / max(sc.count.sum(), 1))
    return float(math.sqrt(np.mean(mse)))


BURN_MIN_VALID = 0.8
"""A window counts only if at least this share of its burn-in poses (and of the first quarter
of its burn-in) is measured: a start state estimated across a packet loss can be centimetres
off, and a perfect model would then score like a wrong one."""


def _with_burnin(w: F.Windows, burn_s: float) -> F.Windows:
    """Keep the windows whose burn-in start has a data-derived state and whose burn-in
    segment is measured well enough (`BURN_MIN_VALID`)."""
    nb = int(round(burn_s / w.g.dt))
    sb = w.starts - nb
    ok = sb >= 0
    ok[ok] = _guess_index(w.g, sb[ok]) >= 0
    fin = np.isfinite(w.g.pose).all(axis=1)
    q = max(1, (nb + 1) // 4)
    for i in np.flatnonzero(ok):
        seg = fin[sb[i]: w.starts[i] + 1]
        ok[i] = seg.mean() >= BURN_MIN_VALID and seg[:q].mean() >= 0.5
        if w.g.u_known is not None:
            ok[i] &= bool(np.all(w.g.u_known[sb[i]: w.starts[i] + 1]))
    return F.Windows(w.g, w.starts[ok], w.k_steps)


def bootstrap_shrink(ref: Score, new: Score, block: int, rng: np.random.Generator,
                     n_boot: int = N_BOOT) -> tuple[float, float, float]:
    """Block bootstrap over consecutive held-out windows of the xy-rmse shrink (%).
    Returns (p-value of shrink <= 0, 5th and 95th percentile)."""
    n = ref.sse_xy.size
    nb = max(1, int(math.ceil(n / block)))
    edges = np.minimum(np.arange(nb + 1) * block, n)
    a = np.add.reduceat(ref.sse_xy, edges[:-1])
    b = np.add.reduceat(new.sse_xy, edges[:-1])
    pick = rng.integers(0, nb, size=(n_boot, nb))
    sa, sb = a[pick].sum(axis=1), b[pick].sum(axis=1)
    shrink = 100.0 * (1.0 - np.sqrt(sb / np.maximum(sa, 1e-30)))
    return float(np.mean(shrink <= 0.0)), float(np.percentile(shrink, 5)), float(np.percentile(shrink, 95))


def _shrink(ref: float, new: float) -> float:
    return 100.0 * (1.0 - new / ref) if ref > 0 else 0.0


# --- where ---------------------------------------------------------------------------------

def _window_features(g_list: list[GridLog], wins: list[F.Windows], base: VehicleParams) -> dict:
    """Per held-out window: the regime variables (`REGIME_UNITS`), means over the window (the
    steering and throttle rates: largest step change per second)."""
    s_span = max(base.steer_max - base.steer_trim, base.steer_trim - base.steer_min)
    t_span = base.throttle_max - base.throttle_trim
    feats: dict[str, list] = {k: [] for k in REGIME_UNITS}
    for w in wins:
        g = w.g
        idx = np.minimum(w.starts[:, None] + np.arange(w.k_steps + 1)[None, :], len(g) - 1)
        us = (g.u[idx, 0] - base.steer_trim) / s_span
        ut = (g.u[idx, 1] - base.throttle_trim) / t_span
        est = g.est[idx]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # a window without data-derived states
            feats["abs_steer"].append(np.nanmean(np.abs(us), axis=1))
            feats["steer_rate"].append(np.nanmax(np.abs(np.diff(us, axis=1)), axis=1) / g.dt)
            feats["throttle"].append(np.nanmean(ut, axis=1))
            feats["throttle_change"].append(np.nanmax(np.abs(np.diff(ut, axis=1)), axis=1) / g.dt)
            feats["speed"].append(np.nanmean(np.abs(est[..., 3]), axis=1))
            feats["lat_acc"].append(np.nanmean(np.abs(est[..., 3] * est[..., 5]), axis=1))
            feats["yaw_rate"].append(np.nanmean(np.abs(est[..., 5]), axis=1))
            feats["slip"].append(np.nanmean(np.abs(_slip_proxy(est[..., 3], est[..., 4])), axis=1))
        feats["t_start"].append(g.t[w.starts])
    return {k: np.concatenate(v) for k, v in feats.items()}


SLIP_MIN_SPEED = 0.3
"""Below this |vx| (m/s) the slip proxy is 0: the side-slip angle of a slow car is mostly the
noise of the data-derived velocities."""


def _slip_proxy(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """Body side-slip angle atan(vy/|vx|) (rad) of the measured point, 0 below `SLIP_MIN_SPEED`."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.abs(vx) >= SLIP_MIN_SPEED, np.arctan2(vy, np.abs(vx)), 0.0)


REGIME_UNITS = {
    "abs_steer": "of full scale", "steer_rate": "full scale/s", "throttle": "of full scale",
    "throttle_change": "full scale/s", "speed": "m/s", "lat_acc": "m/s^2", "yaw_rate": "rad/s",
    "slip": "rad", "t_start": "s",
}
"""The regime variables of `where` and their units (steering and throttle relative to the
profile's trim-to-limit span)."""
REGIME_NAMES = {
    "abs_steer": "|steering|", "steer_rate": "steering rate", "throttle": "throttle",
    "throttle_change": "throttle rate", "speed": "speed", "lat_acc": "lateral acceleration",
    "yaw_rate": "|yaw rate|", "slip": "side slip", "t_start": "time in run",
}
REGIME_BINS = 4
"""Quantile bins per regime variable in `where`'s `by_regime_bins`."""


REGIME_PHRASES = {
    "abs_steer": "at large |steering|", "steer_rate": "during steering transients",
    "throttle": "at high throttle", "throttle_change": "during throttle changes",
    "speed": "at high speed", "lat_acc": "at high lateral acceleration",
    "yaw_rate": "at high yaw rate", "slip": "at large side slip",
    "t_start": "in the last third of the run",
}
REGIME_LABELS = {
    "abs_steer": ("large |steering|", "small |steering|"),
    "steer_rate": ("steering transients", "steady steering"),
    "throttle": ("high throttle", "low throttle"),
    "throttle_change": ("throttle changes", "steady throttle"),
    "speed": ("high speed", "low speed"),
    "lat_acc": ("high lateral acceleration", "low lateral acceleration"),
    "yaw_rate": ("high yaw rate", "low yaw rate"),
    "slip": ("large side slip", "small side slip"),
    "t_start": ("late in the run", "early in the run"),
}


def where(sc: Score, wins: list[F.Windows], base: VehicleParams, n_time_bins: int = 10) -> dict:
    """Localise the held-out gap: body-frame channels, regimes, time bins."""
    err = sc.err
    meas = np.concatenate([w.measured() for w in wins], axis=0)
    psi = meas[..., 2]
    c, s = np.cos(psi), np.sin(psi)
    e_lon = c * err[..., 0] + s * err[..., 1]
    e_lat = -s * err[..., 0] + c * err[..., 1]
    ok = np.isfinite(e_lon) & np.isfinite(err[..., 2])
    sl, st = np.nansum(np.where(ok, e_lon ** 2, 0)), np.nansum(np.where(ok, e_lat ** 2, 0))
    n = max(ok.sum(), 1)
    by_channel = {
        "longitudinal_m": math.sqrt(sl / n), "lateral_m": math.sqrt(st / n),
        "heading_rad": math.sqrt(np.nansum(np.where(ok, err[..., 2] ** 2, 0)) / n),
        "longitudinal_share": float(sl / max(sl + st, 1e-30)),
        "lateral_share": float(st / max(sl + st, 1e-30)),
    }
    # error growth with the horizon
    k = err.shape[1]
    lag = np.arange(k) * wins[0].g.dt
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # lag 0 is never scored (NaN column)
        per_k = np.sqrt(np.nanmean(err[..., 0] ** 2 + err[..., 1] ** 2, axis=0))
    by_horizon = [{"lag_s": float(lag[i]), "rmse_xy": float(per_k[i])}
                  for i in range(1, k, max(1, (k - 1) // 8))]
    feats = _window_features([w.g for w in wins], wins, base)
    total = max(sc.sse_xy.sum(), 1e-30)
    regimes = []
    for name, vals in feats.items():
        fin = np.isfinite(vals)
        if fin.sum() < 6 or np.nanstd(vals) < 1e-9:
            continue
        thr = np.nanpercentile(vals, 66.7)
        hi = fin & (vals > thr)
        if hi.sum() < 2 or (~hi).sum() < 2:
            continue
        for label, m in ((REGIME_LABELS[name][0], hi),):
            cnt = max(sc.count[m].sum(), 1)
            regimes.append({"regime": label, "variable": name, "phrase": REGIME_PHRASES[name],
                            "threshold": float(thr),
                            "share": float(sc.sse_xy[m].sum() / total),
                            "time_share": float(sc.count[m].sum() / max(sc.count.sum(), 1)),
                            "rmse_xy": float(math.sqrt(sc.sse_xy[m].sum() / cnt)),
                            "rmse_xy_rest": float(math.sqrt(sc.sse_xy[~m].sum() / max(sc.count[~m].sum(), 1)))})
    regimes.sort(key=lambda r: -(r["share"] / max(r["time_share"], 1e-9)))
    ts = feats["t_start"]
    edges = np.linspace(ts.min(), ts.max() + 1e-9, n_time_bins + 1)
    by_time = []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (ts >= a) & (ts < b)
        if m.any():
            by_time.append({"t0": float(a), "t1": float(b),
                            "rmse_xy": float(math.sqrt(sc.sse_xy[m].sum() / max(sc.count[m].sum(), 1)))})
    w_lon = np.sum(np.where(ok, e_lon ** 2, 0.0), axis=1)
    w_lat = np.sum(np.where(ok, e_lat ** 2, 0.0), axis=1)
    st_all = np.concatenate([w.starts for w in wins])
    step = float(np.median(np.diff(np.sort(st_all)))) if st_all.size > 1 else 1.0
    overlap = max(1.0, wins[0].k_steps / max(step, 1.0))
    bins = regime_bins(feats, sc.sse_xy, sc.count, w_lat / np.maximum(w_lon + w_lat, 1e-30),
                       n_independent=st_all.size / overlap)
    return {"by_channel": by_channel, "by_regime": regimes, "by_time": by_time, "by_horizon": by_horizon,
            "by_regime_bins": bins, "channel_ranking": _channel_ranking(by_channel)}


COVERAGE_VARS = ("speed", "steer", "throttle")
"""The regime variables `coverage` compares (window means; steering signed, a car's two
steering sides differ, and weighted by the speed: it moves the pose only while the car moves)."""
COVERAGE_REST_MPS = 0.05
"""A window whose mean speed is below this (m/s) is at rest: its steering feature is 0, so the
wheels' angle at a standstill makes no regime of its own."""
COVERAGE_MARGIN = 0.1
"""A held-out window lies outside the identification data on a variable when its mean is
beyond the identification windows' range by more than this share of the variable's spread
over both (so an edge value a little past the last identification window still counts as
covered)."""
COVERAGE_RADIUS = 0.15
"""A held-out window lies outside the identification data's operating points when no
identification window comes within this share of each variable's spread (over both) in all
the variables at once: each variable in range, their combination never driven (a car at rest
with a throttle the identification log only passed through at speed)."""
COVERAGE_MIN_SPREAD = {"speed": 1.0, "steer": 0.2, "throttle": 0.2}
"""The least spread (m/s; share of full scale) `COVERAGE_MARGIN` and `COVERAGE_RADIUS` are
shares of: where both data sets hold a variable nearly constant, a small difference between
them is no new regime."""
EXTRAPOLATED_SHARE = 0.5
"""The sentences say the gap is mostly extrapolation when the windows outside the
identification data carry more than this share of the squared error (more than half, as
`unexplained` counts a gap)."""


def coverage_features(wins: list[F.Windows], base: VehicleParams) -> dict[str, np.ndarray]:
    """Per window: mean speed |vx| (m/s), the speed-weighted mean signed steering (0 at rest,
    `COVERAGE_REST_MPS`) and the mean throttle (shares of the profile's trim-to-limit spans)."""
    s_span = max(base.steer_max - base.steer_trim, base.steer_trim - base.steer_min)
    t_span = base.throttle_max - base.throttle_trim
    out: dict[str, list] = {k: [] for k in COVERAGE_VARS}
    for w in wins:
        g = w.g
        idx = np.minimum(w.starts[:, None] + np.arange(w.k_steps + 1)[None, :], len(g) - 1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # a window without data-derived states
            speed = np.abs(g.est[idx, 3])
            weight = np.nan_to_num(speed)
            mean_speed = np.nanmean(speed, axis=1)
            steer = ((weight * (g.u[idx, 0] - base.steer_trim) / s_span).sum(axis=1)
                     / np.maximum(weight.sum(axis=1), 1e-12))
            out["speed"].append(mean_speed)
            out["steer"].append(np.where(np.isnan(mean_speed), np.nan,
                                         np.where(mean_speed >= COVERAGE_REST_MPS, steer, 0.0)))
            out["throttle"].append(np.nanmean((g.u[idx, 1] - base.throttle_trim) / t_span, axis=1))
    return {k: np.concatenate(v) for k, v in out.items()}


def outside(held: dict[str, np.ndarray], ident: dict[str, np.ndarray]) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """Which held-out windows lie outside the identification data (`coverage_features` of
    both): per variable {variable, ident_lo, ident_hi, held_lo, held_hi, out} (`out`: beyond
    the identification range by more than `COVERAGE_MARGIN` of the spread over both), the mask
    of windows out on any variable, and the joint mask: out on a variable, or no
    identification window within `COVERAGE_RADIUS` of each spread in all the variables at once."""
    rows, scaled_h, scaled_i = [], [], []
    for name in COVERAGE_VARS:
        h, i = held[name], ident[name][np.isfinite(ident[name])]
        if i.size == 0:
            continue
        both = np.concatenate([i, h[np.isfinite(h)]])
        spread = max(float(np.ptp(both)), COVERAGE_MIN_SPREAD.get(name, 0.0)) or 1.0
        margin = COVERAGE_MARGIN * spread
        lo, hi = float(i.min()), float(i.max())
        rows.append({"variable": name, "ident_lo": lo, "ident_hi": hi, "held_lo": float(np.nanmin(h)),
                     "held_hi": float(np.nanmax(h)),
                     "out": np.isfinite(h) & ((h < lo - margin) | (h > hi + margin))})
        scaled_h.append(h / spread)
        scaled_i.append(ident[name] / spread)
    n = next(iter(held.values())).shape[0]
    any_out = np.zeros(n, bool)
    for r in rows:
        any_out |= r["out"]
    if not rows:
        return rows, any_out, any_out
    hh, ii = np.stack(scaled_h, axis=1), np.stack(scaled_i, axis=1)
    ii = ii[np.isfinite(ii).all(axis=1)]
    fin = np.isfinite(hh).all(axis=1)
    near = np.full(n, np.inf)
    if ii.size:
        # the largest per-variable distance (in spreads) to the nearest identification window
        near[fin] = np.abs(hh[fin, None, :] - ii[None, :, :]).max(axis=2).min(axis=1)
    return rows, any_out, any_out | (fin & (near > COVERAGE_RADIUS))


def coverage(sc: Score, held: dict[str, np.ndarray], ident: dict[str, np.ndarray],
             out: Optional[tuple] = None) -> dict:
    """How much of the held-out gap lies where the identification data never went (`outside`;
    `out`: its result for these features, where the caller has it).

    held, ident: `coverage_features` of the held-out and the identification windows. Per
    variable (beyond the identification range) and for "any" of them: the share of the
    held-out windows outside and their share of the squared xy error (`sc.sse_xy`), and
    rmse_xy inside and outside. "joint" adds the windows whose variables are each in range but
    which no identification window comes near in all of them at once, with the ranges of the
    outside windows that carry most of its error (`operating_points`). A model fitted on the
    identification data extrapolates there: its error is no evidence of a missing effect, and
    an effect fitted on the identification data is not checked there."""
    total = max(float(sc.sse_xy.sum()), 1e-30)

    def stats(m):
        n_out, n_in = float(sc.count[m].sum()), float(sc.count[~m].sum())
        return {"window_share": float(m.mean()) if m.size else 0.0,
                "error_share": float(sc.sse_xy[m].sum() / total),
                "rmse_xy_outside": math.sqrt(float(sc.sse_xy[m].sum()) / n_out) if n_out > 0 else None,
                "rmse_xy_inside": math.sqrt(float(sc.sse_xy[~m].sum()) / n_in) if n_in > 0 else None}

    per_var, any_out, joint_out = out if out is not None else outside(held, ident)
    rows = [{"variable": r["variable"], "unit": "m/s" if r["variable"] == "speed" else "of full scale",
             **{k: v for k, v in r.items() if k not in ("variable", "out")}, **stats(r["out"])} for r in per_var]
    joint = {**stats(joint_out), "radius_share": COVERAGE_RADIUS,
             "combined_only": {k: v for k, v in stats(joint_out & ~any_out).items() if k.endswith("_share")},
             "operating_points": operating_points(sc.sse_xy, joint_out & ~any_out,
                                                  {r["variable"]: held[r["variable"]] for r in rows})}
    return {"by_variable": rows, "any": stats(any_out), "joint": joint, "margin_share": COVERAGE_MARGIN}


def covered_shrink(base_sc: Score, final_sc: Score, inside: np.ndarray, floor: float) -> dict:
    """The held-out windows inside the identification data (`inside`, the complement of
    `outside`'s joint mask): their share, rmse_xy before and after, and the shrink of their
    model-attributable gap: what the selected effects do where the identification data could
    determine them (rmse and shrink None without such windows)."""
    if not inside.any():
        return {"window_share": 0.0, "before_rmse_xy": None, "after_rmse_xy": None, "shrink_pct": None}
    b, f = base_sc.take(inside), final_sc.take(inside)
    return {"window_share": float(inside.mean()), "before_rmse_xy": b.rmse_xy, "after_rmse_xy": f.rmse_xy,
            "shrink_pct": _shrink(b.gap_xy(floor), f.gap_xy(floor))}


OPERATING_POINT_SHARE = 0.8
"""`operating_points` describes the outside windows that carry this share of their squared error."""


def operating_points(sse: np.ndarray, out: np.ndarray, feats: dict[str, np.ndarray]) -> dict:
    """Per variable the range {lo, hi} of the windows of `out` that carry `OPERATING_POINT_SHARE`
    of their squared error (largest first): where a person looks for the uncovered regime."""
    idx = np.flatnonzero(out)
    if idx.size == 0:
        return {}
    idx = idx[np.argsort(-sse[idx])]
    cum = np.cumsum(sse[idx])
    keep = idx[:int(np.searchsorted(cum, OPERATING_POINT_SHARE * cum[-1])) + 1]
    return {k: {"lo": float(np.nanmin(v[keep])), "hi": float(np.nanmax(v[keep]))} for k, v in feats.items()}


def _channel_ranking(ch: dict) -> list[dict]:
    """The body-frame position channels, largest share of the squared xy error first."""
    rows = [{"channel": "lateral", "rmse_m": ch["lateral_m"], "share": ch["lateral_share"]},
            {"channel": "longitudinal", "rmse_m": ch["longitudinal_m"], "share": ch["longitudinal_share"]}]
    return sorted(rows, key=lambda r: -r["share"])


def regime_bins(feats: dict, sse: np.ndarray, count: np.ndarray, lat_share: np.ndarray,
                n_bins: int = REGIME_BINS, n_independent: Optional[float] = None) -> list[dict]:
    """The held-out gap by regime: each variable of `feats` ((S,) per window) cut at its
    quantiles into `n_bins` bins; per bin its range, share of the squared error against share
    of the time, rmse_xy and the lateral share of its error. `eta2` is the share of the
    variance of the windows' mean squared error that the bins explain (the correlation ratio:
    1 = the error is a function of the bin, 0 = the same everywhere), `eta2_chance` its mean
    for bins of a variable unrelated to the error, (bins - 1) / (n - 1) for `n_independent`
    windows (overlapping windows share their errors: held-out windows per horizon; default
    every window). Variables ranked by eta2 above chance (their bin counts differ)."""
    total_sse, total_n = float(sse.sum()), float(count.sum())
    if total_n <= 0 or total_sse <= 0:
        return []
    mse = sse / np.maximum(count, 1)
    mbar = total_sse / total_n
    ss_tot = float(np.sum(count * (mse - mbar) ** 2))
    out = []
    for name, vals in feats.items():
        fin = np.isfinite(vals) & (count > 0)
        if fin.sum() < 2 * n_bins or np.nanstd(vals[fin]) < 1e-9:
            continue
        q = np.percentile(vals[fin], np.linspace(0, 100, n_bins + 1))
        tol = 1e-6 * (q[-1] - q[0])
        q = np.where(np.abs(q) <= tol, 0.0, q)   # averaging leaves 1e-12 where a command is 0
        edges = [q[0]]
        for e in q[1:]:
            if e - edges[-1] > tol:
                edges.append(e)
        edges = np.array(edges)
        if edges.size < 3:
            continue
        b = np.clip(np.searchsorted(edges[1:-1], vals, side="right"), 0, edges.size - 2)
        rows, ss_b = [], 0.0
        for i in range(edges.size - 1):
            m = fin & (b == i)
            if not m.any():
                continue
            n_i, s_i = float(count[m].sum()), float(sse[m].sum())
            ss_b += n_i * (s_i / max(n_i, 1) - mbar) ** 2
            ts = n_i / total_n
            rows.append({"lo": float(edges[i]), "hi": float(edges[i + 1]), "windows": int(m.sum()),
                         "time_share": ts, "share": s_i / total_sse,
                         "ratio": (s_i / total_sse) / max(ts, 1e-12),
                         "rmse_xy": math.sqrt(s_i / max(n_i, 1)),
                         "lateral_share": float(np.average(lat_share[m], weights=np.maximum(sse[m], 1e-30)))})
        if len(rows) < 2:
            continue
        worst = max(range(len(rows)), key=lambda i: rows[i]["ratio"])
        n_ind = max(float(n_independent if n_independent is not None else fin.sum()), 2.0)
        out.append({"variable": name, "name": REGIME_NAMES[name], "unit": REGIME_UNITS[name],
                    "eta2": ss_b / ss_tot if ss_tot > 0 else 0.0,
                    "eta2_chance": min(1.0, (len(rows) - 1) / (n_ind - 1)), "worst": worst, "bins": rows})
    out.sort(key=lambda r: -(r["eta2"] - r["eta2_chance"]))   # above chance: bin counts differ
    return out


def residual_correlation(base: VehicleParams, values: dict, g: GridLog, blocks, horizon_s: float = 0.5,
                         max_lag_s: float = 2.0) -> dict:
    """Whiteness of the `horizon_s`-ahead residual and its cross-correlation with the inputs.

    Residual series at every grid step of the held-out data (lateral, longitudinal in the body
    frame, heading); bands 1.96/sqrt(N) (optimistic for coloured signals; indicative only).
    Positive lag = the input leads the residual.
    """
    w = F.make_windows(g, horizon_s, g.dt, blocks=blocks, min_valid=0.9)
    if w.starts.size < 30:
        return {}
    pred = predict_windows(base, {k: np.array([v]) for k, v in values.items()}, g, w.starts, w.k_steps)[0]
    e = F.window_errors(pred[:, -1], w.measured()[:, -1])
    psi = w.measured()[:, -1, 2]
    c, s = np.cos(psi), np.sin(psi)
    chans = {"lateral": -s * e[:, 0] + c * e[:, 1], "longitudinal": c * e[:, 0] + s * e[:, 1],
             "heading": e[:, 2]}
    t_end = w.starts + w.k_steps
    inputs = {"steer": g.u[w.starts, 0], "steer_change": np.gradient(g.u[:, 0])[w.starts],
              "throttle": g.u[w.starts, 1], "throttle_change": np.gradient(g.u[:, 1])[w.starts]}
    contiguous = np.diff(w.starts) == 1
    n = w.starts.size
    max_lag = int(round(max_lag_s / g.dt))
    band = 1.96 / math.sqrt(n)
    out = {"horizon_s": horizon_s, "band": band, "whiteness": {}, "cross_correlation": []}

    def z(x):
        x = np.where(np.isfinite(x), x, np.nan)
        x = x - np.nanmean(x)
        sd = np.nanstd(x)
        return np.nan_to_num(x / sd if sd > 0 else x)

    for cname, ce in chans.items():
        ez = z(ce)
        acf = [float(np.mean(ez[:-L] * ez[L:])) for L in range(1, max_lag + 1)]
        out["whiteness"][cname] = {"acf_lag1": acf[0], "frac_outside_band": float(np.mean(np.abs(acf) > band)),
                                   "acf": acf[:: max(1, max_lag // 20)]}
        for iname, iu in inputs.items():
            uz = z(iu)
            lags = np.arange(-max_lag, max_lag + 1)
            cc = np.array([np.mean(uz[max(0, -L): n - max(0, L)] * ez[max(0, L): n - max(0, -L)])
                           for L in lags])
            j = int(np.argmax(np.abs(cc)))
            out["cross_correlation"].append({"residual": cname, "input": iname,
                                             "peak_lag_s": float(lags[j] * g.dt), "peak": float(cc[j]),
                                             "significant": bool(abs(cc[j]) > band)})
    del t_end, contiguous
    out.update(state_correlation(chans, state_features(base, g, w.starts), w.k_steps))
    return out


STATE_FEATURES = {
    "speed": "speed vx (m/s)", "lon_acc": "longitudinal acceleration (m/s^2)",
    "yaw_rate": "yaw rate (rad/s)", "abs_yaw_rate": "|yaw rate| (rad/s)",
    "lat_acc": "lateral acceleration vx*r (m/s^2)", "abs_lat_acc": "|lateral acceleration| (m/s^2)",
    "steer": "steering (of full scale)", "abs_steer": "|steering| (of full scale)",
    "steer_rate": "steering rate (full scale/s)", "throttle": "throttle (of full scale)",
    "throttle_rate": "throttle rate (full scale/s)", "slip": "side slip atan(vy/|vx|) (rad)",
    "abs_slip": "|side slip| (rad)",
}
"""Candidate state features the residual is correlated with: signed and, where the sign of a
turn flips the sign of its effect on one channel but not on another, also in magnitude."""


def state_features(base: VehicleParams, g: GridLog, idx: np.ndarray) -> dict[str, np.ndarray]:
    """`STATE_FEATURES` at grid indices `idx`: data-derived states, commands relative to the
    profile's trim-to-limit span, rates by central differences (per s)."""
    s_span = max(base.steer_max - base.steer_trim, base.steer_trim - base.steer_min)
    t_span = base.throttle_max - base.throttle_trim
    us = (g.u[:, 0] - base.steer_trim) / s_span
    ut = (g.u[:, 1] - base.throttle_trim) / t_span
    vx, vy, r = g.est[:, 3], g.est[:, 4], g.est[:, 5]
    slip = _slip_proxy(vx, vy)
    lat = vx * r
    full = {"speed": vx, "lon_acc": np.gradient(vx, g.dt) if len(g) > 1 else np.zeros_like(vx),
            "yaw_rate": r, "abs_yaw_rate": np.abs(r), "lat_acc": lat, "abs_lat_acc": np.abs(lat),
            "steer": us, "abs_steer": np.abs(us),
            "steer_rate": np.gradient(us, g.dt) if len(g) > 1 else np.zeros_like(us),
            "throttle": ut, "throttle_rate": np.gradient(ut, g.dt) if len(g) > 1 else np.zeros_like(ut),
            "slip": slip, "abs_slip": np.abs(slip)}
    return {k: np.asarray(v, float)[idx] for k, v in full.items()}


def state_correlation(chans: dict[str, np.ndarray], feats: dict[str, np.ndarray], k_steps: int) -> dict:
    """Pearson r of each residual channel with each state feature (`state_correlation`, largest
    |r| first) and the adjusted R^2 of a linear fit of each channel on all of them together
    (`state_r2`): how much of the residual is a function of the state the model lacks.

    The residuals of windows that start within one horizon of each other share their errors,
    so the significance band counts N / k_steps independent samples (`state_band`)."""
    names = list(feats)
    X = np.stack([feats[k] for k in names], axis=1)
    rows, r2 = [], {}
    for cname, e in chans.items():
        ok = np.isfinite(e) & np.isfinite(X).all(axis=1)
        n = int(ok.sum())
        if n < 30:
            continue
        ez = e[ok] - e[ok].mean()
        sd_e = float(np.sqrt(np.mean(ez ** 2)))
        Xo = X[ok] - X[ok].mean(axis=0)
        sd_x = np.sqrt(np.mean(Xo ** 2, axis=0))
        for j, k in enumerate(names):
            if sd_e <= 0 or sd_x[j] <= 1e-12:
                continue
            rows.append({"residual": cname, "feature": k, "r": float(np.mean(ez * Xo[:, j]) / (sd_e * sd_x[j]))})
        use = sd_x > 1e-12
        p = int(use.sum())
        if sd_e > 0 and p and n > p + 2:
            coef, *_ = np.linalg.lstsq(Xo[:, use], ez, rcond=None)
            res = ez - Xo[:, use] @ coef
            raw = 1.0 - float(np.sum(res ** 2) / np.sum(ez ** 2))
            r2[cname] = max(0.0, 1.0 - (1.0 - raw) * (n - 1) / (n - p - 1))
    n_all = max(int(np.isfinite(X).all(axis=1).sum()), 1)
    band = 1.96 / math.sqrt(max(n_all / max(k_steps, 1), 3.0))
    for row in rows:
        row["significant"] = bool(abs(row["r"]) > band)
    rows.sort(key=lambda row: -abs(row["r"]))
    return {"state_correlation": rows, "state_r2": r2, "state_band": band}


# --- which / how far -------------------------------------------------------------------------

@dataclass
class Candidate:
    effect: tuple[str, ...]
    values: dict
    stderr: dict
    score: Score
    fit_cost: float


DRIVE_SPEED_PCT = 95.0
"""`drivetrain`'s fall-off speed is at least this percentile of the identification data's
speed under throttle: the model's drive gives no force above the fall-off speed, so a lower
one cannot be the drive of a car the data shows driving there (a joint fit on runs the slip
drive cannot fit together otherwise switches the drive off that way and calls it a fall-off;
`tests/test_diagnose_core.py::test_selects_a_withheld_drivetrain_with_its_fall_off_above_the_driven_speeds`)."""


def drive_speed(base: VehicleParams, wins: list[F.Windows]) -> float:
    """`DRIVE_SPEED_PCT` percentile of the data-derived |vx| (m/s) over the windows' steps
    with the throttle above trim; 0 without any."""
    v = []
    for w in wins:
        idx = np.unique((w.starts[:, None] + np.arange(w.k_steps + 1)[None, :]).ravel())
        idx = idx[idx < len(w.g)]
        sel = idx[(w.g.u[idx, 1] > base.throttle_trim) & np.isfinite(w.g.est[idx, 3])]
        v.append(np.abs(w.g.est[sel, 3]))
    v = np.concatenate(v) if v else np.zeros(0)
    return float(np.percentile(v, DRIVE_SPEED_PCT)) if v.size else 0.0


def effect_specs_for(base: VehicleParams, internal, wins: list[F.Windows]) -> list:
    """`fit.effect_specs` with the data's bounds: the fall-off speed at least `drive_speed`."""
    specs = F.effect_specs(base, internal)
    if "inv_vfree" in internal:
        v = drive_speed(base, wins)
        if v > 0:
            specs = [dataclasses.replace(s, hi=min(s.hi, 1.0 / (v * s.ref))) if s.name == "inv_vfree" else s
                     for s in specs]
    return specs


def _fit_with(base, ident_wins, start_values, effect_names: tuple[str, ...], nfev: int) -> F.FitResult:
    """Fit the nominal parameters and `effect_names`; the other effect parameters of
    `start_values` (`Options.fixed`) are held at their values."""
    internal = [p for e in effect_names for p in EFFECT_INTERNAL[e]]
    specs = F.nominal_specs(base, SYSID_PARAMS) + effect_specs_for(base, internal, ident_wins)
    held = {k: float(v) for k, v in start_values.items()
            if k in F.EFFECT_NAMES and k not in internal}
    return F.fit(base, specs, ident_wins, start_values, fixed=held or None, max_nfev=nfev)


def _burn_windows(base, values: dict, fw: F.Windows, nb: int) -> list[F.Windows]:
    """The fit windows with their start states estimated by the model `values` from their first
    `nb` steps (`_burnin_states`). Fitting from the noisy data-derived states instead biases the
    parameters (errors in variables: the fit trades model error for start-state noise)."""
    if nb <= 0:
        return [fw]
    vals = {k: np.array([v]) for k, v in values.items()}
    x0 = _burnin_states(base, vals, fw.g, fw.starts, nb)
    return [F.Windows(fw.g, fw.starts, fw.k_steps, x0, nb, wheel_in_doubt(base, vals, fw.g, fw.starts))]


def _fit_burn(base, fw: F.Windows, nb: int, start_values: dict, effect_names: tuple[str, ...],
              nfev: int, passes: int = 1) -> tuple[F.FitResult, list[F.Windows]]:
    """`_fit_with` on burn-in start states, re-estimated from the current values each pass."""
    vals = dict(start_values)
    fr = None
    for _ in range(passes):
        wins = _burn_windows(base, {**{k: getattr(base, k) for k in SYSID_PARAMS}, **vals}, fw, nb)
        fr = _fit_with(base, wins, vals, effect_names, nfev)
        vals = dict(fr.values)
    return fr, wins


def _call(task: tuple):
    """fn(*args) for task = (fn, args), fn a module-level function (a `PMap` task)."""
    fn, args = task
    return fn(*args)


def _fit_score_task(task: tuple) -> tuple:
    """(fit, held-out score) of `effects` from `start` on burn-in states (a `PMap` task)."""
    base, fw, nb, start, effects, nfev, ewins, burn_s = task
    fr, _ = _fit_burn(base, fw, nb, start, effects, nfev)
    return fr, score(base, fr.values, ewins, burn_s)


def _screen_task(task: tuple) -> tuple:
    """Forward selection's screen of one addition `eff` to the current model: the best point of
    `grid` on the current burn-in windows `cur_w`, then a short joint fit on `scr_w` (fixed-
    nominal grids are myopic when the nominal parameters absorbed part of the effect);
    (its cost, its values). A `PMap` task."""
    base, cur_w, scr_w, cur_vals, cur_effects, eff, grid = task
    costs = F.cost_of(base, [{**cur_vals, **gv} for gv in grid], cur_w)
    start = dict(cur_vals)
    start.update(grid[int(np.argmin(costs))])
    short = _fit_with(base, scr_w, start, cur_effects + (eff,), SCREEN_NFEV)
    return short.cost, short.values


def _candidate_task(task: tuple) -> tuple:
    """One catalogue effect fitted with the nominal parameters, from the best point of its
    profile grid around each warm start of `base_starts`; (fit, held-out score). A `PMap` task."""
    base, fw, nb, rank_w, base_starts, ewins, opts, eff = task
    grid = _profile_grid(eff, base)
    start = dict(base_starts[0][0])
    if grid:
        # warm starts: the nominal fit, and the nominal fit with the profile's tau_delta (the
        # nominal fit's tau_delta absorbs lag-like effects, latency and slew limits, and the
        # joint fit then crawls along the tau_delta/effect valley), and the profile's own
        # values (a strong effect, e.g. tyre saturation, drags the nominal fit into a
        # basin of its own, C_alpha at its bound). Around the nominal fit the grid is scored
        # on the nominal fit's burn-in states (cheap; enough where the effect is weak), around
        # the other starts each grid point on burn-in states of its own (those of a model
        # without the effect are off where a strong effect acts: a 0.22 N tyre saturation
        # started from 0.8 N and ended in a basin 4x worse than the truth's)
        best_c = np.inf
        for bi, (bv, bw) in enumerate(base_starts):
            starts = [{**bv, **gv} for gv in grid]
            if bi == 0:
                costs = F.cost_of(base, starts, bw)
            else:
                costs = [float(F.cost_of(base, [st], _burn_windows(base, st, rank_w, nb))[0]) for st in starts]
            j = int(np.argmin(costs))
            if costs[j] < best_c:
                best_c, start = float(costs[j]), dict(starts[j])
    return _fit_score_task((base, fw, nb, start, (eff,), opts.effect_nfev, ewins, opts.burn_s))


@dataclass
class _Ctx:
    """What forward selection needs of a diagnosis run."""
    base: VehicleParams
    fw: F.Windows
    nb: int
    ewins: list
    opts: "Options"
    floor: float
    need: float
    boot_block: int
    rng: np.random.Generator
    say: Callable[[str], None]
    cands: dict
    base_sc: "Score"
    pmap: PMap
    refused: list = field(default_factory=list)
    """Significant additions refused as proxies (`PROXY_RATIO`), `_refusal` entries."""


@dataclass
class _Path:
    """A model on the forward-selection path: its effects, values, held-out score and the
    `selected` entries (contract section 8) that led to it."""
    effects: tuple
    values: dict
    score: "Score"
    selected: list


def _start(ctx: _Ctx, c: dict, base_sc: "Score") -> _Path:
    eff = c["effect"]
    return _Path((eff,), ctx.cands[eff].values, ctx.cands[eff].score,
                 [{"effect": eff, "params": c["params"], "stderr": c["stderr"], "shrink_pct": c["shrink_pct"],
                   "shrink_raw_pct": c["shrink_raw_pct"], "p_value": c["p_value"],
                   "removed_xy": removed_xy(base_sc, ctx.cands[eff].score)}])


def _second_path(ctx: _Ctx, path: Optional[_Path], c: dict, out_cands: list[dict], label: str) -> Optional[_Path]:
    """Grow a pair from single candidate `c`; it replaces `path` (or nothing) when it beats it
    on held-out data (p < ALPHA, removes at least `need`), and beats the nominal model and each
    of its two effects' single fits (p < ALPHA: each effect is needed). Returns the path kept."""
    b_path = _forward(ctx, _start(ctx, c, ctx.base_sc), out_cands, 2)
    if len(b_path.effects) != 2:
        return path
    boot = lambda ref: bootstrap_shrink(ref, b_path.score, ctx.boot_block, ctx.rng)[0]  # noqa: E731
    ref = path.score if path is not None else ctx.base_sc
    p_ref, p_nom = boot(ref), boot(ctx.base_sc)
    p_each = [boot(ctx.cands[e].score) for e in b_path.effects]
    ok_b = (b_path.score.rmse_xy < ref.rmse_xy and removed_xy(ref, b_path.score) >= ctx.need
            and max([p_ref, p_nom] + p_each) < ALPHA)
    ctx.say(f"{label} {'+'.join(b_path.effects)}: held-out {b_path.score.rmse_xy * 100:.2f} cm against "
            f"{ref.rmse_xy * 100:.2f} cm (p={p_ref:.4f}; vs nominal p={p_nom:.4f}; vs each single "
            + ", ".join(f"{q:.4f}" for q in p_each) + (") : taken" if ok_b else ") : not taken"))
    if not ok_b:
        return path
    b_path.selected[0]["p_value"] = p_nom
    for s_ in b_path.selected:   # the pair acts together: each is credited with what both remove
        s_["removed_xy"] = removed_xy(ctx.base_sc, b_path.score)
    return _forward(ctx, b_path, out_cands, MAX_EFFECTS)


def _prune_proxies(ctx: _Ctx, path: _Path) -> _Path:
    """Drop the selected effects that `is_proxy` against the gap the selection leaves, and those
    the selection's joint refit switched off (`_on` fails: their gain was the other
    parameters'); the others are refitted without them and scored, until none is left to drop
    (a larger gap left can make another one a proxy). The dropped ones go to `ctx.refused`
    (`reason` "proxy" or "off")."""
    effects, vals, sc, selected = path.effects, path.values, path.score, [dict(s_) for s_ in path.selected]
    while selected:
        left = sc.gap_xy(ctx.floor)
        reason = {}
        for s_ in selected:
            if not _on(s_["effect"], vals, ctx.base):
                reason[s_["effect"]] = "off"
            elif is_proxy(s_.get("removed_xy", 0.0), left):
                reason[s_["effect"]] = "proxy"
        drop = [s_ for s_ in selected if s_["effect"] in reason]
        if not drop:
            break
        for s_ in drop:
            why = reason[s_["effect"]]
            ctx.refused.append({"effect": s_["effect"], "params": s_["params"], "removed_xy": s_.get("removed_xy", 0.0),
                                "gap_left_xy": left, "gap_before_xy": ctx.base_sc.gap_xy(ctx.floor),
                                "with": [e for e in effects if e != s_["effect"]], "p_value": s_.get("p_value"),
                                "reason": why})
            ctx.say(f"{s_['effect']}: " + (f"switched off or pinned by the joint refit ({_fmt_params(s_['params'])}); dropped"
                                           if why == "off" else
                                           f"removed {s_.get('removed_xy', 0.0) * 100:.2f} cm, the selection leaves "
                                           f"{left * 100:.2f} cm: a proxy (PROXY_RATIO {PROXY_RATIO:g}); dropped"))
        gone = {s_["effect"] for s_ in drop}
        effects = tuple(e for e in effects if e not in gone)
        selected = [s_ for s_ in selected if s_["effect"] not in gone]
        start = {k: v for k, v in vals.items() if not any(k in EFFECT_INTERNAL[e] for e in gone)}
        if not effects:
            vals, sc = start, ctx.base_sc
            break
        fr, _ = _fit_burn(ctx.base, ctx.fw, ctx.nb, start, effects, ctx.opts.effect_nfev)
        vals, sc = fr.values, score(ctx.base, fr.values, ctx.ewins, ctx.opts.burn_s)
        _refresh(selected, fr)
        selected[-1]["shrink_pct"] = _shrink(ctx.base_sc.gap_xy(ctx.floor), sc.gap_xy(ctx.floor))
    return _Path(effects, vals, sc, selected)


def _refresh(selected: list[dict], fr: F.FitResult) -> None:
    """Update the parameters of `selected` entries from a joint fit."""
    for s_ in selected:
        ev = {k: fr.values[k] for k in EFFECT_INTERNAL[s_["effect"]]}
        s_["params"] = to_contract(s_["effect"], ev)
        s_["stderr"] = _contract_stderr(s_["effect"], ev, fr.stderr)


def _forward(ctx: _Ctx, path: _Path, out_cands: list[dict], max_effects: int) -> _Path:
    """Greedy forward selection from `path`: screen every remaining effect on top of the
    current model, fit the `SCREEN_TOP` most promising jointly, add the best one whose held-out
    gain passes the selection rule; stop at `max_effects` or when nothing passes."""
    base, fw, nb, say, cands = ctx.base, ctx.fw, ctx.nb, ctx.say, ctx.cands
    cur_effects, cur_vals, cur_sc = path.effects, path.values, path.score
    selected = [dict(s_) for s_ in path.selected]
    ref_gap = ctx.base_sc.gap_xy(ctx.floor)
    pool = [c["effect"] for c in out_cands if c["effect"] not in cur_effects]
    while pool and len(cur_effects) < max_effects:
        # no addition can remove more than the model-attributable gap that is left
        if cur_sc.gap_xy(ctx.floor) < ctx.need:
            say(f"forward selection: the remaining gap ({cur_sc.gap_xy(ctx.floor) * 1000:.2f} mm above the "
                f"floor) is below the materiality threshold ({ctx.need * 1000:.2f} mm); stop")
            break
        # screen every remaining effect on top of the current model (profile grid on the
        # identification windows, one batched evaluation), then fit the most promising
        cur_w = _burn_windows(base, cur_vals, fw, nb)
        scr_w = [_thin(cur_w[0], SCREEN_WINDOWS)]
        scr_cost = float(F.cost_of(base, [cur_vals], scr_w)[0])
        cur_eff_vals = {k: cur_vals[k] for e in cur_effects for k in EFFECT_INTERNAL[e]}
        tasks = [(base, cur_w, scr_w, cur_vals, cur_effects, eff, _profile_grid(eff, base) + [
            {k: cands[eff].values[k] for k in EFFECT_INTERNAL[eff]},
            # its own joint fit (nominal parameters too) plus the current effects: the
            # nominal may have absorbed part of this effect (e.g. tau_delta for latency)
            {**cands[eff].values, **cur_eff_vals}]) for eff in pool]
        gains = [(scr_cost - cost, eff, vals) for eff, (cost, vals) in zip(pool, ctx.pmap(_screen_task, tasks))]
        gains.sort(key=lambda t: -t[0])
        say(f"forward selection: screened {len(pool)} additions to {'+'.join(cur_effects)}; fitting "
            + ", ".join(e for _, e, _ in gains[:SCREEN_TOP]))
        trials = []
        tasks = [(base, fw, nb, vals0, cur_effects + (eff,), ctx.opts.effect_nfev, ctx.ewins, ctx.opts.burn_s)
                 for _gain, eff, vals0 in gains[:SCREEN_TOP]]
        for (_gain, eff, _v), (fr, sc) in zip(gains[:SCREEN_TOP], ctx.pmap(_fit_score_task, tasks)):
            if not math.isfinite(fr.cost):
                continue   # its start diverged (`fit.fit`): no trial
            p, _, _ = bootstrap_shrink(cur_sc, sc, ctx.boot_block, ctx.rng)
            on = _on(eff, fr.values, base)
            trials.append((eff, fr, sc, p, _shrink(cur_sc.rmse_xy, sc.rmse_xy) if on else 0.0))
        relevant = [t for t in trials if t[4] >= MIN_SHRINK_PCT and removed_xy(cur_sc, t[2]) >= ctx.need]
        ok = [t for t in relevant if t[3] < ALPHA / len(relevant)]
        say("  " + ", ".join(f"{t[0]}: {t[4]:.1f} % p={t[3]:.4f}" for t in trials))
        if not ok:
            break
        eff, fr, sc, p, sh_rel = max(ok, key=lambda t: t[4])
        # the joint fit may owe its gain to the parameters it re-fitted on the way (a better
        # basin for the nominal ones), not to the effect: refit the current model from there
        # without it, and the addition must beat that too
        cont = {k: v for k, v in fr.values.items() if k not in EFFECT_INTERNAL[eff]}
        cfr, _ = _fit_burn(base, fw, nb, cont, cur_effects, ctx.opts.effect_nfev)
        csc = score(base, cfr.values, ctx.ewins, ctx.opts.burn_s)
        if csc.rmse_xy < cur_sc.rmse_xy:
            p_c, _, _ = bootstrap_shrink(csc, sc, ctx.boot_block, ctx.rng)
            sh_c = _shrink(csc.rmse_xy, sc.rmse_xy)
            if not (sh_c >= MIN_SHRINK_PCT and removed_xy(csc, sc) >= ctx.need and p_c < ALPHA / len(relevant)):
                say(f"  {eff}: {'+'.join(cur_effects)} refitted from its fit without it scores "
                    f"{csc.rmse_xy * 100:.2f} cm (it adds {sh_c:.1f} %, p={p_c:.4f}); stop")
                cur_vals, cur_sc = cfr.values, csc
                _refresh(selected, cfr)
                break
            p, sh_rel = max(p, p_c), min(sh_rel, sh_c)
        removed = removed_xy(cur_sc, sc)
        cur_effects = cur_effects + (eff,)
        cur_vals, cur_sc = fr.values, sc
        _refresh(selected, fr)   # the effects already selected, refitted jointly
        ev = {k: fr.values[k] for k in EFFECT_INTERNAL[eff]}
        selected.append({"effect": eff, "params": to_contract(eff, ev),
                         "stderr": _contract_stderr(eff, ev, fr.stderr),
                         "shrink_pct": _shrink(ref_gap, sc.gap_xy(ctx.floor)),
                         "added_shrink_pct": sh_rel, "p_value": p, "removed_xy": removed})
        pool = [e for e in pool if e != eff]
    return _Path(cur_effects, cur_vals, cur_sc, selected)


def held_out_windows(g_ho: GridLog, opts: Options, held_blocks=None) -> tuple[F.Windows, float]:
    """The held-out windows the diagnosis scores (every `eval_stride_s`, fewer on long held-out
    data: each instant is still covered by >= 2 s / stride windows, and `MAX_EVAL_WINDOWS`
    bounds the scoring cost), each with its burn-in; and their stride (s)."""
    nb = int(round(opts.burn_s / g_ho.dt)) if opts.burn_s > 0 else 0
    held_s = (sum(b - a for a, b in held_blocks) if held_blocks is not None else g_ho.duration_s)
    stride = max(opts.eval_stride_s, g_ho.dt * math.ceil(held_s / MAX_EVAL_WINDOWS / g_ho.dt - 1e-9))
    ew = _with_burnin(F.make_windows(g_ho, opts.horizon_s, stride, held_blocks,
                                     state_reach=None if nb > 0 else 0), opts.burn_s)
    return ew, stride


def diagnose(g_id: GridLog, base: VehicleParams, g_val: Optional[GridLog] = None,
             opts: Optional[Options] = None, progress: Optional[Callable[[str], None]] = None,
             pmap: Optional[PMap] = None) -> dict:
    """Run the whole diagnosis; returns the contract section 8 object (plus extra keys).

    `pmap` runs the independent fits (the catalogue's candidates, the refits, forward
    selection's screens and trials) and keeps their order, so the result does not depend on it."""
    opts = opts or Options()
    pmap = pmap or map
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    rng = np.random.default_rng(opts.seed)
    if g_val is None:
        ident_blocks, held_blocks = split_blocks(g_id)
        g_ho = g_id
    else:
        ident_blocks, held_blocks, g_ho = None, None, g_val
    nb = int(round(opts.burn_s / g_id.dt)) if opts.burn_s > 0 else 0
    # fit windows: a burn-in segment (start-state estimate) then the fit horizon, all inside
    # the identification blocks
    fw = _thin(F.make_windows(g_id, opts.fit_horizon_s + nb * g_id.dt, opts.fit_stride_s, ident_blocks,
                              state_reach=GUESS_REACH if nb > 0 else 0,
                              known_steps=nb + int(math.ceil(F.KNOWN_MIN_FRAC * opts.fit_horizon_s / g_id.dt))),
               opts.max_fit_windows)
    ew, stride = held_out_windows(g_ho, opts, held_blocks)
    if fw.starts.size < 5 or ew.starts.size < 5:
        raise ValueError(f"too little usable data: {fw.starts.size} identification and "
                         f"{ew.starts.size} held-out windows of {opts.horizon_s} s")
    ewins = [ew]
    # the warm-start nominal fit starts from the data-derived states: windows that have one
    fwins = [F.Windows(fw.g, fw.starts[np.isfinite(fw.g.est[fw.starts]).all(axis=1)], fw.k_steps)]
    # bootstrap blocks: at least the windows that overlap one another, and at least 12 blocks
    boot_block = max(1, int(round(opts.horizon_s / stride)), int(ew.starts.size // 12))
    say(f"nominal fit on {fw.starts.size} windows of {opts.fit_horizon_s:g} s; "
        f"{ew.starts.size} held-out windows")
    fixed = dict(opts.fixed)
    warm = _fit_with(base, fwins, fixed, (), opts.effect_nfev)   # warm start, from the data-derived states
    nom, _ = _fit_burn(base, fw, nb, warm.values, (), opts.effect_nfev, passes=NOMINAL_BURN_PASSES)
    nom_vals = {**{k: nom.values[k] for k in SYSID_PARAMS}, **fixed}
    nom_w = _burn_windows(base, nom_vals, fw, nb)
    # each scored with its own burn-in states: the burn-in passes must not end worse than
    # their warm start (their start-state correction is linearised)
    warm_vals = {**{k: warm.values[k] for k in SYSID_PARAMS}, **fixed}
    warm_w = _burn_windows(base, warm_vals, fw, nb)
    if F.cost_of(base, [warm_vals], warm_w)[0] < F.cost_of(base, [nom_vals], nom_w)[0]:
        say("nominal fit: the burn-in passes ended worse than their warm start; keeping the warm start")
        nom, nom_vals, nom_w = warm, warm_vals, warm_w
    base_sc, kfloor = pmap(_call, [(score, (base, nom_vals, ewins, opts.burn_s)),
                                   (kstep_floor, (base, nom_vals, ewins, np.random.default_rng(opts.seed + 1),
                                                  opts.burn_s))])
    pose_floor = float(math.sqrt(2) * g_ho.noise_std[0]) if np.isfinite(g_ho.noise_std[0]) else float("nan")
    floor = kfloor if np.isfinite(kfloor) else pose_floor
    say(f"baseline held-out k-step gap {base_sc.rmse_xy * 100:.2f} cm (k-step noise floor {floor * 100:.2f} cm, "
        f"pose noise {pose_floor * 100:.2f} cm)")
    # free run: 10 s open-loop segments on the held-out data
    free_w = _with_burnin(F.make_windows(g_ho, 10.0, 10.0, held_blocks, min_valid=0.5,
                                         state_reach=None if nb > 0 else 0), opts.burn_s)

    def free_rmse(vals):
        if free_w.starts.size == 0:
            return None
        sc_ = score(base, vals, [free_w], opts.burn_s)
        return {"rmse_xy": sc_.rmse_xy, "rmse_yaw": sc_.rmse_yaw}

    where_base = where(base_sc, ewins, base)
    where_base["residual_correlation"] = residual_correlation(base, nom_vals, g_ho, held_blocks)
    cov_held, cov_ident = coverage_features(ewins, base), coverage_features([fw], base)
    cov_out = outside(cov_held, cov_ident)
    where_base["coverage"] = coverage(base_sc, cov_held, cov_ident, cov_out)
    need = min_removed(floor)
    prof_vals = {k: float(getattr(base, k)) for k in SYSID_PARAMS}
    plain = (nom_vals, nom_w, base_sc, fixed, tuple(opts.effects))
    measured = None
    if opts.measured:
        measured, m_vals, m_sc = _measured_step(base, fw, nb, ewins, opts, nom_vals, base_sc, floor, need,
                                                boot_block, rng)
        say(f"{opts.measured_label}: held-out {m_sc.rmse_xy * 100:.2f} cm, shrink {measured['shrink_pct']:.1f} % "
            f"(raw {measured['shrink_raw_pct']:.1f} %), p={measured['p_value']:.4f}: "
            + ("significant; the catalogue's selection with it and without it follow" if measured["held"]
               else "not significant, not held"))

    def select(nom_vals: dict, nom_w: list, base_sc: "Score", fixed: dict, effects: tuple):
        """The catalogue's candidates and forward selection against the model `nom_vals`
        (held-out score `base_sc`, `fixed` held): (candidates, selected, values, score,
        effects, refused, the candidates' fits)."""
        # candidates
        prof_start = {**prof_vals, **fixed}
        base_starts = [(nom_vals, nom_w)]
        if abs(math.log(max(nom_vals["tau_delta"], 1e-9) / base.tau_delta)) > math.log(2.0):
            base_starts.append(({**nom_vals, "tau_delta": float(base.tau_delta)}, nom_w))
        if max(abs(math.log(max(nom_vals[k], 1e-12) / prof_vals[k])) for k in SYSID_PARAMS if k != "tau_delta") > math.log(1.5):
            base_starts.append((prof_start, _burn_windows(base, prof_start, fw, nb)))
        cands: dict[str, Candidate] = {}
        n_c = len(effects)
        rank_w = _thin(fw, SCREEN_WINDOWS)   # ranks the warm starts (a burn-in per grid point)
        out_cands = []
        # the structural effects first: their fits cost the most (a simulation group per value), and
        # a pool that takes them last idles at the end
        order = sorted(effects, key=lambda e: not any(k in STRUCTURAL for k in EFFECT_INTERNAL[e]))
        tasks = [(base, fw, nb, rank_w, base_starts, ewins, opts, eff) for eff in order]
        t_cand = time.perf_counter()
        for i, (eff, (fr, sc)) in enumerate(zip(order, pmap(_candidate_task, tasks))):
            p, lo, hi = bootstrap_shrink(base_sc, sc, boot_block, rng)
            sh_raw = _shrink(base_sc.rmse_xy, sc.rmse_xy)
            sh = _shrink(base_sc.gap_xy(floor), sc.gap_xy(floor))
            sig = False  # decided below, once every candidate is scored
            ev = {k: fr.values[k] for k in EFFECT_INTERNAL[eff]}
            params = to_contract(eff, ev)
            se = _contract_stderr(eff, ev, fr.stderr)
            cands[eff] = Candidate((eff,), fr.values, fr.stderr, sc, fr.cost)
            out_cands.append({"effect": eff, "params": params, "stderr": se, "rmse_xy": sc.rmse_xy,
                              "rmse_yaw": sc.rmse_yaw, "gap_xy": sc.gap_xy(floor), "shrink_pct": sh,
                              "shrink_raw_pct": sh_raw, "shrink_raw_ci90_pct": [lo, hi],
                              "removed_xy": removed_xy(base_sc, sc),
                              "p_value": p, "significant": sig,
                              "nominal": {k: fr.values[k] for k in SYSID_PARAMS}})
            el = time.perf_counter() - t_cand
            say(f"[{i + 1}/{n_c}] {eff:<22} held-out {sc.rmse_xy * 100:6.2f} cm  shrink {sh:6.1f} % (raw {sh_raw:5.1f} %)  "
                f"p={p:.4f}  ({el:.0f} s, ETA {el / (i + 1) * (n_c - i - 1):.0f} s)")
        # relevance, then significance: Bonferroni over the candidates whose raw held-out shrink
        # reaches MIN_SHRINK_PCT (the others cannot be selected anyway)
        contenders = [c for c in out_cands if c["shrink_raw_pct"] >= MIN_SHRINK_PCT and c["removed_xy"] >= need]
        refused = []
        for c in contenders:
            c["material"] = _on(c["effect"], cands[c["effect"]].values, base)
            c["significant"] = bool(c["p_value"] < ALPHA / len(contenders) and c["material"])
        _prefer_simpler(out_cands, cands, boot_block, rng, say)
        # refine the leading significant candidates (a capped fit may not have converged, and an
        # unconverged effect invites a compensating second one), then rank again
        lead = sorted([c for c in out_cands if c["significant"]], key=lambda c: -c["shrink_pct"])[:REFINE_TOP]
        tasks = [(base, fw, nb, cands[c["effect"]].values, (c["effect"],), opts.nominal_nfev, ewins, opts.burn_s)
                 for c in lead]
        for c, (fr, sc) in zip(lead, pmap(_fit_score_task, tasks)):
            eff = c["effect"]
            if sc.rmse_xy < cands[eff].score.rmse_xy:
                p, lo, hi = bootstrap_shrink(base_sc, sc, boot_block, rng)
                ev = {k: fr.values[k] for k in EFFECT_INTERNAL[eff]}
                cands[eff] = Candidate((eff,), fr.values, fr.stderr, sc, fr.cost)
                c.update({"params": to_contract(eff, ev), "stderr": _contract_stderr(eff, ev, fr.stderr),
                          "rmse_xy": sc.rmse_xy, "rmse_yaw": sc.rmse_yaw, "gap_xy": sc.gap_xy(floor),
                          "shrink_pct": _shrink(base_sc.gap_xy(floor), sc.gap_xy(floor)),
                          "shrink_raw_pct": _shrink(base_sc.rmse_xy, sc.rmse_xy), "shrink_raw_ci90_pct": [lo, hi],
                          "removed_xy": removed_xy(base_sc, sc),
                          "p_value": p, "nominal": {k: fr.values[k] for k in SYSID_PARAMS}, "refined": True})
                # the refined fit may have moved the effect to 'off' (its gain then is the nominal
                # parameters'): it counts only while it stays on
                c["material"] = _on(eff, fr.values, base)
                c["significant"] = bool(c["significant"] and p < ALPHA and c["material"])
                say(f"refined {eff}: held-out {sc.rmse_xy * 100:.2f} cm, shrink {c['shrink_pct']:.1f} %")
        out_cands.sort(key=lambda c: -c["shrink_pct"])
        say("significant: " + (", ".join(c["effect"] for c in out_cands if c["significant"]) or "none"))
        # greedy forward selection, from the best significant single effect
        ctx = _Ctx(base, fw, nb, ewins, opts, floor, need, boot_block, rng, say, cands, base_sc, pmap, refused)
        sig_first = [c for c in out_cands if c["significant"]]
        path = _start(ctx, sig_first[0], base_sc) if sig_first else None
        if path is not None:
            path = _forward(ctx, path, out_cands, MAX_EFFECTS)
        # a second path, from the best relevant single effect that is not the first one: when two
        # effects act together, each alone may fit poorly (not significant) and a third effect may
        # be the best single proxy; the pair from here wins if it beats the first path on held-out
        # data significantly and both its effects are needed (it beats each one's single fit)
        alt = [c for c in out_cands if (path is None or c["effect"] != path.effects[0])
               and c["shrink_raw_pct"] >= MIN_SHRINK_PCT and c.get("material", False)]
        tried = set() if path is None else {path.effects[0]}
        if alt:
            first = max(alt, key=lambda c: c["shrink_pct"])
            tried.add(first["effect"])
            path = _second_path(ctx, path, first, out_cands, "second path")
        # nothing yet, or one effect that removes little of the gap: a third path, from the single
        # effect that fits the identification data best (two lag-like effects together, e.g.
        # latency and a slew limit, each fitted alone overshoot and score worse than the nominal
        # model on held-out data, while a throttle lag takes up a small part of both)
        weak = path is not None and len(path.effects) == 1 and \
            path.selected[0]["shrink_pct"] < WEAK_SINGLE_PCT
        if path is None or weak:
            # identification cost of each fit on its own burn-in states (the nominal one's likewise)
            def id_cost(vals):
                return float(F.cost_of(base, [vals], _burn_windows(base, vals, fw, nb))[0])

            nom_fit_cost = float(F.cost_of(base, [nom_vals], nom_w)[0])   # nom_w: its burn-in states already
            by_fit = [(id_cost(cands[c["effect"]].values), c) for c in out_cands
                      if c["effect"] not in tried and _on(c["effect"], cands[c["effect"]].values, base)]
            by_fit = [t for t in by_fit if t[0] < nom_fit_cost]
            if by_fit:
                cost1, first = min(by_fit, key=lambda t: t[0])
                say(f"{'only a weak single effect' if weak else 'no single effect'} is significant; a pair "
                    f"from {first['effect']}, the best fit to the identification data "
                    f"({cost1 / nom_fit_cost:.3f} x the nominal cost)")
                path = _second_path(ctx, path, first, out_cands, "pair path")
        if path is None:
            path = _Path((), nom_vals, base_sc, [])
        selected, cur_vals, cur_sc, cur_effects = path.selected, path.values, path.score, path.effects
        if len(cur_effects) >= 2 and cur_sc.gap_xy(floor) >= need:
            # forward selection's joint fits are short (effect_nfev): a pair's effects and the
            # nominal parameters trade along slow valleys (a forward marker offset against C_alpha:
            # 0.069 m of 0.111 m there, 0.079 m after this), so the selected set is refitted as
            # long as a single refined effect, kept when it predicts the held-out data better;
            # not when what is left of the gap is already immaterial
            pfr, _ = _fit_burn(base, fw, nb, cur_vals, cur_effects, opts.nominal_nfev, passes=NOMINAL_BURN_PASSES)
            psc = score(base, pfr.values, ewins, opts.burn_s)
            if psc.rmse_xy < cur_sc.rmse_xy:
                say(f"refined {'+'.join(cur_effects)}: held-out {psc.rmse_xy * 100:.2f} cm (was {cur_sc.rmse_xy * 100:.2f} cm)")
                cur_vals, cur_sc = pfr.values, psc
                _refresh(selected, pfr)
                selected[-1]["shrink_pct"] = _shrink(base_sc.gap_xy(floor), psc.gap_xy(floor))
        if selected:
            pruned = _prune_proxies(ctx, _Path(cur_effects, cur_vals, cur_sc, selected))
            selected, cur_vals, cur_sc, cur_effects = pruned.selected, pruned.values, pruned.score, pruned.effects
            if not selected:
                cur_vals = nom_vals
        return out_cands, selected, cur_vals, cur_sc, cur_effects, ctx.refused, cands

    out_cands, selected, cur_vals, cur_sc, cur_effects, refused, cands = select(*plain)
    if measured is not None and measured["held"]:
        # the candidates compete against the model with the measurement and do not refit it;
        # that path replaces the catalogue's alone only when it predicts the held-out data
        # better (a held first step can lead the greedy selection to a worse end)
        m_fixed = {**fixed, **fixed_internal(opts.measured)}
        m_cands, m_sel, m_vals_f, m_final, m_eff, m_refused, m_fits = select(
            m_vals, _burn_windows(base, m_vals, fw, nb), m_sc, m_fixed,
            tuple(e for e in opts.effects if e not in opts.measured))
        p_m, _, _ = bootstrap_shrink(cur_sc, m_final, boot_block, rng)
        measured.update(kept=bool(m_final.rmse_xy < cur_sc.rmse_xy and removed_xy(cur_sc, m_final) >= need
                                  and p_m < ALPHA),
                        final_rmse_xy=m_final.rmse_xy, final_effects=list(opts.measured) + list(m_eff),
                        without_rmse_xy=cur_sc.rmse_xy, without_effects=list(cur_effects), p_value_final=p_m)
        say(f"with {opts.measured_label} and {'+'.join(m_eff) or 'nothing'}: held-out {m_final.rmse_xy * 100:.2f} cm; "
            f"without it, {'+'.join(cur_effects) or 'nothing'}: {cur_sc.rmse_xy * 100:.2f} cm (p={p_m:.4f}): "
            + ("kept" if measured["kept"] else "not kept"))
        if measured["kept"]:
            out_cands, cur_vals, cur_sc, refused, cands = m_cands, m_vals_f, m_final, m_refused, m_fits
            # its shrinks were against the model with the measurement: re-based on the nominal
            # model (a shrink is of the gap, so they compose), the measurement first
            g_m, g_0 = m_sc.gap_xy(floor), base_sc.gap_xy(floor)
            for s_ in m_sel:
                s_["shrink_pct"] = _shrink(g_0, g_m * (1.0 - s_["shrink_pct"] / 100.0))
            selected = [{"effect": e, "params": dict(ps), "stderr": {}, "shrink_pct": measured["shrink_pct"],
                         "shrink_raw_pct": measured["shrink_raw_pct"], "p_value": measured["p_value"],
                         "removed_xy": measured["removed_xy"], "measured": True}
                        for e, ps in opts.measured.items()] + m_sel
            cur_effects = tuple(opts.measured) + tuple(m_eff)
    final_sc = cur_sc
    where_final = where(final_sc, ewins, base) if selected else None
    if where_final is not None:
        where_final["residual_correlation"] = residual_correlation(base, cur_vals, g_ho, held_blocks)
        where_final["coverage"] = coverage(final_sc, cov_held, cov_ident, cov_out)
    result = {
        "baseline": {"rmse_xy": base_sc.rmse_xy, "rmse_yaw": base_sc.rmse_yaw, "horizon_s": opts.horizon_s,
                     "free_run_10s": free_rmse(nom_vals), "noise_floor_xy": pose_floor,
                     "kstep_floor_xy": floor,
                     "gap_xy": base_sc.gap_xy(floor), "min_removed_xy": need},
        "nominal": {"params": nom_vals, "stderr": {k: nom.stderr.get(k) for k in SYSID_PARAMS},
                    "profile": prof_vals, "at_bound": [k for k in nom.at_bound() if k in SYSID_PARAMS]},
        "where": where_base,
        "candidates": out_cands,
        "selected": selected,
        "final": {"rmse_xy": final_sc.rmse_xy, "rmse_yaw": final_sc.rmse_yaw,
                  "gap_xy": final_sc.gap_xy(floor),
                  "shrink_pct": _shrink(base_sc.gap_xy(floor), final_sc.gap_xy(floor)),
                  "shrink_raw_pct": _shrink(base_sc.rmse_xy, final_sc.rmse_xy),
                  "effects": list(cur_effects), "free_run_10s": free_rmse(cur_vals),
                  "covered": covered_shrink(base_sc, final_sc, ~cov_out[2], floor),
                  "params": {k: float(v) for k, v in cur_vals.items()}},
        "where_final": where_final,
        "refused": refused,
        "unexplained": unexplained(base_sc.gap_xy(floor), final_sc, floor, where_final or where_base),
        "fixed_effects": fixed_contract(opts.fixed),
        "measured": measured,
        "data": {"identification": {"source": g_id.source, "duration_s": g_id.duration_s,
                                    "dt_s": g_id.dt, "counts": g_id.counts,
                                    "noise_std": g_id.noise_std.tolist(), "blocks": ident_blocks,
                                    "windows": int(fw.starts.size)},
                 "held_out": {"source": g_ho.source, "blocks": held_blocks, "windows": int(ew.starts.size),
                              "counts": g_ho.counts}},
        "method": {"gap": "gap_xy = sqrt(MSE_xy - kstep_floor_xy^2): the model-attributable prediction error, "
                          "above what a perfect model would show under this log's noise (kstep_floor_xy: a noise "
                          "twin of the held-out data simulated by the nominal model, noised with the log's raw "
                          "pose noise, prepared and scored the same way; noise_floor_xy = sqrt(2)*pose noise "
                          "std is its pose-noise part only); shrink_pct is the shrink of gap_xy (headline), "
                          "shrink_raw_pct that of rmse_xy (noise included)",
                   "significance": f"block bootstrap over consecutive held-out windows ({boot_block} windows a block, "
                                   f"{N_BOOT} resamples): raw shrink >= {MIN_SHRINK_PCT:g} %, removed error sqrt(MSE_before - "
                                   f"MSE_after) >= {need * 1000:.2f} mm (max({MIN_REMOVED_M * 1000:g} mm, "
                                   f"{MIN_REMOVED_FLOOR_FRAC:g} x k-step floor)) and p < {ALPHA}/(number of "
                                   f"candidates reaching that shrink)",
                   "metric": f"k-step-ahead ({opts.horizon_s:g} s) position RMS over all predicted "
                             f"samples of windows every {stride:g} s, data-derived start states"},
    }
    result["sentences"] = sentences(result)
    result["elapsed_s"] = time.perf_counter() - t_start
    result["_internal"] = {"base_score": base_sc, "final_score": final_sc, "eval_windows": ewins,
                           "nominal_values": nom_vals, "final_values": cur_vals,
                           "candidate_values": {k: c.values for k, c in cands.items()},
                           "coverage_features": {"held": cov_held, "ident": cov_ident, "outside": cov_out[2]}}
    return result


def _measured_step(base, fw: F.Windows, nb: int, ewins: list, opts: Options, nom_vals: dict, base_sc: "Score",
                   floor: float, need: float, boot_block: int, rng) -> tuple[dict, dict, "Score"]:
    """`opts.measured` held, the nominal parameters refitted around it on the identification
    windows, scored on the held-out ones and judged against the nominal model by the
    selection's rule for one effect (raw shrink >= MIN_SHRINK_PCT, removes >= `need`,
    p < ALPHA): (the step's summary, its values, its score)."""
    vals0 = {**nom_vals, **fixed_internal(opts.measured)}
    fr, _ = _fit_burn(base, fw, nb, vals0, (), opts.effect_nfev, passes=NOMINAL_BURN_PASSES)
    vals = {**{k: fr.values[k] for k in SYSID_PARAMS}, **{k: v for k, v in vals0.items() if k not in SYSID_PARAMS}}
    sc = score(base, vals, ewins, opts.burn_s)
    p, lo, hi = bootstrap_shrink(base_sc, sc, boot_block, rng)
    sh_raw, removed = _shrink(base_sc.rmse_xy, sc.rmse_xy), removed_xy(base_sc, sc)
    held = bool(sh_raw >= MIN_SHRINK_PCT and removed >= need and p < ALPHA)
    return ({"label": opts.measured_label, "effects": {e: dict(ps) for e, ps in opts.measured.items()},
             "rmse_xy": sc.rmse_xy, "rmse_yaw": sc.rmse_yaw, "gap_xy": sc.gap_xy(floor),
             "shrink_pct": _shrink(base_sc.gap_xy(floor), sc.gap_xy(floor)), "shrink_raw_pct": sh_raw,
             "shrink_raw_ci90_pct": [lo, hi], "removed_xy": removed, "p_value": p, "held": held, "kept": False,
             "nominal": {k: fr.values[k] for k in SYSID_PARAMS}}, vals, sc)


def _prefer_simpler(out_cands: list[dict], cands: dict, boot_block: int, rng, say) -> None:
    """A significant generalisation (`NESTED`) stays significant only when it beats each
    significant simpler entry it contains on held-out data (p < ALPHA)."""
    by = {c["effect"]: c for c in out_cands}
    for gen, simpler in NESTED.items():
        c = by.get(gen)
        if c is None or not c["significant"]:
            continue
        for s_ in simpler:
            cs = by.get(s_)
            if cs is None or not cs["significant"]:
                continue
            p, _, _ = bootstrap_shrink(cands[s_].score, cands[gen].score, boot_block, rng)
            if not p < ALPHA:
                c["significant"] = False
                say(f"{gen}: not better than {s_} on held-out data (p={p:.4f}); {s_} suffices")
                break


def unexplained(gap0: float, final: "Score", floor: float, w: dict) -> dict:
    """What the selected effects leave: the model-attributable gap after them (m), its share of
    the nominal model's, whether that is nothing (`nothing_left`) or more than half the gap
    (`UNEXPLAINED_PCT`), where it lies (the best-ranked regime bins and the channel) and the
    residual's strongest correlations with the state (`state_correlation`)."""
    gap = final.gap_xy(floor)
    share = 100.0 * gap / gap0 if gap0 > 0 else 0.0
    top = []
    for r in (w.get("by_regime_bins") or [])[:3]:
        b = r["bins"][r["worst"]]
        top.append({"variable": r["variable"], "name": r["name"], "unit": r["unit"], "eta2": r["eta2"],
                    "lo": b["lo"], "hi": b["hi"], "share": b["share"], "time_share": b["time_share"],
                    "rmse_xy": b["rmse_xy"]})
    rc = w.get("residual_correlation") or {}
    corr = [c for c in rc.get("state_correlation", []) if c["significant"]][:5]
    ch = (w.get("channel_ranking") or [{}])[0]
    cov = w.get("coverage") or {}
    extrap = bool(cov and cov["joint"]["error_share"] > EXTRAPOLATED_SHARE)
    return {"gap_xy": gap, "rmse_xy": final.rmse_xy, "kstep_floor_xy": floor, "share_of_gap_pct": share,
            "extrapolated": extrap, "coverage": cov,
            "nothing_left": nothing_left(gap, floor),
            "unexplained": bool(not nothing_left(gap, floor) and 100.0 - share < UNEXPLAINED_PCT),
            "channel": ch.get("channel"), "channel_share": ch.get("share"),
            "concentrated_in": top, "state_correlation": corr, "state_r2": rc.get("state_r2", {})}


def _on(effect: str, values: dict, base: VehicleParams) -> bool:
    """A fitted effect counts: physically 'on' (`_material`) and not pinned at the upper end
    of its search range (there it is no estimate but a proxy pushed as far as it goes: a
    0.4 s 'latency' beside a strong tyre saturation, truth 0.16 s)."""
    names = EFFECT_INTERNAL[effect]
    if not _material(effect, to_contract(effect, {k: values[k] for k in names}), base):
        return False
    for spec in F.effect_specs(base, names):
        z = abs(values[spec.name] / spec.ref)
        end = max(abs(spec.lo), abs(spec.hi))      # the bound of the largest magnitude
        near = min(abs(spec.lo), abs(spec.hi)) if spec.lo * spec.hi >= 0 else 0.0
        if z >= end - 0.01 * (end - near):
            return False
    return True


def _material(effect: str, p: dict, base: VehicleParams) -> bool:
    """The fitted effect is physically 'on' (not a vanishing value that only fits noise)."""
    span = base.throttle_max - base.throttle_trim
    if effect == "latency":
        return p["delay_s"] >= 0.02
    if effect == "steering_rate_limit":
        return 0 < p["rate_rad_s"] <= 5.0
    if effect == "steering_nonlinearity":
        return 0 < p["delta_max_rad"] <= 1.0
    if effect == "steering_offset":
        return abs(p["offset_rad"]) >= 0.005
    if effect == "throttle_deadband":
        return p["deadband_us"] >= 0.02 * span
    if effect == "battery_sag":
        return p["rate_per_s"] >= 2e-4
    if effect == "tire_saturation":
        return 0 < p["force_max_n"] <= 0.5 * base.C_alpha
    if effect == "marker_offset":
        # the CoG itself is known to about a centimetre (l_f, l_r measured on the bench), and a
        # joint fit uses a smaller 'offset' as a proxy for a strong tyre saturation's residual
        return math.hypot(p["forward_m"], p["left_m"]) >= 0.02
    if effect == "steering_asymmetric":
        return (any(0 < p[k] <= 1.0 for k in ("delta_left_max_rad", "delta_right_max_rad"))
                or abs(p["trim_offset_rad"]) >= 0.005)
    if effect == "tire_pacejka":
        w = base.m * G_MPS2 / base.wheelbase
        peaks = (p["mu_front"] * w * base.l_r, p["mu_rear"] * w * base.l_f)
        return any(0 < d <= 0.5 * base.C_alpha for d in peaks)
    if effect == "drivetrain":
        return p["lag_s"] >= 0.02 or 0 < p["v_free_mps"] <= 20.0
    if effect == "pose_time_offset":
        return p["pose_lag_s"] <= -0.02
    if effect == "rolling_friction":
        # a rolling resistance coefficient of 0.005 is the low end of tyres on a hard floor
        return p["force_n"] >= 0.005 * base.m * G_MPS2
    if effect == "motor_force":
        return p["gain_n_per_unit"] > 0
    if effect == "steering_drag":
        # 2 % of the weight per radian: 0.6 % at a 0.3 rad turn, below any rolling resistance
        return p["force_n_per_rad"] >= 0.02 * base.m * G_MPS2
    if effect == "viscous_friction":
        # a speed decay rate of 0.05 1/s: 20 s to lose 63 % of the speed to it alone
        return p["coeff_n_s_per_m"] >= 0.05 * base.m
    if effect == "tire_balance":
        return abs(p["rear_bias"]) >= 0.05
    return True


def _contract_stderr(eff: str, ev: dict, se: dict) -> dict:
    """Stderr in the contract's units (delta method for the inverse parameters)."""
    out = {}
    for p_int, p_con in zip(EFFECT_INTERNAL[eff], _CONTRACT[eff]):
        v, s = ev[p_int], se.get(p_int, float("nan"))
        if p_int.startswith("inv_"):
            out[p_con] = float(s / v ** 2) if v > 1e-9 else float("inf")
        else:
            out[p_con] = float(s)
    return out


_CONTRACT = EFFECT_PARAMS


def _fmt_params(p: dict) -> str:
    units = {"delay_s": "s", "rate_rad_s": "rad/s", "delta_max_rad": "rad", "offset_rad": "rad",
             "deadband_us": "", "rate_per_s": "1/s", "force_max_n": "N", "forward_m": "m", "left_m": "m",
             "delta_left_max_rad": "rad", "delta_right_max_rad": "rad", "trim_offset_rad": "rad",
             "lag_s": "s", "v_free_mps": "m/s", "pose_lag_s": "s", "force_n": "N",
             "gain_n_per_unit": "N/unit", "force_n_per_rad": "N/rad", "coeff_n_s_per_m": "N s/m"}
    return ", ".join(f"{k}={v:.4g}{(' ' + units.get(k, '')) if units.get(k) else ''}" for k, v in p.items())


def sentences(res: dict) -> list[str]:
    """One plain sentence per finding."""
    b = res["baseline"]
    w = res["where"]
    out = []
    ch = w["by_channel"]
    main = "lateral" if ch["lateral_share"] >= 0.5 else "longitudinal"
    top = w["by_regime"][0] if w["by_regime"] else None
    s = (f"k-step ({b['horizon_s']:g} s) gap {b['rmse_xy'] * 100:.2f} cm on held-out data "
         f"(a perfect model would show ~{b.get('kstep_floor_xy', b['noise_floor_xy']) * 100:.2f} cm under this "
         f"log's noise), {max(ch['lateral_share'], ch['longitudinal_share']) * 100:.0f} % "
         f"of it {main}")
    if top:
        s += (f"; {top['share'] * 100:.0f} % of it {top['phrase']} "
              f"({top['time_share'] * 100:.0f} % of the time)")
    out.append(s + ".")
    rc = w.get("residual_correlation") or {}
    sig_cc = [c for c in rc.get("cross_correlation", []) if c["significant"]]
    if sig_cc:
        c = max(sig_cc, key=lambda c: abs(c["peak"]))
        out.append(f"The {rc['horizon_s']:g} s-ahead {c['residual']} residual correlates most with "
                   f"{c['input'].replace('_', ' ')} (r={c['peak']:.2f} at lag {c['peak_lag_s']:+.2f} s).")
    if not res["selected"]:
        best = res["candidates"][0] if res["candidates"] else None
        need = b.get("min_removed_xy")
        small = best is not None and need is not None and best.get("removed_xy", need) < need
        out.append("No catalogue effect shrinks the held-out gap significantly"
                   + (f" (best: {best['effect']}, {best['shrink_pct']:.1f} %, p={best['p_value']:.3f}"
                      + (f", removing {best['removed_xy'] * 1000:.2f} mm, below the {need * 1000:.2f} mm that counts"
                         if small else "") + ")." if best else "."))
    sel = res["selected"]
    nom = res.get("nominal", {})
    tau, tau_p = nom.get("params", {}).get("tau_delta"), nom.get("profile", {}).get("tau_delta")
    lag_sel = {s_["effect"] for s_ in sel} & {"latency", "steering_rate_limit"}
    dt_s = res.get("data", {}).get("identification", {}).get("dt_s", 0.0)
    if tau and tau_p and "tau_delta" in nom.get("at_bound", ()):
        # a bound's value is the range's: below the profile a lag the grid does not resolve,
        # above it whatever the nominal model lacks and the lag can imitate
        side, why = (("upper", "in this model it stands in for structure the nominal model lacks (a saturating "
                               "steering map or a latency can look like a long lag)") if tau > tau_p else
                     ("lower", f"a lag well under the log's {dt_s * 1000:.0f} ms grid step looks like none"))
        out.append(f"The nominal fit's steering time constant is at the {side} bound of its range "
                   f"({tau * 1000:.1f} ms, {tau / tau_p:.3g}x the profile's {tau_p * 1000:.1f} ms): the data give it "
                   f"no value of their own; {why}.")
    elif tau and tau_p and tau > max(LAG_HINT_FACTOR * tau_p, 2.0 * dt_s) and not lag_sel:
        out.append(f"The nominal fit's steering time constant is {tau * 1000:.0f} ms, {tau / tau_p:.0f}x the "
                   f"profile's {tau_p * 1000:.1f} ms: the rover steers with a lag the profile lacks. A latency or a "
                   f"slew limit of about that size looks the same to the model (it is absorbed, not selected).")
    m = res.get("measured")
    if m:
        what = "; ".join(f"{e} at {_fmt_params(ps)}" for e, ps in m["effects"].items())
        label = m["label"][:1].upper() + m["label"][1:]
        if not m["held"]:
            out.append(f"{label} ({what}) would remove {m['shrink_pct']:.0f} % of the gap on held-out data "
                       f"(p={m['p_value']:.4f}): not significant, not held.")
        else:
            alone = (f"{label} ({what}) removes {m['shrink_pct']:.0f} % of the gap on held-out data alone "
                     f"(p={m['p_value']:.4f})")
            with_ = "+".join(m["final_effects"])
            without = "+".join(m["without_effects"]) or "nothing"
            out.append(f"{alone}, and the selection with it ({with_}, {m['final_rmse_xy'] * 100:.2f} cm) predicts the "
                       f"held-out data better than without it ({without}, {m['without_rmse_xy'] * 100:.2f} cm; "
                       f"p={m['p_value_final']:.4f}): kept." if m["kept"] else
                       f"{alone}, but the selection without it ({without}, {m['without_rmse_xy'] * 100:.2f} cm) "
                       f"predicts the held-out data as well ({with_}: {m['final_rmse_xy'] * 100:.2f} cm; "
                       f"p={m['p_value_final']:.4f}): not kept.")
    first = not any(s_.get("measured") for s_ in sel)
    sel = [s_ for s_ in sel if not s_.get("measured")]
    for i, s_ in enumerate(sel):
        what = f"{s_['effect']} at {_fmt_params(s_['params'])}"
        if i == 0 and first and s_["shrink_pct"] <= 0 and len(sel) > 1:
            out.append(f"{what} does not shrink the held-out gap alone, only together with {sel[1]['effect']}.")
        elif i == 0 and first:
            out.append(f"{what} removes {s_['shrink_pct']:.0f} % of the gap on held-out data (p={s_['p_value']:.4f}).")
        else:
            out.append(f"Adding {what} brings the gap removed on held-out data to {s_['shrink_pct']:.0f} % "
                       f"(p={s_['p_value']:.4f} against the model without it).")
    if res["selected"]:
        f = res["final"]
        out.append(f"With {' + '.join(f['effects'])} the held-out k-step error is {f['rmse_xy'] * 100:.2f} cm "
                   f"(was {b['rmse_xy'] * 100:.2f} cm): {f['shrink_pct']:.0f} % of the model-attributable gap is gone.")
    for r in res.get("refused", []):
        with_ = f" with {' + '.join(r['with'])}" if r["with"] else ""
        if r.get("reason") == "off":
            out.append(f"{r['effect']} helped on the way, but the joint refit{with_} switched it off "
                       f"or pinned it at the end of its range ({_fmt_params(r['params'])}): not selected.")
            continue
        out.append(f"{r['effect']} at {_fmt_params(r['params'])} would remove {r['removed_xy'] * 100:.2f} cm of the "
                   f"{r['gap_before_xy'] * 100:.2f} cm gap, and the selection{with_} would leave "
                   f"{r['gap_left_xy'] * 100:.2f} cm: too little to be its cause (a proxy for structure the catalogue "
                   f"lacks); not selected.")
    u = res.get("unexplained")
    if u:
        out += _unexplained_sentences(u, [s_["effect"] for s_ in res["selected"]])
    return out


def marker_sentence(selected: list[dict], geometry: dict, l_r_m: float) -> Optional[str]:
    """A sentence on a selected `marker_offset` against where the poses' rear-axle kinematics
    place the pose point (`geometry`: the `gcs.ident.marker_geometry` fields, or an `error`):
    outside that interval the selected offset stands in for something else. None when
    `marker_offset` is not selected or the geometry has no estimate."""
    m = next((s_ for s_ in selected if s_["effect"] == "marker_offset"), None)
    if m is None or "error" in geometry:
        return None
    ahead = l_r_m + m["params"].get("forward_m", 0.0)
    lo, hi = geometry["ahead_lo_m"], geometry["ahead_hi_m"]
    where_ = (f"the poses' rear-axle kinematics place it {geometry['ahead_m'] * 100:.1f} cm ahead "
              f"({geometry['level'] * 100:g} % interval {lo * 100:.1f} to {hi * 100:.1f} cm)")
    if lo <= ahead <= hi:
        return f"The selected marker_offset puts the pose point {ahead * 100:.1f} cm ahead of the rear axle, and {where_}."
    return (f"The selected marker_offset puts the pose point {ahead * 100:.1f} cm ahead of the rear axle, but {where_}: "
            f"the offset stands in for structure the catalogue lacks, not for where the marker is.")


def _bin_phrase(c: dict) -> str:
    return (f"{c['name']} {c['lo']:.3g}-{c['hi']:.3g} {c['unit']} ({c['share'] * 100:.0f} % of the squared "
            f"error in {c['time_share'] * 100:.0f} % of the time)")


def _unexplained_sentences(u: dict, selected: list[str]) -> list[str]:
    if u["nothing_left"]:
        with_ = f" with {' + '.join(selected)}" if selected else ""
        return [f"Nothing left{with_}: the model-attributable held-out gap is {u['gap_xy'] * 100:.2f} cm, the k-step "
                f"error {u['rmse_xy'] * 100:.2f} cm at the noise floor ({u['kstep_floor_xy'] * 100:.2f} cm)."]
    after = f" after {' + '.join(selected)}" if selected else ""
    if u["unexplained"]:
        s = (f"Unexplained gap of {u['gap_xy'] * 100:.1f} cm{after} ({u['share_of_gap_pct']:.0f} % of the "
             f"model-attributable gap; no catalogue effect explains it)")
    else:
        s = (f"Unexplained rest of {u['gap_xy'] * 100:.1f} cm{after} ({u['share_of_gap_pct']:.0f} % of the "
             f"model-attributable gap)")
    where_ = [_bin_phrase(c) for c in u["concentrated_in"][:2] if c["share"] > c["time_share"]]
    if where_:
        s += ", concentrated at " + " and at ".join(where_)
    if u.get("channel"):
        s += f", {u['channel_share'] * 100:.0f} % of it {u['channel']}"
    out = [s + "."]
    cov = u.get("coverage") or {}
    if u.get("extrapolated"):
        out.append(_extrapolated_sentence(cov))
    if u["state_correlation"]:
        cs = u["state_correlation"][:3]
        t = ("Its residual correlates with candidate state features: "
             + "; ".join(f"{c['residual']} with {STATE_FEATURES[c['feature']].split(' (')[0]} (r={c['r']:+.2f})" for c in cs))
        r2 = u.get("state_r2") or {}
        if r2:
            ch, v = max(r2.items(), key=lambda kv: kv[1])
            t += f"; a linear function of them explains {v * 100:.0f} % of the variance of the {ch} residual"
        out.append(t + (" (structure the model lacks, or parameters the identification data do not determine "
                        "there)." if u.get("extrapolated") else " (structure the model lacks)."))
    return out


def _extrapolated_sentence(cov: dict) -> str:
    """Where the held-out windows outside the identification data lie: beyond its range on a
    variable, or in a combination of in-range values no identification window drove."""
    a = cov["joint"]
    units = {r["variable"]: r["unit"] for r in cov["by_variable"]}
    parts = []
    beyond = [r for r in cov["by_variable"] if r["window_share"] > 0]
    if beyond:
        parts.append("beyond its range: " + "; ".join(
            f"{r['variable']} {r['ident_lo']:.2f}-{r['ident_hi']:.2f} identified, "
            f"{r['held_lo']:.2f}-{r['held_hi']:.2f} held out ({r['unit']})" for r in beyond))
    comb = a.get("combined_only") or {}
    if comb.get("window_share", 0) > 0:
        pts = ", ".join(f"{k} {v['lo']:.2f}-{v['hi']:.2f} {units[k]}" for k, v in a["operating_points"].items())
        parts.append(f"{comb['error_share'] * 100:.0f} % of the error in {comb['window_share'] * 100:.0f} % of the "
                     f"windows whose values are each in range but never together in an identification window "
                     f"(mostly {pts})")
    return (f"{a['error_share'] * 100:.0f} % of the squared error lies in the {a['window_share'] * 100:.0f} % of "
            f"the held-out windows outside the identification data ({'; '.join(parts)}): there the model "
            f"extrapolates, so that part of the gap shows what the identification data leave undetermined, "
            f"not which effect is missing.")


def public(res: dict) -> dict:
    """The result without the internal arrays (JSON-ready)."""
    return {k: v for k, v in res.items() if not k.startswith("_")}
