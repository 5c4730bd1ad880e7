"""Math namespaces for code written once for Python floats and for numpy arrays.

Pure numeric kernels (the vehicle model's derivatives, the filters' closed-form 3x3 algebra) take
an `xp` argument: `FLOAT` (the `math` module and builtins: the fast path for one vehicle or one
filter, where numpy's per-call overhead dominates) or `NUMPY` (batched arrays). Plain arithmetic
is shared; only these functions differ.
"""
from __future__ import annotations

import math

import numpy as np


class FloatNS:
    """`math`-based namespace (scalars)."""

    name = "float"
    sqrt = staticmethod(math.sqrt)
    exp = staticmethod(math.exp)
    log = staticmethod(math.log)
    cos = staticmethod(math.cos)
    sin = staticmethod(math.sin)
    tan = staticmethod(math.tan)
    arctan = staticmethod(math.atan)
    tanh = staticmethod(math.tanh)
    abs = staticmethod(abs)
    maximum = staticmethod(max)
    minimum = staticmethod(min)

    @staticmethod
    def where(c, a, b):
        return a if c else b

    @staticmethod
    def sign(x):
        return (x > 0) - (x < 0)

    @staticmethod
    def arccos_clip(r):
        return math.acos(-1.0 if r < -1.0 else 1.0 if r > 1.0 else r)


class NumpyNS:
    """numpy namespace (arrays)."""

    name = "numpy"
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    cos = staticmethod(np.cos)
    sin = staticmethod(np.sin)
    tan = staticmethod(np.tan)
    arctan = staticmethod(np.arctan)
    tanh = staticmethod(np.tanh)
    abs = staticmethod(np.abs)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    where = staticmethod(np.where)
    sign = staticmethod(np.sign)

    @staticmethod
    def arccos_clip(r):
        return np.arccos(np.clip(r, -1.0, 1.0))


FLOAT = FloatNS()
