"""The multiple-shooting identification problem of a prepared log.

`build_segments` cuts the fixed-step grid of a `gcs.sysid.preprocess.Prepared` log (a view
of `gcs.ident.prepare.PreparedLog`) into
segments of about `segment_s` (and at gaps); `ShootingProblem` holds the unknowns (the free
parameters in `transform` coordinates, then six start states per segment, then the start
wheel speeds that the command history cannot give) and evaluates residuals and their sparse
Jacobian at several points in ONE batched `rover_model.dynamics.simulate_grid` call (the
base run, the parameter and start-state perturbations stacked along the batch axis). The
predictor runs only through the public functions of `rover_model.dynamics`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse

from rover_model.effects import Effects
from rover_model.vehicle import VehicleParams

from .losses import Loss
from .prepare import local_states
from rover_common.angles import wrap_pi

from .predict import EffectSet, applied_commands, observe, predict_windows, window_substeps
from .predict import actuator_history as _actuator_history
from .transform import ParamTransform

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
DIVERGED_M = 100.0
"""Residuals beyond this (m, rad) or non-finite mean the simulation diverged; clipped here."""
STATE_STEP = np.array([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
"""Finite-difference steps of the six start unknowns. All six are differentiated by
simulation: the exact rigid-motion columns of x, y, yaw move a fit along a flat valley."""
W_STEP = 1e-2
"""Finite-difference step of a free start wheel speed (rad/s)."""
STANDSTILL_MPS = 0.02
"""A segment whose smoothed speed stays below this (m/s) with the throttle at trim throughout
is parked: it carries no information on the parameters and is not fitted."""


@dataclass
class Segments:
    """Segments of a prepared log and the measurements each one scores."""

    prep: object                # gcs.sysid.preprocess.Prepared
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
    seg_vmin: Optional[np.ndarray] = None  # (S,) slowest smoothed data speed (m/s)
    n_frozen: Optional[np.ndarray] = None  # (S,) fixed RK4 substeps once the fit settles


def cut_segments(prep, segment_s: float, min_s: float = 0.5):
    """Segment (starts, lens, after_gap) of about segment_s, also cut at gaps."""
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
        run = j - k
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


def grid_speed(prep, half_window_s: float = 0.2) -> np.ndarray:
    """(N,) speed (m/s) of the smoothed grid pose, central differences over +-half_window_s."""
    dt = prep.dt_s
    h = max(1, int(round(half_window_s / dt)))
    sm = prep.smooth[:, :2]
    ext = np.concatenate([np.repeat(sm[:1], h, 0), sm, np.repeat(sm[-1:], h, 0)])
    return np.hypot(*((ext[2 * h:] - ext[:-2 * h]) / (2 * h * dt)).T)


def parked(prep, starts, lens, throttle_trim: float) -> np.ndarray:
    """(S,) bool: segments at standstill with the throttle at trim all along."""
    sp = grid_speed(prep)
    thr = prep.u_grid[:, 1]
    return np.array([sp[a:a + n + 1].max() < STANDSTILL_MPS and
                     bool(np.all(thr[a:a + n + 1] == throttle_trim))
                     for a, n in zip(starts, lens)], bool)


def build_segments(prep, segment_s: float, sigma=None,
                   throttle_trim: Optional[float] = None) -> Segments:
    """Segments of `prep`, the measurements each scores and the residual scale."""
    starts, lens, after_gap = cut_segments(prep, segment_s)
    if starts.size == 0:
        raise ValueError(f"{prep.source}: no stretch of at least 0.5 s without gaps to fit")
    if throttle_trim is not None:
        pk = parked(prep, starts, lens, throttle_trim)
        if pk.any() and not pk.all():
            # a parked segment's start marks a fresh start after it (wheel speed from the
            # command history is still right: the throttle was at trim)
            starts, lens, after_gap = starts[~pk], lens[~pk], after_gap[~pk]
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
    sp = grid_speed(prep)
    vmin = np.array([sp[a:a + n + 1].min() for a, n in zip(starts, lens)])
    return Segments(prep, starts, int(lens.max()), lens, w_free, seg_c, k, lam, idx, sig,
                    vx_start, vmin)


# --- the predictor (`gcs.ident.predict`) -------------------------------------------------------

def effective_commands(prep, params: VehicleParams, effects: Effects):
    """The integrator's commands (N, 2) and its `Effects` (the fractional delay and the
    structural effects) for one parameter set (`predict.applied_commands`)."""
    eff = EffectSet.of(effects)
    ua, rest = applied_commands(prep.t_grid, prep.u_grid, prep.dt_s, params, eff)
    return ua[0], eff.structural(rest)


def actuator_history(ue, eff: Effects, params: VehicleParams, dt: float, w0: float, starts):
    """Wheel speed and steering angle (S,) at the grid indices `starts` from
    `effective_commands` (`predict.actuator_history`)."""
    w, st = _actuator_history(np.asarray(ue)[None], dt, params, EffectSet.of(eff),
                              float(eff.delay_s), np.array([w0]), starts)
    return w[0], st[0]


def w_steady(vx, params: VehicleParams):
    """Wheel speed (rad/s) whose slip force balances the drag at forward speed vx (eq. 2.3)."""
    vx = np.asarray(vx, float)
    sig = np.clip(params.mu * vx * np.abs(vx) / params.C_sigma, -0.9, 0.9)
    return np.where(vx >= 0, vx / (1 - np.maximum(sig, 0)), vx * (1 + np.minimum(sig, 0))) \
        / params.r_wheel


def data_states(prep, k_idx, window_s: float = 0.4, effects: Effects = Effects()) -> np.ndarray:
    """Start states [x, y, yaw, vx, vy, yaw_rate] (K, 6) at grid indices from the data.

    `gcs.ident.prepare.local_states` over the kept measurements within [t - 0.1 window_s,
    t + window_s] (forward: a segment start may follow a gap, with nothing trustworthy before
    it); the smoothed grid pose and its central difference where too few. With a marker
    offset the CoG is placed behind the marker.
    """
    k_idx = np.asarray(k_idx, int)
    out = local_states(prep.t_meas, prep.pose_meas, prep.t_grid[k_idx], 0.1 * window_s, window_s)
    bad = ~np.isfinite(out).all(axis=1)
    for i in np.flatnonzero(bad):
        k = k_idx[i]
        lo, hi = max(0, k - 5), min(len(prep.t_grid) - 1, k + 5)
        p = prep.smooth[k]
        dp = (prep.smooth[hi] - prep.smooth[lo]) / max(prep.t_grid[hi] - prep.t_grid[lo], 1e-6)
        c, s_ = math.cos(p[2]), math.sin(p[2])
        out[i] = (p[0], p[1], p[2], c * dp[0] + s_ * dp[1], -s_ * dp[0] + c * dp[1], dp[2])
    if effects.forward_m or effects.left_m:
        c, s_ = np.cos(out[:, 2]), np.sin(out[:, 2])
        out[:, 0] -= effects.forward_m * c - effects.left_m * s_
        out[:, 1] -= effects.forward_m * s_ + effects.left_m * c
        out[:, 4] -= effects.forward_m * out[:, 5]
    return out


def apply_values(params: VehicleParams, effects: Effects, trs: list[ParamTransform], z) -> tuple:
    """(VehicleParams, Effects) with the free parameters set from coordinates z."""
    vk = {t.name: float(t.value(zi)) for t, zi in zip(trs, z) if t.group == "vehicle"}
    ek = {t.name: float(t.value(zi)) for t, zi in zip(trs, z) if t.group == "effect"}
    return (params.replace(**vk) if vk else params), (effects.replace(**ek) if ek else effects)


def stack_params(plist: list[VehicleParams]) -> VehicleParams:
    """P parameter sets as one `VehicleParams`: fields that differ become (P, 1) arrays."""
    if len(plist) == 1:
        return plist[0]
    names = [f for f in VEHICLE_FIELDS if isinstance(getattr(plist[0], f), float)]
    kw = {}
    for f in names:
        vals = np.array([getattr(p, f) for p in plist], float)
        if np.any(vals != vals[0]):
            kw[f] = vals[:, None]
    return plist[0].replace(**kw) if kw else plist[0]


def simulate_batch(sg: Segments, plist: list[VehicleParams], effects: Effects,
                   xs: np.ndarray, wfree_vals: np.ndarray, n_sub=None) -> np.ndarray:
    """Predicted poses (P, M, 3) at the scored stamps (`predict.predict_windows`).

    plist: P vehicle parameter sets (same effects); xs (P, S, 6) free start states;
    wfree_vals (P, S) start wheel speeds used where `sg.w_free`. The substeps per segment
    (n_sub (S,), default `batch_substeps` of plist) follow `predict.window_substeps` until
    the fit freezes them (`sg.n_frozen`).
    """
    prep = sg.prep
    P = xs.shape[0]
    par = stack_params(plist)
    w0 = np.array([float(w_steady(sg.vx_start, p)) for p in plist])
    wheel0 = np.where(sg.w_free[None, :], wfree_vals, np.nan)
    if n_sub is None and sg.n_frozen is not None:
        n_sub = sg.n_frozen
    if n_sub is not None:
        n_sub = np.broadcast_to(n_sub, (P, sg.starts.size))
    eff = EffectSet.of(effects)
    states = predict_windows(prep.t_grid, prep.u_grid, prep.dt_s, par, eff, sg.starts,
                             sg.n_steps, xs, w0, n_substeps=n_sub, v_min=sg.seg_vmin,
                             wheel0=wheel0, states_out=True)
    # the output map at the grid points the scored stamps lie between only (gathered by
    # flat index: numpy's fastest gather)
    fm, lm = np.asarray(eff.forward_m, float), np.asarray(eff.left_m, float)
    flat = states.reshape(P, -1)
    at = ((sg.m_seg * states.shape[2] + sg.m_k) * 8)[:, None] + np.arange(3)[None, :]
    a = observe(np.take(flat, at.reshape(-1), axis=1).reshape(P, -1, 3), fm, lm)
    b = observe(np.take(flat, (at + 8).reshape(-1), axis=1).reshape(P, -1, 3), fm, lm)
    lam = sg.m_lam[None, :, None]
    return (1 - lam) * a + lam * b


def batch_substeps(sg: Segments, plist: list[VehicleParams]) -> np.ndarray:
    """(S,) substeps per segment of one `simulate_batch` run of plist: the frozen schedule,
    else the stiffness rule at the stiffest of the parameter sets."""
    if sg.n_frozen is not None:
        return sg.n_frozen
    return window_substeps(sg.prep.dt_s, sg.seg_vmin, stack_params(plist), len(plist))[0]


def substeps_now(sg: Segments, params: VehicleParams) -> np.ndarray:
    """(S,) substeps per segment that the stiffness rule asks for at these parameters."""
    return window_substeps(sg.prep.dt_s, sg.seg_vmin, params, 1)[0]


def residuals(sg: Segments, pred: np.ndarray) -> np.ndarray:
    """(..., M, 3) measured - predicted, yaw wrapped; a diverged run as a large finite miss."""
    meas = sg.prep.pose_meas[sg.m_idx]
    r = meas - pred
    r[..., 2] = wrap_pi(r[..., 2])
    return np.where(np.isfinite(r) & (np.abs(r) < DIVERGED_M), r, DIVERGED_M)


# --- the problem object ------------------------------------------------------------------------

class ShootingProblem:
    """Unknowns th = [z (G parameters), start states (S x 6), free start wheel speeds].

    Residuals are divided by the channel scale `sg.sigma`; a Gaussian prior (`prec`, centre
    `prior_mean`, in th coordinates) ties the start unknowns to the data's values and may
    hold weakly visible parameters near their initial value. `eval_many` returns
    (residual, Jacobian) at several points from one batched simulation and keeps the last
    few for reuse (`cached`).
    """

    def __init__(self, sg: Segments, params: VehicleParams, effects: Effects,
                 trs: list[ParamTransform], z0: np.ndarray, xs0: np.ndarray, loss: Loss,
                 f_scale: float, param_prec: np.ndarray):
        self.sg, self.base_p, self.base_e, self.trs = sg, params, effects, trs
        self.loss, self.fs = loss, float(f_scale)
        prep = sg.prep
        self.G = len(trs)
        self.S = sg.starts.size
        self.M = sg.m_idx.size
        self.nv = sum(t.group == "vehicle" and t.name in BATCHABLE_FIELDS for t in trs)
        p_init, e_init = apply_values(params, effects, trs, z0)
        ue_i, eff_i = effective_commands(prep, p_init, e_init)
        self.w0 = actuator_history(ue_i, eff_i, p_init, prep.dt_s,
                                   float(w_steady(sg.vx_start, p_init)), sg.starts)[0]
        self.wi = np.flatnonzero(sg.w_free)
        self.nw = int(self.wi.size)
        self.n_st = N_STATE_FREE * self.S + self.nw
        self.col_seg = np.concatenate([np.repeat(np.arange(self.S), N_STATE_FREE),
                                       self.wi]).astype(int)
        self.row_seg = np.repeat(sg.m_seg, 3)
        th0 = np.concatenate([z0, np.asarray(xs0).reshape(-1), self.w0[self.wi]])
        self.lb = np.concatenate([[t.lo for t in trs], np.full(self.n_st, -np.inf)])
        self.ub = np.concatenate([[t.hi for t in trs], np.full(self.n_st, np.inf)])
        eps = 1e-9 * (1 + np.abs(th0))
        th0 = np.where(np.isfinite(self.lb), np.maximum(th0, self.lb + eps), th0)
        th0 = np.where(np.isfinite(self.ub), np.minimum(th0, self.ub - eps), th0)
        self.th0 = th0
        self.start_prior = th0[self.G:].copy()
        w_sd = 0.3 * np.abs(self.w0[self.wi]) + 2.0
        self.start_prec = np.concatenate([np.tile(1.0 / PRIOR_STD ** 2, self.S), 1.0 / w_sd ** 2])
        self.prec = np.concatenate([np.asarray(param_prec, float), self.start_prec])
        self.prior_mean = np.concatenate([z0, self.start_prior])
        self.nfev = 0
        self.njev = 0
        self.cache: list = []   # the last few (th, with_globals, sigma, r, J, pred)

    # coordinates
    def unpack(self, th):
        G, S = self.G, self.S
        z = th[:G]
        xs = th[G:G + N_STATE_FREE * S].reshape(S, N_STATE_FREE)
        wv = self.w0.copy()
        wv[self.wi] = th[G + N_STATE_FREE * S:]
        return z, xs, wv

    def models(self, z):
        return apply_values(self.base_p, self.base_e, self.trs, z)

    # costs
    def rho(self, r):
        return self.loss.cost(r, self.fs)

    def weights(self, r):
        return self.loss.weights(r, self.fs)

    def total_cost(self, th, r) -> float:
        """Robust data cost plus the prior, in units of f_scale^2."""
        return float(np.sum(self.rho(r)) + np.sum(self.prec * (th - self.prior_mean) ** 2)
                     / self.fs ** 2)

    def seg_cost(self, r, st) -> np.ndarray:
        """(S,) cost of each segment's rows and start prior (start unknowns st)."""
        pc = (st - self.start_prior) ** 2 * self.start_prec / self.fs ** 2
        return np.bincount(self.row_seg, weights=self.rho(r), minlength=self.S) + \
            np.bincount(self.col_seg, weights=pc, minlength=self.S)

    # evaluations
    def cached(self, th, with_globals=True):
        for c in self.cache:
            if c[1] == with_globals and np.array_equal(th, c[0]) and \
                    np.array_equal(self.sg.sigma, c[2]):
                return c
        return None

    def jac(self, th, with_globals=True):
        c = self.cached(th, with_globals)
        return c[4] if c is not None else self.eval(th, with_globals)[1]

    def eval(self, th, with_globals=True):
        """(scaled residual (3M,), sparse Jacobian) at th."""
        return self.eval_many([th], with_globals)[0]

    def eval_many(self, ths, with_globals=True, n_sub=None):
        """`eval` at several points in one batched simulation (same effects at all); n_sub
        (S,) substeps per segment (default: `batch_substeps` of this run)."""
        ins = [self._jac_inputs(th, with_globals) for th in ths]
        plist = [p for b in ins for p in b[0]]
        pred = simulate_batch(self.sg, plist, ins[0][7], np.concatenate([b[1] for b in ins]),
                              np.concatenate([b[2] for b in ins]), n_sub)
        out, a = [], 0
        for th, b in zip(ths, ins):
            n_b = len(b[0])
            out.append(self._jac_assemble(th, with_globals, pred[a:a + n_b], *b[3:]))
            a += n_b
        return out

    def eval_substeps(self, ths, with_globals=True) -> np.ndarray:
        """(S,) the substeps per segment `eval_many(ths, with_globals)` runs with: passed to
        `resid_many` and `eval_many` on some of ths, it gives them exactly its numbers."""
        if self.sg.n_frozen is not None:
            return self.sg.n_frozen
        return batch_substeps(self.sg, [p for th in ths
                                        for p in self._param_sets(th, with_globals)[0]])

    def resid_many(self, ths, n_sub=None):
        """Scaled residuals (no Jacobian) at several points with the same effects; n_sub as
        in `eval_many`."""
        ins = [self.unpack(t_) for t_ in ths]
        plist = [self.models(z_)[0] for z_, _, _ in ins]
        e0 = self.models(ins[0][0])[1]
        pred = simulate_batch(self.sg, plist, e0, np.stack([x_ for _, x_, _ in ins]),
                              np.stack([w for _, _, w in ins]), n_sub)
        self.nfev += len(ths)
        return [(residuals(self.sg, pred[i]) / self.sg.sigma).reshape(-1)
                for i in range(len(ths))]

    def predict(self, th) -> np.ndarray:
        """(M, 3) predicted poses at th."""
        z, xs, wv = self.unpack(th)
        p, e = self.models(z)
        return simulate_batch(self.sg, [p], e, xs[None], wv[None])[0]

    def _param_sets(self, th, with_globals):
        """(vehicle parameter sets of th's batched Jacobian run, their parameter steps, z,
        xs, wv, effects)."""
        z, xs, wv = self.unpack(th)
        p0, e0 = self.models(z)
        plist = [p0]
        steps = []
        for i in range(self.nv if with_globals else 0):
            zz = z.copy()
            h = self.trs[i].step
            zz[i] += h
            plist.append(self.models(zz)[0])
            steps.append(h)
        plist += [p0] * (N_STATE_FREE + (1 if self.nw else 0))
        return plist, steps, z, xs, wv, e0

    def _jac_inputs(self, th, with_globals):
        self.njev += 1
        self.nfev += 1
        plist, steps, z, xs, wv, e0 = self._param_sets(th, with_globals)
        P = len(plist)
        xsb = np.broadcast_to(xs, (P,) + xs.shape).copy()
        wvb = np.broadcast_to(wv, (P,) + wv.shape).copy()
        base = 1 + len(steps)
        for j in range(N_STATE_FREE):
            xsb[base + j, :, j] += STATE_STEP[j]
        if self.nw:
            wvb[-1, self.wi] += W_STEP
        return plist, xsb, wvb, steps, z, xs, wv, e0

    def _jac_assemble(self, th, with_globals, pred, steps, z, xs, wv, e0):
        sg, G, M, S = self.sg, self.G, self.M, self.S
        P = pred.shape[0]
        r = residuals(sg, pred) / sg.sigma             # (P, M, 3)
        r0 = r[0].reshape(-1)
        dr = -(r[1:].reshape(P - 1, -1) - r0)          # d(pred)/d, as residual = meas - pred
        Jg = np.zeros((3 * M, G))
        nvb = self.nv if with_globals else 0
        for i in range(nvb):
            Jg[:, i] = -dr[i] / steps[i]
        for i in range(self.nv, G if with_globals else self.nv):
            zz = z.copy()
            h = self.trs[i].step
            zz[i] += h
            p1, e1 = self.models(zz)
            ri = (residuals(sg, simulate_batch(sg, [p1], e1, xs[None], wv[None])[0])
                  / sg.sigma).reshape(-1)
            Jg[:, i] = (ri - r0) / h
        seg_rows = np.repeat(sg.m_seg, 3)
        rows_all = np.arange(3 * M)
        cols, vals, rws = [], [], []
        for j in range(N_STATE_FREE):
            cols.append(G + seg_rows * N_STATE_FREE + j)
            vals.append(-dr[nvb + j] / STATE_STEP[j])
            rws.append(rows_all)
        if self.nw:
            d = -dr[nvb + N_STATE_FREE] / W_STEP
            wcol = np.full(S, -1)
            wcol[self.wi] = G + N_STATE_FREE * S + np.arange(self.nw)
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
        self.cache.insert(0, (th.copy(), with_globals, sg.sigma.copy(), r0, J, pred[0]))
        del self.cache[4:]
        return r0, J

    def freeze_substeps(self, th) -> None:
        """Fix the RK4 substep schedule at the parameters of th (the cost is then smooth)."""
        self.sg.n_frozen = substeps_now(self.sg, self.models(self.unpack(th)[0])[0])
        self.cache.clear()
