"""Filter parameters: one frozen dataclass for every filter (each reads the fields it needs).

Units: Q per step of `q_dt_ref_s` seconds (m^2, m^2, rad^2; scaled by dt / q_dt_ref_s at other
steps; None = per step whatever dt, as in the thesis), R in m^2, m^2, rad^2.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Optional

import numpy as np

from rover_common.config import ConfigError, field_range, from_mapping

from . import _math as M

MODELS = ("kinematic", "rc_kinematic", "linear")

@dataclass(frozen=True)
class Range:
    """One tunable hyperparameter of a filter's search space (`gcs.tune`): the closed interval
    [lo, hi], sampled log-uniformly if `log`, as integers if `integer`."""

    lo: float
    hi: float
    log: bool = False
    integer: bool = False

    def __post_init__(self) -> None:
        if not self.lo < self.hi or (self.log and self.lo <= 0):
            raise ValueError(f"bad search range [{self.lo}, {self.hi}] (log={self.log})")

    def contains(self, v: float) -> bool:
        return self.lo <= v <= self.hi


PARAM_FLOOR = 1e-3
"""Beta shape parameters are floored here: the thesis tables list beta0 = 0.0 (a value rounded
to one decimal by the optimiser's report); psi(0) is -inf, so 0 itself is not a Beta prior."""


@dataclass(frozen=True)
class FilterParams:
    """Parameters of every filter in the registry (thesis Tables 5.3/5.6/5.8 names).

    - model: process model. ``kinematic``: bicycle (eq. 2.1) with u = [delta_rad, v_mps];
      ``rc_kinematic``: eq. 3.9 with u = [steer_pwm, throttle_pwm] through the maps
      ``v = k_v*throttle + v0``, ``delta = k_delta*steer + delta0`` (eq. 3.6/3.7);
      ``linear``: x <- F x (u ignored), for tests against the textbook KF.
    - Q, R: 1, 3 or 9 numbers (times I, diagonal, row-major 3x3). Q is the assumed process noise
      (Lambda_0 of the adaptive filters' inverse-Wishart prior on Q), R the observation noise
      (Lambda_0 of EKF-IW's prior on R).
    - i: variational inner iterations (integer part used, at least 1).
    - nu0: inverse-Wishart degrees of freedom of EKF-IW (on R) and EKF-B-adp (on Q);
      nuQ0 / nuR0: those of EKF-IW-adp.
    - alpha0, beta0: Beta prior of the inlier probability (z = 1 nominal); threshold: E[z] at or
      below it marks an outlier (not given in the thesis).
    - imq_c: WoLF's IMQ soft threshold, in sigmas of the whitened residual.
    - gate, max_run, lam, stale_gap_s, margin: our filter (`filters.ours`).
    """

    model: Literal["kinematic", "rc_kinematic", "linear"] = "kinematic"
    Q: tuple[float, ...] = (1e-6, 1e-6, 1e-6)
    R: tuple[float, ...] = (1e-3, 1e-3, 1e-3)
    q_dt_ref_s: Optional[float] = field_range(0.0, None, lo_open=True, default=0.1)
    wheelbase_m: float = field_range(0.0, None, lo_open=True, default=0.33)
    k_v: float = 0.0
    v0: float = 0.0
    k_delta: float = 0.0
    delta0: float = 0.0
    throttle_trim: Optional[float] = None
    throttle_lin_lo: Optional[float] = None
    """rc_kinematic: below `throttle_lin_lo` (the low end of the eq. 3.6 fit) the speed map
    ramps linearly to 0 at `throttle_trim` (mirrored in reverse), so a rover at neutral is
    predicted to stand still; None keeps eq. 3.6 everywhere (its extrapolation gives 0.28 m/s
    at neutral on the DCSC rover)."""
    F: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    i: float = field_range(1.0, 100.0, default=1.0)
    nu0: float = field_range(0.0, None, lo_open=True, default=10.0)
    nuQ0: float = field_range(0.0, None, lo_open=True, default=10.0)
    nuR0: float = field_range(0.0, None, lo_open=True, default=10.0)
    alpha0: float = field_range(0.0, None, default=9.0)
    beta0: float = field_range(0.0, None, default=1.0)
    threshold: float = field_range(-1.0, 1.0, default=0.5)
    gauss_norm: bool = True
    """EKF-B family: keep -0.5 ln|2 pi R| in ln q(z=1) (see `filters.algorithms`, (a))."""
    imq_c: float = field_range(0.0, None, lo_open=True, default=3.0)
    gate: float = field_range(0.0, None, lo_open=True, default=16.27)
    max_run: int = field_range(0, 1000, default=2)
    lam: float = field_range(0.0, 1.0, hi_open=True, default=0.95)
    stale_gap_s: float = field_range(0.0, None, lo_open=True, default=0.5)
    margin: float = field_range(0.0, None, default=0.5)
    """Our filter: dead zone of the Q adaptation (fraction of the predicted innovation variance
    the measured one must exceed before Q grows)."""

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(f"key 'model': must be one of {list(MODELS)}, got {self.model!r}")
        q = M.matrix3(self.Q, "Q")
        r = M.matrix3(self.R, "R")
        f = M.matrix3(self.F, "F")
        for name, m in (("Q", q), ("R", r)):
            if not np.allclose(m, m.T, rtol=0, atol=1e-15 + 1e-12 * np.abs(m).max()):
                raise ConfigError(f"key '{name}': must be symmetric")
            if np.linalg.eigvalsh(0.5 * (m + m.T)).min() <= 0:
                raise ConfigError(f"key '{name}': must be positive definite")
        if self.model == "rc_kinematic" and (self.k_v == 0.0 or self.k_delta == 0.0):
            raise ConfigError("model 'rc_kinematic' needs the RC maps k_v, v0, k_delta, delta0 "
                              "(filters.registry.default_params fills them from the vehicle)")
        object.__setattr__(self, "Q", tuple(float(v) for v in q.ravel()))
        object.__setattr__(self, "R", tuple(float(v) for v in r.ravel()))
        object.__setattr__(self, "F", tuple(float(v) for v in f.ravel()))
        # Cached constants for the step functions (not dataclass fields).
        q6 = tuple(float(v) for v in M.sym_from_matrix(q))
        r6 = tuple(float(v) for v in M.sym_from_matrix(r))
        object.__setattr__(self, "_q6", q6)
        object.__setattr__(self, "_r6", r6)
        object.__setattr__(self, "_r_diag", bool(r6[1] == 0.0 and r6[2] == 0.0 and r6[4] == 0.0))
        object.__setattr__(self, "_rinv6", tuple(float(v) for v in M.sym_inv(r6)[0]))
        object.__setattr__(self, "_log_norm_r", (-0.5 * float(np.log(np.linalg.det(2 * np.pi * r)))
                                                  if self.gauss_norm else 0.0))
        object.__setattr__(self, "_qnorm", float(np.linalg.eigvalsh(q).max()))
        object.__setattr__(self, "_n_iter", max(1, int(math.floor(self.i))))
        object.__setattr__(self, "_alpha0", max(self.alpha0, PARAM_FLOOR))
        object.__setattr__(self, "_beta0", max(self.beta0, PARAM_FLOOR))

    @property
    def n_iter(self) -> int:
        """Inner iterations actually run: the integer part of `i`, at least 1."""
        return self._n_iter  # type: ignore[attr-defined]

    def replace(self, **kw) -> "FilterParams":
        return dataclasses.replace(self, **kw)

    def q_matrix(self) -> np.ndarray:
        return np.asarray(self.Q).reshape(3, 3)

    def r_matrix(self) -> np.ndarray:
        return np.asarray(self.R).reshape(3, 3)


def _as_list(v: Any) -> Any:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return [float(v)]
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.ravel()]
    if isinstance(v, (list, tuple)) and v and isinstance(v[0], (list, tuple)):
        return [float(x) for row in v for x in row]
    return v


def params_from_dict(data: Mapping[str, Any] | None, base: FilterParams | None = None) -> FilterParams:
    """FilterParams from a small mapping (YAML configs of the GCS); unknown keys are errors.

    `Q`, `R`, `F` may be a number (times I), a list of 3 (diagonal), 9 or a 3x3 nested list.
    Keys not given keep the values of `base` (default: the dataclass defaults).
    """
    data = dict(data or {})
    for k in ("Q", "R", "F"):
        if k in data:
            data[k] = _as_list(data[k])
    if base is not None:
        merged = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
        merged.update(data)
        data = merged
        for k in ("Q", "R", "F"):
            data[k] = list(data[k])
    return from_mapping(FilterParams, data)
