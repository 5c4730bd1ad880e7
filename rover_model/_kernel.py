"""The compiled RC dynamic model: one numba kernel for every integration of the model.

The same formulas and substep rule as the numpy reference `rover_model.dynamics_ref` (thesis
eq. 3.5 actuators in closed form, eq. 3.8 body with eq. 2.12 kinematics, the effects catalogue
of contracts section 3), written as loops over vehicles and substeps with plain floats: no
Python objects inside, constants hoisted out of the substep loop, and every vehicle its own
substep count and steering-transient substep (a batch of one in the reference). Imported
lazily by `rover_model.dynamics` on the first integration, so importing the model does not
import numba; compiled code is cached on disk (`cache=True`), so only the first call after an
install pays the compile.

Parameters arrive packed (`pack_params`): one row of `NP` floats per vehicle (or one row for
all) and `NE` effect floats shared by the batch.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys

# idle OpenMP threads sleep instead of spinning: on a shared machine a spinning pool takes the
# cores from the other processes (and from this one's next serial call)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_OPTIONAL_FOR_NUMBA = ("scipy.linalg", "cffi")
"""Modules numba imports while it sets up its typing and lowering registries, for features
this kernel does not use: `scipy.linalg` (only to note whether BLAS is there, for `np.dot`
and friends; their compilation looks again) and `cffi` (cffi function pointers). Their imports
are a large part of a cached start-up, so they stay hidden during that setup."""


@contextlib.contextmanager
def _without_optional_imports():
    """Make `_OPTIONAL_FOR_NUMBA` modules that are not imported yet fail to import inside
    the block (a None entry in `sys.modules`), and importable again after it. Only while this
    is the process's one thread: another one may import them meanwhile."""
    threads = sys.modules.get("threading")  # not imported: no other thread started by it
    alone = threads is None or threads.active_count() == 1
    hidden = [m for m in _OPTIONAL_FOR_NUMBA if alone and m not in sys.modules]
    for m in hidden:
        sys.modules[m] = None
    try:
        yield
    finally:
        for m in hidden:
            if m in sys.modules and sys.modules[m] is None:
                del sys.modules[m]


with _without_optional_imports():
    import numba  # noqa: E402
    from numba.core.registry import cpu_target as _cpu_target  # noqa: E402

    # the registries set up now (the first compile or cache load would do it)
    _cpu_target.target_context.refresh()

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

# packed vehicle parameter columns
(P_M, P_IZ, P_LF, P_LR, P_CA, P_CS, P_MU, P_KD, P_KW, P_TD, P_TW, P_RW, P_STRIM, P_TTRIM,
 P_SSIGN, P_VSMIN, P_VLO, P_VHI, P_VPEAK) = range(19)
NP = 19
# packed effect columns (the integrator's; `delay_s`, `marker_offset` and `pose_time_offset`
# are the callers'; `lag_s` is the grid's)
(E_RATE, E_DMAX, E_OFF, E_DB, E_SAG, E_FMAX, E_LEFT, E_RIGHT, E_TRIM, E_MUF, E_MUR, E_C, E_E,
 E_LAG, E_VFREE, E_ROLL, E_MOTOR, E_SDRAG, E_VISC, E_BIAS, E_CR) = range(21)
NE = 21
G_MPS2 = 9.81
RESIST_SIGN_MPS = 0.1  # `dynamics_ref.RESIST_SIGN_MPS`

TAU_KIN_S = 0.02
STIFF_GAIN = 1.0
TRANSIENT_RAD = 1e-6
TRANSIENT_TAUS = 6.0
TYRE_GAIN = 8.0
ETD_COST = 2.5
ETD_ON = 1.0
ETD_FULL = 1.5
JAC_REL = 1e-7
TAYLOR_TERMS = 11
_INV_FACT = np.array([1.0 / math.factorial(k + 3) for k in range(TAYLOR_TERMS + 1)])

def num_threads() -> int:
    """Threads the parallel entry points use (numba's setting, NUMBA_NUM_THREADS)."""
    return int(numba.get_num_threads())


_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(inline="always", **_JIT)
def _targets(us, ut, p, e, t_s):
    """Steering target (rad) and wheel speed target (rad/s): `dynamics_ref.actuator_targets`."""
    d = p[P_SSIGN] * p[P_KD] * (us - p[P_STRIM])
    if e[E_LEFT] != 0 or e[E_RIGHT] != 0 or e[E_TRIM] != 0:
        d = d + e[E_TRIM]
        lim = e[E_LEFT] if d > 0 else e[E_RIGHT]
        if lim > 0:
            d = lim * math.tanh(d / lim)
    dmax = e[E_DMAX]
    if dmax > 0:
        d = dmax * math.tanh(d / dmax)
    if e[E_OFF] != 0:
        d = d + e[E_OFF]
    er = ut - p[P_TTRIM]
    db = e[E_DB]
    if db > 0:
        a = max(abs(er) - db, 0.0)
        er = a if er > 0 else (-a if er < 0 else 0.0 * a)
    kw = p[P_KW]
    if e[E_SAG] > 0:
        kw = kw * max(1.0 - e[E_SAG] * t_s, 0.0)
    return d, kw * er


@njit(inline="always", **_JIT)
def _slew(y0, target, tau, rate, elapsed):
    """Exact y' = clip((target - y)/tau, -rate, rate) after `elapsed` s (`_slew_limited`)."""
    e0 = y0 - target
    a = abs(e0)
    s = 1.0 if e0 > 0 else (-1.0 if e0 < 0 else 0.0)
    band = rate * tau
    t1 = (a - band) / rate
    if elapsed < t1:
        return y0 - s * rate * elapsed
    return target + s * min(a, band) * math.exp(-(elapsed - max(t1, 0.0)) / tau)


@njit(inline="always", **_JIT)
def _magic(alpha, mu, load_n, c_alpha, shape_c, curv_e):
    """`dynamics_ref._magic`: Pacejka's lateral force with slope C_alpha at zero slip."""
    d = mu * load_n
    ba = c_alpha / (shape_c * d) * alpha
    return d * math.sin(shape_c * math.atan(ba - curv_e * (ba - math.atan(ba))))


@njit(inline="always", **_JIT)
def _deriv(psi, vx, vy, r, w, steer, cd, sd, p, e):
    """Body derivatives (dX, dY, dpsi, dvx, dvy, dr): `dynamics_ref._derivatives`."""
    m, iz, lf, lr = p[P_M], p[P_IZ], p[P_LF], p[P_LR]
    c = math.cos(psi)
    s = math.sin(psi)
    dx = vx * c - vy * s
    dy = vx * s + vy * c
    avx = abs(vx)
    lo, hi = p[P_VLO], p[P_VHI]
    dynamic = avx >= hi
    wb = 1.0
    vx_safe = vx
    if not dynamic:
        z = min(max((avx - lo) / (hi - lo), 0.0), 1.0)
        wb = z * z * (3.0 - 2.0 * z)
        if avx < lo:
            vx_safe = -lo if vx < 0 else lo
    alpha_f = steer - math.atan((vy + lf * r) / vx_safe)
    alpha_r = -math.atan((vy - lr * r) / vx_safe)
    ca_f = p[P_CA] * (1.0 - e[E_BIAS])
    ca_r = p[P_CA] * (1.0 + e[E_BIAS])
    f_yf = ca_f * alpha_f
    f_yr = ca_r * alpha_r
    if e[E_MUF] != 0 or e[E_MUR] != 0:
        wl = m * G_MPS2 / (lf + lr)
        if e[E_MUF] != 0:
            f_yf = _magic(alpha_f, e[E_MUF], wl * lr, ca_f, e[E_C], e[E_E])
        if e[E_MUR] != 0:
            f_yr = _magic(alpha_r, e[E_MUR], wl * lf, ca_r, e[E_CR] if e[E_CR] > 0 else e[E_C], e[E_E])
    fmax = e[E_FMAX]
    if fmax > 0:
        f_yf = fmax * math.tanh(f_yf / fmax)
        f_yr = fmax * math.tanh(f_yr / fmax)
    if e[E_MOTOR] > 0:
        f_xr = e[E_MOTOR] * w / p[P_KW]
    else:
        rw = p[P_RW] * w
        denom = max(max(abs(rw), avx), p[P_VSMIN])
        sigma = min(max((rw - vx) / denom, -1.0), 1.0)
        f_xr = p[P_CS] * sigma
    vfree = e[E_VFREE]
    if vfree > 0 and f_xr * vx > 0:
        f_xr = f_xr * max(1.0 - avx / vfree, 0.0)
    if e[E_ROLL] > 0:
        f_xr = f_xr - e[E_ROLL] * math.tanh(vx / RESIST_SIGN_MPS)
    if e[E_SDRAG] > 0:
        f_xr = f_xr - e[E_SDRAG] * abs(steer) * math.tanh(vx / RESIST_SIGN_MPS)
    if e[E_VISC] > 0:
        f_xr = f_xr - e[E_VISC] * vx
    f_yf_cd = f_yf * cd
    dvy_dyn = (f_yf_cd + f_yr) / m - r * vx
    dr_dyn = (lf * f_yf_cd - lr * f_yr) / iz
    if dynamic:
        dvx = (f_xr - f_yf * sd - p[P_MU] * vx * avx) / m + r * vy
        return dx, dy, r, dvx, dvy_dyn, dr_dyn
    dvx = (f_xr - wb * f_yf * sd - p[P_MU] * vx * avx) / m + r * vy
    tan_d = math.tan(min(max(steer, -1.4), 1.4))
    r_kin = vx * tan_d / (lf + lr)
    vy_kin = lr * r_kin
    dvy = wb * dvy_dyn + (1.0 - wb) * (vy_kin - vy) / TAU_KIN_S
    dr = wb * dr_dyn + (1.0 - wb) * (r_kin - r) / TAU_KIN_S
    return dx, dy, r, dvx, dvy, dr


@njit(inline="always", **_JIT)
def _local_rate(vx, rw, p, h_max):
    """The rate the substep rule resolves (1/s): `dynamics_ref.local_rate`."""
    slip_rate = p[P_CS] / (p[P_M] * max(max(abs(rw), abs(vx)), p[P_VSMIN]))
    tyre = _tyre_rate(vx, p)
    etd = max(slip_rate, tyre / TYRE_GAIN)
    rk4 = max(slip_rate, tyre)
    return rk4 if rk4 <= ETD_COST * max(etd, 1.0 / h_max) else etd


@njit(inline="always", **_JIT)
def _tyre_rate(vx, p):
    """Envelope rate of the lateral/yaw tyre modes (1/s): `dynamics_ref.tyre_rate`."""
    lo, hi = p[P_VLO], p[P_VHI]
    ve = max(abs(vx), p[P_VPEAK])
    z = min(max((ve - lo) / (hi - lo), 0.0), 1.0)
    tyre = z * z * (3.0 - 2.0 * z) * p[P_CA] / ve
    iz = p[P_IZ]
    return tyre * max(2.0 / p[P_M], (p[P_LF] ** 2 + p[P_LR] ** 2) / iz)


@njit(inline="always", **_JIT)
def _mm(a0, a1, a2, a3, b0, b1, b2, b3):
    return (a0 * b0 + a1 * b2, a0 * b1 + a1 * b3, a2 * b0 + a3 * b2, a2 * b1 + a3 * b3)


@njit(inline="always", **_JIT)
def _phi_double(e, p1, p2, p3):
    """`dynamics_ref._phi_double` on row-major 4-tuples."""
    e2 = _mm(e[0], e[1], e[2], e[3], e[0], e[1], e[2], e[3])
    q1 = _mm(p1[0], p1[1], p1[2], p1[3], e[0] + 1.0, e[1], e[2], e[3] + 1.0)
    ep2 = _mm(e[0], e[1], e[2], e[3], p2[0], p2[1], p2[2], p2[3])
    ep3 = _mm(e[0], e[1], e[2], e[3], p3[0], p3[1], p3[2], p3[3])
    n1 = (0.5 * q1[0], 0.5 * q1[1], 0.5 * q1[2], 0.5 * q1[3])
    n2 = (0.25 * (ep2[0] + p1[0] + p2[0]), 0.25 * (ep2[1] + p1[1] + p2[1]),
          0.25 * (ep2[2] + p1[2] + p2[2]), 0.25 * (ep2[3] + p1[3] + p2[3]))
    n3 = (0.125 * (ep3[0] + 0.5 * p1[0] + p2[0] + p3[0]),
          0.125 * (ep3[1] + 0.5 * p1[1] + p2[1] + p3[1]),
          0.125 * (ep3[2] + 0.5 * p1[2] + p2[2] + p3[2]),
          0.125 * (ep3[3] + 0.5 * p1[3] + p2[3] + p3[3]))
    return e2, n1, n2, n3


@njit(**_JIT)
def _etd_matrices(l0, l1, l2, l3, h):
    """`dynamics_ref._etd_matrices`: (E, E2, Q, F1, F2, F3) as row-major 4-tuples."""
    m0, m1, m2, m3 = 0.5 * h * l0, 0.5 * h * l1, 0.5 * h * l2, 0.5 * h * l3
    nrm = max(abs(m0) + abs(m1), abs(m2) + abs(m3))
    f, ex = math.frexp(nrm)
    s = max(0, ex + (1 if f > 0.5 else 0))
    sc = 2.0 ** -s
    x0, x1, x2, x3 = m0 * sc, m1 * sc, m2 * sc, m3 * sc
    c = _INV_FACT[TAYLOR_TERMS]
    p3 = (c, 0.0, 0.0, c)
    for k in range(TAYLOR_TERMS - 1, -1, -1):
        c = _INV_FACT[k]
        t = _mm(x0, x1, x2, x3, p3[0], p3[1], p3[2], p3[3])
        p3 = (t[0] + c, t[1], t[2], t[3] + c)
    t = _mm(x0, x1, x2, x3, p3[0], p3[1], p3[2], p3[3])
    p2 = (t[0] + 0.5, t[1], t[2], t[3] + 0.5)
    t = _mm(x0, x1, x2, x3, p2[0], p2[1], p2[2], p2[3])
    p1 = (t[0] + 1.0, t[1], t[2], t[3] + 1.0)
    t = _mm(x0, x1, x2, x3, p1[0], p1[1], p1[2], p1[3])
    e = (t[0] + 1.0, t[1], t[2], t[3] + 1.0)
    for _k in range(s):
        e, p1, p2, p3 = _phi_double(e, p1, p2, p3)
    e_half = e
    hh = 0.5 * h
    q = (hh * p1[0], hh * p1[1], hh * p1[2], hh * p1[3])
    e, p1, p2, p3 = _phi_double(e, p1, p2, p3)
    f1 = (h * (p1[0] - 3.0 * p2[0] + 4.0 * p3[0]), h * (p1[1] - 3.0 * p2[1] + 4.0 * p3[1]),
          h * (p1[2] - 3.0 * p2[2] + 4.0 * p3[2]), h * (p1[3] - 3.0 * p2[3] + 4.0 * p3[3]))
    f2 = (h * (p2[0] - 2.0 * p3[0]), h * (p2[1] - 2.0 * p3[1]),
          h * (p2[2] - 2.0 * p3[2]), h * (p2[3] - 2.0 * p3[3]))
    f3 = (h * (4.0 * p3[0] - p2[0]), h * (4.0 * p3[1] - p2[1]),
          h * (4.0 * p3[2] - p2[2]), h * (4.0 * p3[3] - p2[3]))
    return e, e_half, q, f1, f2, f3


@njit(**_JIT)
def _etd_substep(psi, vx, vy, r, h, sig, w1, st1, c1, s1, w2, st2, c2, s2, w4, st4, c4, s4,
                 a0, a1, a2, a3, a4, a5, p, e):
    """`dynamics_ref._substep` where the weight `sig` > 0, given the first stage's
    derivatives (a0..a5): the increments (dx, dy, dpsi, dvx) and the new (vy, r)."""
    ev = JAC_REL * (abs(vx) + abs(vy) + p[P_VHI])
    er = ev / (p[P_LF] + p[P_LR])
    kv = _deriv(psi, vx, vy + ev, r, w1, st1, c1, s1, p, e)
    kr = _deriv(psi, vx, vy, r + er, w1, st1, c1, s1, p, e)
    l0 = sig * (kv[4] - a4) / ev
    l1 = sig * (kr[4] - a4) / er
    l2 = sig * (kv[5] - a5) / ev
    l3 = sig * (kr[5] - a5) / er
    E, E2, Q, F1, F2, F3 = _etd_matrices(l0, l1, l2, l3, h)
    nav = a4 - (l0 * vy + l1 * r)
    nar = a5 - (l2 * vy + l3 * r)
    e2v = E2[0] * vy + E2[1] * r
    e2r = E2[2] * vy + E2[3] * r
    av = e2v + (Q[0] * nav + Q[1] * nar)
    ar = e2r + (Q[2] * nav + Q[3] * nar)
    hh = 0.5 * h
    b0, b1, b2, b3, b4, b5 = _deriv(psi + hh * a2, vx + hh * a3, av, ar, w2, st2, c2, s2, p,
                                    e)
    nbv = b4 - (l0 * av + l1 * ar)
    nbr = b5 - (l2 * av + l3 * ar)
    bv = e2v + (Q[0] * nbv + Q[1] * nbr)
    br = e2r + (Q[2] * nbv + Q[3] * nbr)
    k0, k1_, k2_, k3_, k4_, k5_ = _deriv(psi + hh * b2, vx + hh * b3, bv, br, w2, st2, c2, s2,
                                         p, e)
    ncv = k4_ - (l0 * bv + l1 * br)
    ncr = k5_ - (l2 * bv + l3 * br)
    eav = E2[0] * av + E2[1] * ar
    ear = E2[2] * av + E2[3] * ar
    gv = 2.0 * ncv - nav
    gr = 2.0 * ncr - nar
    cv = eav + (Q[0] * gv + Q[1] * gr)
    cr = ear + (Q[2] * gv + Q[3] * gr)
    d0, d1, d2, d3, d4, d5 = _deriv(psi + h * k2_, vx + h * k3_, cv, cr, w4, st4, c4, s4, p,
                                    e)
    ndv = d4 - (l0 * cv + l1 * cr)
    ndr = d5 - (l2 * cv + l3 * cr)
    g = h / 6.0
    sv = nbv + ncv
    sr = nbr + ncr
    vy_n = (E[0] * vy + E[1] * r) + (F1[0] * nav + F1[1] * nar) \
        + 2.0 * (F2[0] * sv + F2[1] * sr) + (F3[0] * ndv + F3[1] * ndr)
    r_n = (E[2] * vy + E[3] * r) + (F1[2] * nav + F1[3] * nar) \
        + 2.0 * (F2[2] * sv + F2[3] * sr) + (F3[2] * ndv + F3[3] * ndr)
    return (g * (a0 + 2 * b0 + 2 * k0 + d0), g * (a1 + 2 * b1 + 2 * k1_ + d1),
            g * (a2 + 2 * b2 + 2 * k2_ + d2), g * (a3 + 2 * b3 + 2 * k3_ + d3), vy_n, r_n)


@njit(**_JIT)
def n_substeps(dt_s, vx, rw, p, h_max):
    """Uniform RK4 substeps over `dt_s` for one vehicle (`dynamics_ref._n_substeps`)."""
    h = min(h_max, STIFF_GAIN / _local_rate(vx, rw, p, h_max))
    return max(1, int(math.ceil(dt_s / h - 1e-9)))


@njit(**_JIT)
def _step1(x, y, psi, vx, vy, r, w0, steer0, d_tgt, w_tgt, dt_s, p, e, n_fixed, trans, h_max):
    """One vehicle over one held-input interval; returns the 8 new state values.

    n_fixed: uniform substeps (<= 0: the stiffness rule); trans: 1 a steering transient
    substep first, 0 none, -1 when the steering is away from its target.
    """
    if not dt_s > 0:
        return x, y, psi, vx, vy, r, w0, steer0
    n = n_fixed
    if n <= 0:
        n = n_substeps(dt_s, vx, p[P_RW] * max(abs(w0), abs(w_tgt)), p, h_max)
    tau_d, tau_w = p[P_TD], p[P_TW]
    rate = e[E_RATE]
    if trans < 0:
        transient = abs(steer0 - d_tgt) > TRANSIENT_RAD
    else:
        transient = trans > 0
    ew = w0 - w_tgt
    es = steer0 - d_tgt
    t_tr = 0.0
    if transient:
        t_tr = min(dt_s / (n + 1), TRANSIENT_TAUS * tau_d)
    h_u = (dt_s - t_tr) / n
    n_tot = n + 1 if transient else n
    # the actuators' exponentials at the stage times, carried from substep to substep:
    # exp(-t/tau) at a substep start times the constant half- and full-substep factors
    qw2_u = math.exp(-0.5 * h_u / tau_w)
    qw_u = math.exp(-h_u / tau_w)
    qs2_u = math.exp(-0.5 * h_u / tau_d)
    qs_u = math.exp(-h_u / tau_d)
    ew_k = ew   # (w - w_tgt) at the substep start
    es_k = es   # (steer - d_tgt) at the substep start (no slew limit)
    st1 = steer0
    c1 = math.cos(steer0)
    s1 = math.sin(steer0)
    t0 = 0.0
    for k in range(n_tot):
        if transient and k == 0:
            h = t_tr
            qw2 = math.exp(-0.5 * h / tau_w)
            qw = math.exp(-h / tau_w)
            qs2 = math.exp(-0.5 * h / tau_d)
            qs = math.exp(-h / tau_d)
        else:
            h = h_u
            qw2, qw, qs2, qs = qw2_u, qw_u, qs2_u, qs_u
            t0 = t_tr + (k - 1) * h_u if transient else k * h_u
        w1 = w_tgt + ew_k
        w2 = w_tgt + ew_k * qw2
        ew_k = ew_k * qw
        w4 = w_tgt + ew_k
        if rate > 0:
            st2 = _slew(steer0, d_tgt, tau_d, rate, t0 + 0.5 * h)
            st4 = _slew(steer0, d_tgt, tau_d, rate, t0 + h)
        else:
            st2 = d_tgt + es_k * qs2
            es_k = es_k * qs
            st4 = d_tgt + es_k
        c2 = math.cos(st2)
        s2 = math.sin(st2)
        c4 = math.cos(st4)
        s4 = math.sin(st4)
        a0, a1, a2, a3, a4, a5 = _deriv(psi, vx, vy, r, w1, st1, c1, s1, p, e)
        zs = min(max((h * _tyre_rate(vx, p) - ETD_ON) / (ETD_FULL - ETD_ON), 0.0), 1.0)
        if zs > 0:
            sig = zs * zs * (3.0 - 2.0 * zs)
            dx_, dy_, dpsi, dvx, vy, r = _etd_substep(
                psi, vx, vy, r, h, sig, w1, st1, c1, s1, w2, st2, c2, s2, w4, st4, c4, s4,
                a0, a1, a2, a3, a4, a5, p, e)
            x = x + dx_
            y = y + dy_
            psi = psi + dpsi
            vx = vx + dvx
            st1, c1, s1 = st4, c4, s4
            continue
        hh = 0.5 * h
        b0, b1, b2, b3, b4, b5 = _deriv(psi + hh * a2, vx + hh * a3, vy + hh * a4, r + hh * a5,
                                        w2, st2, c2, s2, p, e)
        c0_, c1_, c2_, c3_, c4_, c5_ = _deriv(psi + hh * b2, vx + hh * b3, vy + hh * b4,
                                              r + hh * b5, w2, st2, c2, s2, p, e)
        d0, d1, d2, d3, d4, d5 = _deriv(psi + h * c2_, vx + h * c3_, vy + h * c4_, r + h * c5_,
                                        w4, st4, c4, s4, p, e)
        g = h / 6.0
        x = x + g * (a0 + 2 * b0 + 2 * c0_ + d0)
        y = y + g * (a1 + 2 * b1 + 2 * c1_ + d1)
        psi = psi + g * (a2 + 2 * b2 + 2 * c2_ + d2)
        vx = vx + g * (a3 + 2 * b3 + 2 * c3_ + d3)
        vy = vy + g * (a4 + 2 * b4 + 2 * c4_ + d4)
        r = r + g * (a5 + 2 * b5 + 2 * c5_ + d5)
        st1, c1, s1 = st4, c4, s4
    w = w_tgt + ew * math.exp(-dt_s / tau_w)
    if rate > 0:
        steer = _slew(steer0, d_tgt, tau_d, rate, dt_s)
    else:
        steer = d_tgt + es * math.exp(-dt_s / tau_d)
    return x, y, psi, vx, vy, r, w, steer


@njit(**_JIT)
def step_scalar(state, us, ut, dt_s, t_s, p, e, h_max):
    """`rc_dynamic_step_scalar`: state an 8-tuple of floats; returns the new 8-tuple."""
    d_tgt, w_tgt = _targets(us, ut, p, e, t_s)
    return _step1(state[0], state[1], state[2], state[3], state[4], state[5], state[6],
                  state[7], d_tgt, w_tgt, dt_s, p, e, 0, -1, h_max)


@njit(**_JIT)
def _step_rows(out, xs, d_tgt, w_tgt, dt_s, P, e, n_fixed, trans, h_max, lo, hi):
    for i in range(lo, hi):
        p = P[i] if P.shape[0] > 1 else P[0]
        n_i = n_fixed[i] if n_fixed.shape[0] > 1 else n_fixed[0]
        r = _step1(xs[i, 0], xs[i, 1], xs[i, 2], xs[i, 3], xs[i, 4], xs[i, 5], xs[i, 6],
                   xs[i, 7], d_tgt[i], w_tgt[i], dt_s, p, e, n_i, trans, h_max)
        for j in range(8):
            out[i, j] = r[j]


@njit(**_JIT)
def step_targets(xs, d_tgt, w_tgt, dt_s, P, e, n_fixed, trans, h_max):
    """Batched `step_from_targets`: xs (V, 8), targets (V,), P (V or 1, NP), n_fixed (V or
    1,) ints (<= 0: the stiffness rule per vehicle). Returns (V, 8)."""
    out = np.empty_like(xs)
    _step_rows(out, xs, d_tgt, w_tgt, dt_s, P, e, n_fixed, trans, h_max, 0, xs.shape[0])
    return out


@njit(parallel=True, **_JIT)
def step_targets_par(xs, d_tgt, w_tgt, dt_s, P, e, n_fixed, trans, h_max, n_chunks):
    """`step_targets` over `n_chunks` threads (large batches)."""
    out = np.empty_like(xs)
    v = xs.shape[0]
    for c in prange(n_chunks):
        _step_rows(out, xs, d_tgt, w_tgt, dt_s, P, e, n_fixed, trans, h_max,
                   c * v // n_chunks, (c + 1) * v // n_chunks)
    return out


@njit(**_JIT)
def _targets_rows(u, t_s, P, e):
    v = u.shape[0]
    d = np.empty(v)
    w = np.empty(v)
    for i in range(v):
        p = P[i] if P.shape[0] > 1 else P[0]
        d[i], w[i] = _targets(u[i, 0], u[i, 1], p, e, t_s)
    return d, w


@njit(**_JIT)
def step_commands(xs, u, dt_s, t_s, P, e, n_fixed, trans, h_max):
    """Batched `rc_dynamic_step`: xs (V, 8), u (V, 2) commands. Returns (V, 8)."""
    d, w = _targets_rows(u, t_s, P, e)
    return step_targets(xs, d, w, dt_s, P, e, n_fixed, trans, h_max)


@njit(**_JIT)
def step_commands_par(xs, u, dt_s, t_s, P, e, n_fixed, trans, h_max, n_chunks):
    """`step_commands` over `n_chunks` threads (large batches): the targets, then
    `step_targets_par`."""
    d, w = _targets_rows(u, t_s, P, e)
    return step_targets_par(xs, d, w, dt_s, P, e, n_fixed, trans, h_max, n_chunks)


@njit(**_JIT)
def _grid_rows(out, x0, u, ub, dt_s, t0_s, P, e, n_fixed, m, frac, delayed, transients,
               h_max, lo, hi):
    n = u.shape[1]
    lag = e[E_LAG]
    for i in range(lo, hi):
        p = P[i] if P.shape[0] > 1 else P[0]
        n_i = n_fixed[i] if n_fixed.shape[0] > 1 else n_fixed[0]
        uf = ub[i, 1]  # the lagged throttle (`drivetrain`), settled before the grid
        s = (x0[i, 0], x0[i, 1], x0[i, 2], x0[i, 3], x0[i, 4], x0[i, 5], x0[i, 6], x0[i, 7])
        for j in range(8):
            out[i, 0, j] = s[j]
        for k in range(n):
            t = t0_s + k * dt_s
            # (command index, sub-interval start, length) of the one or two held pieces
            for piece in range(2 if (delayed and frac > 0) else 1):
                if not delayed:
                    jc, ta, hs = k, t, dt_s
                elif frac == 0.0:
                    jc, ta, hs = k - m, t, dt_s
                elif piece == 0:
                    jc, ta, hs = k - m - 1, t, frac * dt_s
                else:
                    jc, ta, hs = k - m, t + frac * dt_s, (1 - frac) * dt_s
                if jc < 0:
                    us, ut = ub[i, 0], ub[i, 1]
                else:
                    us, ut = u[i, jc, 0], u[i, jc, 1]
                if transients:
                    if jc < 0:
                        tr = 0
                    else:
                        prev = ub[i, 0] if jc - 1 < 0 else u[i, jc - 1, 0]
                        tr = 1 if us != prev else 0
                else:
                    tr = -1
                if lag > 0:
                    # `dynamics_ref.lagged_throttle`: the interval mean of the lagged command
                    g = -math.expm1(-hs / lag)
                    e0 = uf - ut
                    ut = ut + e0 * g * (lag / hs)
                    uf = uf - e0 * g
                d_tgt, w_tgt = _targets(us, ut, p, e, ta)
                s = _step1(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], d_tgt, w_tgt, hs,
                           p, e, n_i, tr, h_max)
            for j in range(8):
                out[i, k + 1, j] = s[j]


@njit(**_JIT)
def grid(x0, u, ub, dt_s, t0_s, P, e, n_fixed, m, frac, delayed, transients, h_max):
    """Batched `simulate_grid`: x0 (V, 8), u (V, N, 2), ub (V, 2) the command before the grid;
    `delayed` with whole-step delay `m` and fractional part `frac` (the `latency` effect).
    Returns (V, N + 1, 8)."""
    out = np.empty((x0.shape[0], u.shape[1] + 1, 8))
    _grid_rows(out, x0, u, ub, dt_s, t0_s, P, e, n_fixed, m, frac, delayed, transients, h_max,
               0, x0.shape[0])
    return out


@njit(parallel=True, **_JIT)
def grid_par(x0, u, ub, dt_s, t0_s, P, e, n_fixed, m, frac, delayed, transients, h_max,
             n_chunks):
    """`grid` over `n_chunks` threads (large batches)."""
    out = np.empty((x0.shape[0], u.shape[1] + 1, 8))
    v = x0.shape[0]
    for c in prange(n_chunks):
        _grid_rows(out, x0, u, ub, dt_s, t0_s, P, e, n_fixed, m, frac, delayed, transients,
                   h_max, c * v // n_chunks, (c + 1) * v // n_chunks)
    return out


@njit(inline="always", **_JIT)
def _slew_hold(y, target, h, rate_h, band, rate, tau):
    """One hold of `slew_rows`: `h` s towards `target` from `y` (`rate_h` = rate * h)."""
    e0 = y - target
    a = abs(e0)
    t1 = (a - band) / rate
    if h < t1:
        return y - math.copysign(rate_h, e0)
    return target + math.copysign(min(a, band), e0) * math.exp(-max(h - max(t1, 0.0), 0.0) / tau)


@njit(**_JIT)
def slew_rows(d, tau, rate, h1, h2):
    """`gcs.ident.signals.slew_history` for each row of the targets d (B, N), with that row's
    time constant tau (B,): the same operations in the same order. Returns (B, N)."""
    b, n = d.shape
    out = np.empty((b, n))
    rh1, rh2 = rate * h1, rate * h2
    for i in range(b):
        ti = max(tau[i], 1e-9)
        band = rate * ti
        y = d[i, 0]
        out[i, 0] = y
        for k in range(n - 1):
            if h1 > 0:
                y = _slew_hold(y, d[i, k - 1] if k > 0 else d[i, 0], h1, rh1, band, rate, ti)
            y = _slew_hold(y, d[i, k], h2, rh2, band, rate, ti)
            out[i, k + 1] = y
    return out
