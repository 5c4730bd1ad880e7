"""Closed-form 3x3 algebra on components, shared by the scalar and the batched path.

Every filter is written once, on the six components of a symmetric 3x3 matrix
``(a00, a01, a02, a11, a12, a22)`` and the three of a vector, with a math namespace `xp`:
`FLOAT` (Python floats and the `math` module; the B = 1 fast path of the live GCS) or `NUMPY`
(arrays of shape (B,); the batched path). Plain arithmetic is shared; only the few functions
below differ. The closed forms (cofactor inverse, ``P - K P`` on the upper triangle) avoid
numpy's per-call overhead on tiny matrices, which dominates a 3-state filter.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import digamma as _np_digamma

from rover_common.angles import wrap_pi
from rover_common.mathns import FloatNS, NumpyNS

TAU = 2.0 * math.pi
PI = math.pi


def _digamma_float(x: float) -> float:
    """psi(x) for x > 0: recurrence up to 6, then the asymptotic series (error < 1e-12)."""
    if x <= 0.0:
        return -math.inf if x == 0.0 else math.nan
    acc = 0.0
    while x < 6.0:
        acc -= 1.0 / x
        x += 1.0
    f = 1.0 / (x * x)
    return acc + math.log(x) - 0.5 / x - f * (1.0 / 12 - f * (1.0 / 120 - f * (1.0 / 252 - f * (
        1.0 / 240 - f / 132))))


class _Float(FloatNS):
    """`rover_common.mathns.FloatNS` plus digamma (scalars: one filter)."""

    digamma = staticmethod(_digamma_float)


class _Numpy(NumpyNS):
    """`rover_common.mathns.NumpyNS` plus digamma (arrays (B,): batched filters)."""

    digamma = staticmethod(_np_digamma)


FLOAT = _Float()
NUMPY = _Numpy()


wrap = wrap_pi


def sym_add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5])


def sym_inv(s):
    """Inverse of a symmetric 3x3 (components) by cofactors; returns (inverse, determinant)."""
    s00, s01, s02, s11, s12, s22 = s
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    k = 1.0 / det
    return (c00 * k, c01 * k, c02 * k, c11 * k, c12 * k, c22 * k), det


def quad(si, e0, e1, e2):
    """e^T A e for symmetric A given by components."""
    return (si[0] * e0 * e0 + si[3] * e1 * e1 + si[5] * e2 * e2
            + 2.0 * (si[1] * e0 * e1 + si[2] * e0 * e2 + si[4] * e1 * e2))


def trace_prod(a, b):
    """tr(A B) for symmetric A, B."""
    return (a[0] * b[0] + a[3] * b[3] + a[5] * b[5]
            + 2.0 * (a[1] * b[1] + a[2] * b[2] + a[4] * b[4]))


def outer_plus(e0, e1, e2, c):
    """e e^T + C (symmetric components)."""
    return (e0 * e0 + c[0], e0 * e1 + c[1], e0 * e2 + c[2], e1 * e1 + c[3], e1 * e2 + c[4],
            e2 * e2 + c[5])


def kf_update(xm, pm, e, r, xp):
    """`kf_update_identity` on the path's best form (stacked arrays when batched)."""
    if xp is NUMPY:
        return kf_update_identity_np(xm, pm, e, r)
    return kf_update_identity(xm, pm, e, r)


def kf_update_identity(xm, pm, e, r):
    """Kalman update with H = I (thesis eq. 2.27): returns (x, P, S^-1).

    xm: prior mean (3 comps); pm: prior covariance P^- (6); e: residual y - h(x^-) already
    wrapped (3); r: observation covariance (6). K = P^- S^-1, x = x^- + K e,
    P = P^- - K S K^T = P^- - K P^- (upper triangle; symmetric by construction).
    """
    p00, p01, p02, p11, p12, p22 = pm
    si, _ = sym_inv((p00 + r[0], p01 + r[1], p02 + r[2], p11 + r[3], p12 + r[4], p22 + r[5]))
    i00, i01, i02, i11, i12, i22 = si
    k00 = p00 * i00 + p01 * i01 + p02 * i02
    k01 = p00 * i01 + p01 * i11 + p02 * i12
    k02 = p00 * i02 + p01 * i12 + p02 * i22
    k10 = p01 * i00 + p11 * i01 + p12 * i02
    k11 = p01 * i01 + p11 * i11 + p12 * i12
    k12 = p01 * i02 + p11 * i12 + p12 * i22
    k20 = p02 * i00 + p12 * i01 + p22 * i02
    k21 = p02 * i01 + p12 * i11 + p22 * i12
    k22 = p02 * i02 + p12 * i12 + p22 * i22
    e0, e1, e2 = e
    x = (xm[0] + k00 * e0 + k01 * e1 + k02 * e2,
         xm[1] + k10 * e0 + k11 * e1 + k12 * e2,
         xm[2] + k20 * e0 + k21 * e1 + k22 * e2)
    p = (p00 - (k00 * p00 + k01 * p01 + k02 * p02),
         p01 - (k00 * p01 + k01 * p11 + k02 * p12),
         p02 - (k00 * p02 + k01 * p12 + k02 * p22),
         p11 - (k10 * p01 + k11 * p11 + k12 * p12),
         p12 - (k10 * p02 + k11 * p12 + k12 * p22),
         p22 - (k20 * p02 + k21 * p12 + k22 * p22))
    return x, p, si


def kf_update_diag(xm, pm, e, r):
    """`kf_update_identity` for a diagonal R (components 1, 2, 4 of `r` are ignored).

    With H = I, K = P^- S^-1 = I - R S^-1, so x = x^- + e - R S^-1 e and
    P = P^- - K P^- = R - R S^-1 R: about half the operations of the general form.
    """
    r0, r3, r5 = r[0], r[3], r[5]
    p00, p01, p02, p11, p12, p22 = pm
    si, _ = sym_inv((p00 + r0, p01, p02, p11 + r3, p12, p22 + r5))
    i00, i01, i02, i11, i12, i22 = si
    e0, e1, e2 = e
    z0 = i00 * e0 + i01 * e1 + i02 * e2
    z1 = i01 * e0 + i11 * e1 + i12 * e2
    z2 = i02 * e0 + i12 * e1 + i22 * e2
    x = (xm[0] + (e0 - r0 * z0), xm[1] + (e1 - r3 * z1), xm[2] + (e2 - r5 * z2))
    p = (r0 - r0 * r0 * i00, -(r0 * r3) * i01, -(r0 * r5) * i02, r3 - r3 * r3 * i11,
         -(r3 * r5) * i12, r5 - r5 * r5 * i22)
    return x, p, si


def sym_eigmax(a, xp):
    """Largest eigenvalue (= spectral norm for PSD) of a symmetric 3x3 (trigonometric method)."""
    a00, a01, a02, a11, a12, a22 = a
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    d0, d1, d2 = a00 - q, a11 - q, a22 - q
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1
    p = xp.sqrt(p2 / 6.0) + 1e-300
    b00, b11, b22 = d0 / p, d1 / p, d2 / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))
    phi = xp.arccos_clip(r) / 3.0
    return q + 2.0 * p * xp.cos(phi)


def sym_where(c, a, b, xp):
    """Row-wise choice between component tuples `a` (where c) and `b`; skips np.where when the
    condition is uniform (the common case: no outlier in the batch)."""
    if xp is NUMPY:
        if c.all():
            return a
        if not c.any():
            return b
        return tuple(np.where(c, ai, bi) for ai, bi in zip(a, b))
    return a if c else b


def sym_from_matrix(m) -> tuple:
    """Components of a (..., 3, 3) array (symmetrised) as arrays (...)/floats."""
    m = np.asarray(m, dtype=float)
    return (m[..., 0, 0], 0.5 * (m[..., 0, 1] + m[..., 1, 0]), 0.5 * (m[..., 0, 2] + m[..., 2, 0]),
            m[..., 1, 1], 0.5 * (m[..., 1, 2] + m[..., 2, 1]), m[..., 2, 2])


def sym_to_list9(c) -> list:
    a00, a01, a02, a11, a12, a22 = c
    return [a00, a01, a02, a01, a11, a12, a02, a12, a22]


def pack_sym(c, b: int) -> np.ndarray:
    """Components (arrays (B,)) -> (B, 3, 3)."""
    a00, a01, a02, a11, a12, a22 = c
    return np.array((a00, a01, a02, a01, a11, a12, a02, a12, a22)).T.reshape(b, 3, 3)


def unpack_sym(m: np.ndarray) -> tuple:
    """(B, 3, 3) -> components (views, upper triangle)."""
    return (m[:, 0, 0], m[:, 0, 1], m[:, 0, 2], m[:, 1, 1], m[:, 1, 2], m[:, 2, 2])


def matrix3(value, name: str = "matrix") -> np.ndarray:
    """A 3x3 matrix from a scalar (times I), 3 numbers (diagonal) or 9 numbers (row major)."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return float(a) * np.eye(3)
    a = a.ravel()
    if a.size == 1:
        return float(a[0]) * np.eye(3)
    if a.size == 3:
        return np.diag(a)
    if a.size == 9:
        return a.reshape(3, 3)
    raise ValueError(f"{name}: expected a scalar, 3 or 9 numbers, got {a.size}")


# --- stacked (numpy) forms: a few wide operations instead of ~130 narrow ones ----------------

# symmetric component index of the full 3x3 entry (i, j)
_S = ((0, 1, 2), (1, 3, 4), (2, 4, 5))
# cofactors c_k = s[a] s[b] - s[c] s[d] for the 6 components
_CA = np.array([3, 2, 1, 0, 1, 0])
_CB = np.array([5, 4, 4, 5, 2, 3])
_CC = np.array([4, 1, 2, 2, 0, 1])
_CD = np.array([4, 5, 3, 2, 4, 1])
# K (row-major 9) = P Si: K_ij = sum_k P_ik Si_kj
_KP = np.array([_S[i][k] for i in range(3) for j in range(3) for k in range(3)])
_KS = np.array([_S[k][j] for i in range(3) for j in range(3) for k in range(3)])
# (K P^-)_ij for the 6 upper-triangle (i, j): sum_k K_ik P_kj
_UT = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_PK = np.array([3 * i + k for i, j in _UT for k in range(3)])
_PP = np.array([_S[k][j] for i, j in _UT for k in range(3)])


def _stack(c) -> np.ndarray:
    """Components (arrays (B,) and/or floats) -> (k, B) or (k, 1) array."""
    try:
        a = np.array(c, dtype=float)
    except ValueError:  # floats mixed with arrays
        return np.array(np.broadcast_arrays(*c), dtype=float)
    return a[:, None] if a.ndim == 1 else a


def kf_update_identity_np(xm, pm, e, r):
    """`kf_update_identity` for arrays (B,), with the algebra on stacked (6, B) / (9, B) arrays."""
    p = _stack(pm)
    s = p + _stack(r)
    c = s[_CA] * s[_CB] - s[_CC] * s[_CD]
    det = s[0] * c[0] + s[1] * c[1] + s[2] * c[2]
    si = c * (1.0 / det)
    k = (p[_KP] * si[_KS]).reshape(9, 3, -1).sum(axis=1)
    ev = _stack(e)
    k3 = k.reshape(3, 3, -1)
    x = _stack(xm) + (k3 * ev[None]).sum(axis=1)
    pn = p - (k[_PK] * p[_PP]).reshape(6, 3, -1).sum(axis=1)
    return tuple(x), tuple(pn), tuple(si)
