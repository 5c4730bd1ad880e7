"""One parameter transform between physical values and solver coordinates.

value = ref * exp(z) for a log-space parameter (positive, scale-free steps), ref * z for a
linear one. Bounds and the finite-difference step are in z.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ParamTransform:
    """One fitted parameter: name, "log" | "lin", reference value, z bounds, z step.

    `group` says where the value goes ("vehicle": a `VehicleParams` field, "effect": an
    `Effects` field, "" when the caller maps names itself).
    """

    name: str
    kind: str
    ref: float
    lo: float
    hi: float
    step: float = 0.02
    group: str = ""

    @property
    def log(self) -> bool:
        return self.kind == "log"

    def value(self, z):
        # an unconverged standard error can put z + se far out: inf, not an overflow warning
        return self.ref * np.exp(np.minimum(z, 700.0)) if self.kind == "log" else self.ref * z

    def z_of(self, v: float, clip: bool = True) -> float:
        """Coordinate of value v (clipped to the bounds unless `clip` is False)."""
        if self.kind == "log":
            z = math.log(max(v, 1e-300) / self.ref)
        else:
            z = v / self.ref
        return float(np.clip(z, self.lo, self.hi)) if clip else float(z)

    def bounds(self) -> tuple[float, float]:
        return (self.lo, self.hi)


def from_value_bounds(name: str, init: float, lo: float, hi: float, group: str = "",
                      log_step: float = 1e-4) -> ParamTransform:
    """Transform for a parameter given by (initial value, value bounds): log space when the
    value is positive and bounded below by 0, linear (ref 1) otherwise."""
    if not lo <= init <= hi:
        raise ValueError(f"free parameter '{name}': initial value {init} outside [{lo}, {hi}]")
    if init > 0 and lo >= 0:
        z_lo = math.log(lo) if lo > 0 else -math.inf
        z_hi = math.log(hi) if math.isfinite(hi) else math.inf
        return ParamTransform(name, "log", 1.0, z_lo, z_hi, log_step, group)
    span = hi - lo
    step = 1e-4 * max(1.0, min(span, 10.0)) if math.isfinite(span) else 1e-4
    return ParamTransform(name, "lin", 1.0, float(lo), float(hi), step, group)
