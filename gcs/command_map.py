"""Controller command ``(delta_rad, v_mps)`` -> RC PWM ``(steer_pwm, throttle_pwm)`` (thesis 3.1.1).

Steering: the inverse of eq. 3.7 fitted to the dynamic model's steady state
(`rover_model.rc_maps.fit_rc_maps`, thesis Fig. 3.4). Throttle: constant, as in the thesis, from
the exact steady-state inverse `throttle_for_speed` (default) or the linear eq. 3.6 inverse;
optionally a PI speed loop on the speed seen in successive pose estimates (`speed_loop_step`).
Both PWMs are clamped to the profile's [min, max] (1100-1900 us on the DCSC rover).

Pure; `make_command_map` fits the maps once (~0.1 s). Per frame (B = 1)::

    cmap = make_command_map(load_vehicle())                 # once
    steer_pwm, throttle_pwm = to_pwm(cmap, delta, v)       # each frame, a few us
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from rover_common.config import field_range
from rover_model.rc_maps import RcMaps, fit_rc_maps, throttle_for_speed
from rover_model.vehicle import VehicleParams

V_REF_MPS = 0.4
"""Reference speed of the tracking runs (contracts section 2)."""


@dataclass(frozen=True)
class CommandMap:
    """Fitted maps and clamps. throttle_mode: `exact` (steady-state inverse of the dynamic
    model) or `linear` (eq. 3.6 inverse)."""

    maps: RcMaps
    vehicle: VehicleParams
    throttle_mode: Literal["exact", "linear"] = "exact"

    @property
    def steer_limits(self) -> tuple[float, float]:
        return (self.vehicle.steer_min, self.vehicle.steer_max)

    @property
    def throttle_limits(self) -> tuple[float, float]:
        return (self.vehicle.throttle_min, self.vehicle.throttle_max)


def make_command_map(vehicle: VehicleParams, throttle_mode: str = "exact",
                     maps: Optional[RcMaps] = None) -> CommandMap:
    """Fit eq. 3.6/3.7 to `vehicle`'s steady state (or use the given `maps`)."""
    if throttle_mode not in ("exact", "linear"):
        from rover_common.config import ConfigError

        raise ConfigError(f"key 'throttle_mode': must be exact or linear, got {throttle_mode!r}")
    return CommandMap(maps if maps is not None else fit_rc_maps(vehicle), vehicle, throttle_mode)


def steer_pwm_for(cmap: CommandMap, delta_rad) -> np.ndarray:
    """Inverse eq. 3.7, clamped to the profile's steering PWM range."""
    u = cmap.maps.steer_for(np.asarray(delta_rad, dtype=float))
    lo, hi = cmap.steer_limits
    return np.clip(np.nan_to_num(u, nan=cmap.vehicle.steer_trim), lo, hi)


def throttle_pwm_for(cmap: CommandMap, v_mps) -> np.ndarray:
    """Constant-speed throttle: steady-state inverse (exact or eq. 3.6), clamped. v <= 0 gives
    the trim (neutral)."""
    v = np.asarray(v_mps, dtype=float)
    if cmap.throttle_mode == "exact":
        u = throttle_for_speed(np.maximum(v, 0.0), cmap.vehicle)
    else:
        u = cmap.maps.throttle_for(v)
    u = np.where(v > 0, u, cmap.vehicle.throttle_trim)
    lo, hi = cmap.throttle_limits
    return np.clip(np.nan_to_num(u, nan=cmap.vehicle.throttle_trim), lo, hi)


def to_pwm(cmap: CommandMap, delta_rad, v_mps) -> tuple[np.ndarray, np.ndarray]:
    """``(steer_pwm, throttle_pwm)`` (us) for a controller command (arrays (B,) or scalars)."""
    return steer_pwm_for(cmap, delta_rad), throttle_pwm_for(cmap, v_mps)


def from_pwm(cmap: CommandMap, steer_pwm, throttle_pwm) -> tuple[np.ndarray, np.ndarray]:
    """Forward maps eq. 3.7/3.6: PWM -> (effective steering angle rad, steady speed m/s)."""
    from rover_model.rc_maps import steady_speed

    if cmap.throttle_mode == "exact":
        v = steady_speed(throttle_pwm, cmap.vehicle)
    else:
        v = cmap.maps.speed(throttle_pwm)
    return cmap.maps.steer_angle(steer_pwm), v


# --- optional speed loop ------------------------------------------------------------------------

@dataclass(frozen=True)
class SpeedLoopParams:
    """PI speed loop around the constant-throttle feed-forward. kp (us per m/s), ki (us per m),
    speed_alpha: low-pass on the finite-difference speed, max_speed_mps: larger differences
    (an outlier jump) are ignored."""

    kp: float = field_range(0.0, None, default=150.0)
    ki: float = field_range(0.0, None, default=60.0)
    speed_alpha: float = field_range(0.0, 1.0, hi_open=True, default=0.6)
    max_speed_mps: float = field_range(0.0, None, lo_open=True, default=1.5)
    i_max_us: float = field_range(0.0, None, default=80.0)


@dataclass(frozen=True)
class SpeedLoopState:
    prev_xy: Optional[np.ndarray] = None
    speed_mps: Optional[np.ndarray] = None
    integral: Optional[np.ndarray] = None


def speed_loop_step(state: SpeedLoopState, estimate, v_ref_mps, dt_s: float, cmap: CommandMap,
                    params: SpeedLoopParams = SpeedLoopParams()):
    """Throttle PWM (B,) from the feed-forward plus PI on the speed of successive estimates
    (B, 3); returns (throttle_pwm, new_state)."""
    est = np.atleast_2d(np.asarray(estimate, dtype=float))
    b = est.shape[0]
    v_ref = np.broadcast_to(np.asarray(v_ref_mps, float), (b,))
    ff = throttle_pwm_for(cmap, v_ref)
    if state.prev_xy is None:
        return ff, SpeedLoopState(est[:, :2].copy(), np.array(v_ref, float), np.zeros(b))
    d = np.hypot(*(est[:, :2] - state.prev_xy).T) / dt_s
    ok = np.isfinite(d) & (d <= params.max_speed_mps)
    a = params.speed_alpha
    spd = np.where(ok, a * state.speed_mps + (1 - a) * np.where(ok, d, 0.0), state.speed_mps)
    err = v_ref - spd
    integ = np.clip(state.integral + params.ki * err * dt_s, -params.i_max_us, params.i_max_us)
    u = ff + params.kp * err + integ
    lo, hi = cmap.throttle_limits
    u = np.clip(u, lo, hi)
    u = np.where(v_ref > 0, u, cmap.vehicle.throttle_trim)
    prev = np.where(np.all(np.isfinite(est[:, :2]), axis=1)[:, None], est[:, :2], state.prev_xy)
    return u, SpeedLoopState(prev, spd, integ)
