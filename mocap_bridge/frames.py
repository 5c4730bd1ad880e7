"""Motion-capture axes -> our ENU frame (pure; no I/O).

OptiTrack Motive streams a right-handed, Y-up world: ``x`` along the calibration square's long
edge, ``y`` up, ``z`` towards the viewer. With the usual ground-plane calibration ENU is
``x_enu = x_motive``, ``y_enu = -z_motive``, ``z_enu = y_motive`` (a rotation, det +1).
`AxisMap` makes this configurable: each ENU axis names a signed Motive axis (``"x"``, ``"-z"``...).

Yaw: the rigid body's forward axis (`body_forward`, the body axis that pointed along the rover's
nose when the rigid body was created in Motive; default Motive ``x``) is rotated by the streamed
quaternion into the Motive world, mapped to ENU and projected on the ground plane:
``yaw = atan2(f_y, f_x) + yaw_offset_rad``. This stays correct for small roll/pitch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rover_common.angles import wrap_pi

_AXES = {"x": 0, "y": 1, "z": 2}


def signed_axis(spec: str) -> tuple[int, float]:
    """`"-z"` -> (2, -1.0); raises ValueError naming the bad spec."""
    s = spec.strip().lower()
    sign = 1.0
    if s[:1] in "+-":
        sign = -1.0 if s[0] == "-" else 1.0
        s = s[1:]
    if s not in _AXES:
        raise ValueError(f"axis {spec!r}: expected one of x, y, z with an optional sign")
    return _AXES[s], sign


@dataclass(frozen=True)
class AxisMap:
    """ENU axes as signed Motive axes, the body's forward axis, and a yaw offset (rad)."""

    x: str = "x"
    y: str = "-z"
    z: str = "y"
    body_forward: str = "x"
    yaw_offset_rad: float = 0.0

    def __post_init__(self):
        m = self.matrix()
        if abs(abs(np.linalg.det(m)) - 1.0) > 1e-9:
            raise ValueError(f"axes x={self.x!r}, y={self.y!r}, z={self.z!r} are not a permutation "
                             "of the Motive axes")
        col, _ = signed_axis(self.body_forward)
        if abs(m[2, col]) > 0.5:
            raise ValueError(f"body_forward {self.body_forward!r} maps to the ENU up axis "
                             f"(z={self.z!r}); it must be a horizontal body axis")

    def matrix(self) -> np.ndarray:
        """3x3 signed permutation A with ``v_enu = A @ v_motive``."""
        a = np.zeros((3, 3))
        for row, spec in enumerate((self.x, self.y, self.z)):
            col, sign = signed_axis(spec)
            a[row, col] = sign
        return a


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Rotation matrix (body -> world) of a unit quaternion (normalised here)."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not n > 0 or not math.isfinite(n):
        raise ValueError("quaternion has zero or non-finite norm")
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


class MotiveToEnu:
    """Precomputed converter of one `AxisMap`: ``(pos, quat) -> (x, y, z, yaw)`` in ENU."""

    def __init__(self, axes: AxisMap = AxisMap()):
        self.axes = axes
        self.a = axes.matrix()
        col, sign = signed_axis(axes.body_forward)
        self.fwd = np.zeros(3)
        self.fwd[col] = sign

    def __call__(self, pos, quat) -> tuple[float, float, float, float]:
        p = self.a @ np.asarray(pos, dtype=float)
        f = self.a @ (quat_to_matrix(*quat) @ self.fwd)
        yaw = math.atan2(f[1], f[0]) + self.axes.yaw_offset_rad
        yaw = wrap_pi(yaw)
        return float(p[0]), float(p[1]), float(p[2]), yaw


def enu_to_motive(x: float, y: float, z: float, yaw: float, axes: AxisMap = AxisMap()):
    """Inverse of `MotiveToEnu` for a level body: Motive position and quaternion (qx, qy, qz, qw).

    Used by the fake NatNet sender and the tests. The quaternion is the rotation by `yaw` about
    the ENU up axis expressed in Motive axes, so the body's forward axis maps back to `yaw`.
    """
    a = axes.matrix()
    pos_m = a.T @ np.array([x, y, z], dtype=float)
    col, sign = signed_axis(axes.body_forward)
    f0 = a[:, col] * sign  # the forward axis in ENU for the identity orientation
    yaw_b = yaw - axes.yaw_offset_rad - math.atan2(f0[1], f0[0])
    c, s = math.cos(yaw_b), math.sin(yaw_b)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # Body forward f_b; we need R_m with A R_m f_b = rz @ (A f_b) for the level rover, i.e.
    # R_m = A^T rz A (a rotation about Motive's up axis when det A = +1).
    r = a.T @ rz @ a  # det +1 even if A is a reflection
    return tuple(pos_m), _matrix_to_quat(r)


def _matrix_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x = 0.25 * s, (r[2, 1] - r[1, 2]) / s
        y, z = (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x = (r[2, 1] - r[1, 2]) / s, 0.25 * s
        y, z = (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s
        y, z = 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s
        y, z = (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))
