"""The filter protocol and the one driver every filter runs through.

A filter is an `Algorithm`: `update(...)` (a delivered observation) and `coast(...)` (no
observation: predict only), written once on components (`filters._math`). `make_step` wraps
it into the protocol ``step(belief, y, u, dt, params) -> (belief, info)``:

- B == 1 runs on Python floats (the live GCS, one frame at a time);
- B > 1 runs on numpy arrays (B,) (benchmarks, the batched closed loop);
- the process model predicts once per step; rows whose observation has a NaN are predict only
  (`coast`), the others are updated, and the two are merged row by row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from . import _math as M
from .models import predict
from .params import FilterParams


class Belief(NamedTuple):
    """Batched filter belief (immutable by convention: steps return a new one).

    x (B,3) ``[X, Y, psi]`` (yaw continuous, not wrapped); P (B,3,3); Q (B,3,3) the process noise
    the last step used or estimated (per `q_dt_ref_s`); R (B,3,3) the observation noise used or
    estimated; alpha, beta (B,) the Beta posterior of the inlier probability (EKF-B family);
    stats (B,k) filter-specific statistics (our filter: see `filters.ours`).
    """

    x: np.ndarray
    P: np.ndarray
    Q: Optional[np.ndarray] = None
    R: Optional[np.ndarray] = None
    alpha: Optional[np.ndarray] = None
    beta: Optional[np.ndarray] = None
    stats: Optional[np.ndarray] = None


class Info(NamedTuple):
    """Per-step diagnostics, each (B,).

    inlier_prob: E[z] (EKF-B family), the IMQ weight w^2 (WoLF), tr(R)/tr(Lambda) clipped to 1
    (EKF-IW family, a down-weighting factor), 1/0 accepted/rejected (ours), 1 (EKF); NaN where
    no observation was delivered. q_norm: spectral norm of the process noise used in the step.
    """

    inlier_prob: np.ndarray
    q_norm: np.ndarray
    reinit: Optional[np.ndarray] = None
    """(B,) bool where the step's belief was not finite and was re-initialised
    (`filters.registry`); None when no row was."""


@dataclass(frozen=True)
class Algorithm:
    """Component-level filter.

    update(xm, pf, y, st, params, g, dt, xp) -> (x, P, new_st, inlier, qnorm)
    coast(xm, pf, st, params, g, dt, xp) -> (P, new_st, qnorm)
    ``st`` is a dict of the filter's statistics as components (`unpack`/`pack` convert), ``g``
    the Q scale dt / q_dt_ref_s.
    """

    update: Callable
    coast: Callable
    init_stats: Callable[[int, FilterParams], dict]
    stat_fields: tuple = ()


SYM_FIELDS = ("Q", "R")


def _unpack_float(bel: Belief, fields) -> dict:
    st = {}
    for f in fields:
        v = getattr(bel, f)
        if f in SYM_FIELDS:
            a = v.ravel().tolist()
            st[f] = (a[0], a[1], a[2], a[4], a[5], a[8])
        elif f == "stats":
            st[f] = tuple(v[0].tolist())
        else:
            st[f] = float(v[0])
    return st


def _unpack_np(bel: Belief, fields) -> dict:
    st = {}
    for f in fields:
        v = getattr(bel, f)
        if f in SYM_FIELDS:
            st[f] = M.unpack_sym(v)
        elif f == "stats":
            st[f] = tuple(v[:, k] for k in range(v.shape[1]))
        else:
            st[f] = v
    return st


def _pack_float(st: dict) -> dict:
    out = {}
    for f, v in st.items():
        if f in SYM_FIELDS:
            out[f] = np.array(M.sym_to_list9(v)).reshape(1, 3, 3)
        elif f == "stats":
            out[f] = np.array([v], dtype=float)
        else:
            out[f] = np.array([v], dtype=float)
    return out


def _pack_np(st: dict, b: int) -> dict:
    out = {}
    for f, v in st.items():
        if f in SYM_FIELDS:
            out[f] = M.pack_sym(tuple(np.broadcast_to(c, (b,)) for c in v), b)
        elif f == "stats":
            out[f] = np.stack([np.broadcast_to(c, (b,)) for c in v], axis=1).astype(float)
        else:
            out[f] = np.broadcast_to(np.asarray(v, dtype=float), (b,)).copy()
    return out


def _vec(v, b: int) -> np.ndarray:
    if isinstance(v, np.ndarray) and v.shape == (b,):
        return v
    return np.full(b, float(v)) if np.ndim(v) == 0 else np.broadcast_to(v, (b,)).astype(float)


def _where_tree(c, a, b):
    if isinstance(a, tuple):
        return tuple(np.where(c, ai, bi) for ai, bi in zip(a, b))
    return np.where(c, a, b)


def make_init(alg: Algorithm):
    def init(x0, P0, params: FilterParams) -> Belief:
        """Belief from x0 ((3,) or (B,3)) and P0 (scalar*I, (3,3) or (B,3,3))."""
        x = np.atleast_2d(np.asarray(x0, dtype=float)).copy()
        b = x.shape[0]
        p = np.asarray(P0, dtype=float)
        if p.ndim == 0:
            p = float(p) * np.eye(3)
        p = np.broadcast_to(p, (b, 3, 3)).copy()
        fields = dict(Q=np.broadcast_to(params.q_matrix(), (b, 3, 3)).copy(),
                      R=np.broadcast_to(params.r_matrix(), (b, 3, 3)).copy())
        fields.update(alg.init_stats(b, params))
        return Belief(x, p, **fields)
    return init


def make_step(alg: Algorithm):
    fields = alg.stat_fields

    def step(belief: Belief, y, u, dt: float, params: FilterParams):
        """One filter step: predict over `dt` seconds under input `u`, then update with `y`.

        y: (B,3) ``[X, Y, psi]`` (a row with NaN: nothing delivered, predict only);
        u: (B,2) or (2,) model inputs (see `filters.models`); dt: seconds (scalar).
        """
        x = belief.x
        b = x.shape[0]
        g = (dt / params.q_dt_ref_s) if params.q_dt_ref_s else 1.0
        if b == 1:
            return _step_float(belief, y, u, dt, g, params)
        return _step_np(belief, y, u, dt, g, params, b)

    def _step_float(belief, y, u, dt, g, params):
        xp = M.FLOAT
        xl = belief.x[0].tolist()
        pl = belief.P.ravel().tolist()
        ua = np.asarray(u, dtype=float).ravel().tolist()
        xm, pf = predict(xl, (pl[0], pl[1], pl[2], pl[4], pl[5], pl[8]), ua[0], ua[1], dt,
                         params, xp)
        st = _unpack_float(belief, fields)
        yl = np.asarray(y, dtype=float).ravel().tolist()
        if yl[0] != yl[0] or yl[1] != yl[1] or yl[2] != yl[2]:
            p, st, qn = alg.coast(xm, pf, st, params, g, dt, xp)
            xn, inl = xm, math.nan
        else:
            xn, p, st, inl, qn = alg.update(xm, pf, yl, st, params, g, dt, xp)
        newf = _pack_float(st)
        bel = belief._replace(x=np.array([xn], dtype=float),
                              P=np.array(M.sym_to_list9(p), dtype=float).reshape(1, 3, 3), **newf)
        return bel, Info(np.array([inl], dtype=float), np.array([qn], dtype=float))

    def _step_np(belief, y, u, dt, g, params, b):
        xp = M.NUMPY
        x = belief.x
        u = np.asarray(u, dtype=float)
        if u.ndim == 1:
            u0, u1 = u[0], u[1]
        else:
            u0, u1 = u[:, 0], u[:, 1]
        xm, pf = predict((x[:, 0], x[:, 1], x[:, 2]), M.unpack_sym(belief.P), u0, u1, dt,
                         params, xp)
        st = _unpack_np(belief, fields)
        y = np.asarray(y, dtype=float)
        ysum = y[:, 0] + y[:, 1] + y[:, 2]
        valid = ysum == ysum  # False where any component is NaN
        nvalid = int(valid.sum())
        if nvalid == 0:
            p, st_n, qn = alg.coast(xm, pf, st, params, g, dt, xp)
            xn, inl = xm, np.full(b, np.nan)
        else:
            if nvalid == b:
                yc = (y[:, 0], y[:, 1], y[:, 2])
            else:
                yc = tuple(np.where(valid, y[:, k], xm[k]) for k in range(3))
            xn, p, st_n, inl, qn = alg.update(xm, pf, yc, st, params, g, dt, xp)
            if nvalid < b:
                pc, st_c, qn_c = alg.coast(xm, pf, st, params, g, dt, xp)
                xn = _where_tree(valid, xn, xm)
                p = _where_tree(valid, p, pc)
                st_n = {k: _where_tree(valid, v, st_c[k]) for k, v in st_n.items()}
                inl = np.where(valid, inl, np.nan)
                qn = np.where(valid, qn, qn_c)
        newf = _pack_np(st_n, b)
        xo = np.array(xn).T.reshape(b, 3)
        bel = belief._replace(x=xo, P=M.pack_sym(p, b), **newf)
        return bel, Info(_vec(inl, b), _vec(qn, b))

    return step


@dataclass(frozen=True)
class FilterSpec:
    """A registered filter: ``init(x0, P0, params)``, ``step(belief, y, u, dt, params)``."""

    name: str
    title: str
    init: Callable[..., Belief]
    step: Callable[..., Any]
    algorithm: Algorithm
    doc: str = ""
    raw_step: Optional[Callable[..., Any]] = None
    """The unguarded step (`filters.registry.guard_step` wraps `step`); None if not wrapped."""


def spec(name: str, title: str, alg: Algorithm, doc: str = "") -> FilterSpec:
    return FilterSpec(name, title, make_init(alg), make_step(alg), alg, doc)
