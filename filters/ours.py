"""`ekf_aqr`: our filter. EKF with a memory-based adaptive Q, isolated-outlier rejection and
recognition of the stale frame that ends a packet loss.

Per step (H = I, residuals wrapped):

1. Predict once: x^- = f(x, u), P^- = F P F^T + Q_t, with Q_t = Q0 + diag(q_pos, q_pos, q_psi)
   (the adaptive excess, >= 0, carried across steps).
2. No frame: predict only; the time since the last delivered frame grows by dt.
3. Stale frame: when the time since the last delivered frame reaches `stale_gap_s`, the frame is
   the one stored at the start of the loss (thesis Table 5.1) and is dropped; the next
   suspicious frame is then trusted (the state has coasted through the gap).
4. Gate: NIS = e^T S^-1 e with S = P^- + R. A frame with NIS > `gate` is suspicious. Outliers are
   isolated and independent, model drift is persistent and repeats itself: a suspicious frame
   is rejected unless it is the (max_run+1)-th of a run of suspicious frames whose innovations
   agree with each other (within the gate, covariance 2R), or the first after a stale frame;
   then it is accepted with P^- inflated by NIS / gate, so the filter re-locks.
5. Adaptive Q (accepted frames only): exponentially weighted (forgetting `lam`, 0.98: about 5 s
   at 10 Hz) means of the
   squared innovation D and of its predicted variance T = diag(F P F^T + Q0 + R), for the position
   pair and for yaw; the excess is q = max(0, D - (1 + margin) T) per axis. The margin (0.25,
   about 2.5 standard deviations of the position mean) keeps Q at Q0 when the model is right,
   so without discrepancy the filter is the EKF; under discrepancy the innovation outgrows its
   prediction and Q follows. A persistent bias (e.g. a speed map 15 % off) is tracked as
   noise, which is only an approximation: there the per-step VB estimates of EKF-B-adp and
   EKF-IW-adp do better (see the bench's --discrepancy-probe).

stats columns (belief.stats): [time since last frame (s), run of mutually consistent suspicious
frames, D_pos, T_pos, D_psi, T_psi (per axis, per `q_dt_ref_s`), innovation of the last
suspicious frame (3), trust-next flag (set by a stale frame)]. A run continues only while each
suspicious innovation agrees with the previous one within the gate (covariance 2R): drift
repeats itself, independent outliers do not.
"""
from __future__ import annotations

import numpy as np

from . import _math as M
from .core import Algorithm

def _q_used(params, st, g):
    q0 = params._q6
    dp, tp, dy, ty = st["stats"][2:6]
    m = 1.0 + params.margin
    ep = _excess(dp, tp, m)
    return (q0[0] + ep, q0[1], q0[2], q0[3] + ep, q0[4], q0[5] + _excess(dy, ty, m))


def _excess(d, t, m):
    v = d - m * t
    return v * (v > 0)


def _scale(c, g):
    return c if g == 1.0 else tuple(v * g for v in c)


def _update(xm, pf, y, st, params, g, dt, xp):
    gap, run, dp, tp, dy, ty, p0, p1, p2, trust = st["stats"]
    q = _scale(_q_used(params, st, g), g)
    pm = M.sym_add(pf, q)
    e = (y[0] - xm[0], y[1] - xm[1], M.wrap(y[2] - xm[2]))
    r = params._r6
    si, _ = M.sym_inv(M.sym_add(pm, r))
    nis = M.quad(si, *e)
    stale = (gap + dt) >= params.stale_gap_s
    susp = nis > params.gate
    # Consistency with the previous suspicious frame: drift repeats, outliers do not.
    d0, d1, d2 = e[0] - p0, e[1] - p1, M.wrap(e[2] - p2)
    ri = params._rinv6
    cons = (run > 0.0) & (0.5 * M.quad(ri, d0, d1, d2) < params.gate)
    run_n = xp.where(susp, xp.where(cons, run + 1.0, 1.0), 0.0)
    relock = susp & ((run_n > params.max_run) | (trust > 0.0))
    if xp is M.NUMPY:
        accept = (~susp | relock) & ~stale
    else:
        accept = ((not susp) or relock) and not stale
    infl = xp.where(relock, nis / params.gate, 1.0)
    pmi = tuple(v * infl for v in pm)
    if params._r_diag:
        xu, pu, _ = M.kf_update_diag(xm, pmi, e, r)
    else:
        xu, pu, _ = M.kf_update(xm, pmi, e, r, xp)
    x = M.sym_where(accept, xu, xm, xp)
    p = M.sym_where(accept, pu, pm, xp)
    trust_n = xp.where(stale, 1.0, xp.where(accept, 0.0, trust))
    pn = M.sym_where(susp, e, (p0, p1, p2), xp)
    # Innovation moments per reference step (divided by g: per q_dt_ref_s).
    if g > 0:
        lam = params.lam
        ig = 1.0 / g
        q0 = params._q6
        d_pos = 0.5 * (e[0] * e[0] + e[1] * e[1]) * ig
        t_pos = 0.5 * (pf[0] + pf[3] + r[0] + r[3]) * ig + 0.5 * (q0[0] + q0[3])
        d_psi = e[2] * e[2] * ig
        t_psi = (pf[5] + r[5]) * ig + q0[5]
        dp_n, tp_n, dy_n, ty_n = M.sym_where(
            accept, (lam * dp + (1.0 - lam) * d_pos, lam * tp + (1.0 - lam) * t_pos,
                     lam * dy + (1.0 - lam) * d_psi, lam * ty + (1.0 - lam) * t_psi),
            (dp, tp, dy, ty), xp)
    else:  # dt = 0: no time passed, the per-time moments are not updated
        dp_n, tp_n, dy_n, ty_n = dp, tp, dy, ty
    st_n = {"stats": (gap * 0.0, run_n, dp_n, tp_n, dy_n, ty_n) + pn + (trust_n,),
            "Q": _q_used(params, st, g)}
    inl = xp.where(accept, 1.0, 0.0)
    return x, p, st_n, inl, M.sym_eigmax(q, xp)


def _coast(xm, pf, st, params, g, dt, xp):
    s = st["stats"]
    q = _scale(_q_used(params, st, g), g)
    return (M.sym_add(pf, q), {"stats": (s[0] + dt,) + tuple(s[1:]), "Q": _q_used(params, st, g)},
            M.sym_eigmax(q, xp))


def _init_stats(b, params):
    q0 = params._q6
    r = params._r6
    t_pos = 0.5 * (r[0] + r[3] + q0[0] + q0[3])
    t_psi = r[5] + q0[5]
    st = np.zeros((b, 10))
    st[:, 2] = t_pos
    st[:, 3] = t_pos
    st[:, 4] = t_psi
    st[:, 5] = t_psi
    return {"stats": st}


OURS = Algorithm(_update, _coast, _init_stats, ("stats",))
"""Q in the belief is the Q0 + excess of the step (per `q_dt_ref_s`)."""
