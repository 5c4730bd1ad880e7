"""The one angle wrap: headings and yaw differences in (-pi, pi], for floats and numpy arrays.

Every package wraps with `wrap_pi` (the filters' innovations, path headings, the fits'
residuals, MAVLink attitude), so an angle near +-pi means the same thing everywhere. It is one
expression without branches because the filters call it per component in their inner loop
(`tests/test_common_helpers.py`).
"""
from __future__ import annotations

import math

TAU = 2.0 * math.pi


def wrap_pi(a):
    """`a` (rad, a float or a numpy array) wrapped to (-pi, pi] (rounding can give -pi for the
    float just above pi)."""
    return math.pi - (math.pi - a) % TAU


def wrap_2pi(a):
    """`a` (rad, a float or a numpy array) wrapped to [0, 2 pi), as MAVLink's headings want
    (rounding can give 2 pi for a tiny negative `a`; callers take the result modulo 360 deg)."""
    return a % TAU
