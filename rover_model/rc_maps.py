"""Linear RC command maps of thesis eq. 3.6/3.7, fitted to the dynamic model's steady state.

As in thesis Fig. 3.4: the steady straight-line speed against the throttle command and the
steady effective (kinematic) steering angle ``atan(L * yaw_rate / vx)`` against the steering
command are computed from the RC dynamic model and fitted with straight lines. The RC
kinematic model (eq. 3.9) and the controllers' command mapping use these maps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import rc_dynamic_step
from .vehicle import IR, IVX, VehicleParams


@dataclass(frozen=True)
class RcMaps:
    """``v = k_v * throttle_u + v0`` (m/s) and ``delta = k_delta * steer_u + delta0`` (rad)."""

    k_v: float
    v0: float
    k_delta: float
    delta0: float
    wheelbase_m: float
    throttle_fit_range: tuple[float, float]
    steer_fit_range: tuple[float, float]

    def speed(self, throttle_u):
        return self.k_v * np.asarray(throttle_u) + self.v0

    def steer_angle(self, steer_u):
        return self.k_delta * np.asarray(steer_u) + self.delta0

    def throttle_for(self, v_mps):
        return (np.asarray(v_mps) - self.v0) / self.k_v

    def steer_for(self, delta_rad):
        return (np.asarray(delta_rad) - self.delta0) / self.k_delta


def steady_speed(throttle_u, params: VehicleParams) -> np.ndarray:
    """Straight-line steady speed (m/s): the balance C_sigma*sigma = mu*v^2 (eq. 3.11).

    With r*w >= v (driving) sigma = (r*w - v)/r*w, so mu*v^2 + (C_sigma/(r*w))*v - C_sigma = 0.
    """
    rw = params.r_wheel * params.K_omega * (np.asarray(throttle_u, float) - params.throttle_trim)
    rw = np.maximum(rw, 1e-9)
    a, b, c = params.mu, params.C_sigma / np.maximum(rw, params.v_slip_min), -params.C_sigma
    if params.mu == 0:
        return np.minimum(rw, -c / b)
    return (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def throttle_for_speed(v_mps, params: VehicleParams) -> np.ndarray:
    """Exact inverse of `steady_speed` (command units) for 0 <= v < sqrt(C_sigma/mu)."""
    v = np.asarray(v_mps, float)
    vmax = math.sqrt(params.C_sigma / params.mu) if params.mu > 0 else np.inf
    v = np.clip(v, 0.0, 0.999 * vmax)
    rw = params.C_sigma * v / np.maximum(params.C_sigma - params.mu * v * v, 1e-9)
    return params.throttle_trim + rw / (params.r_wheel * params.K_omega)


def steady_turn(steer_u, throttle_u, params: VehicleParams, settle_s: float = 25.0,
                dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Steady (vx, yaw_rate) of the dynamic model for held commands (batched simulation)."""
    su = np.atleast_1d(np.asarray(steer_u, float))
    tu = np.broadcast_to(np.asarray(throttle_u, float), su.shape)
    x = np.zeros(su.shape + (8,))
    u = np.stack([su, tu], axis=-1)
    for _ in range(int(settle_s / dt_s)):
        x = rc_dynamic_step(x, u, dt_s, params)
    return x[..., IVX], x[..., IR]


def fit_rc_maps(params: VehicleParams, throttle_range=None, steer_range=None,
                throttle_for_steer=None) -> RcMaps:
    """Fit eq. 3.6/3.7 to the dynamic model's steady state (thesis Fig. 3.4).

    Default ranges: throttle trim+50..trim+200 us (0.2-0.47 m/s on the DCSC rover), steering
    trim +-300 us at the throttle giving 0.4 m/s; scaled for normalized-command vehicles.
    """
    span_t = params.throttle_max - params.throttle_trim
    span_s = params.steer_max - params.steer_trim
    if throttle_range is None:
        throttle_range = (params.throttle_trim + 0.125 * span_t, params.throttle_trim + 0.5 * span_t)
    if steer_range is None:
        steer_range = (params.steer_trim - 0.75 * span_s, params.steer_trim + 0.75 * span_s)
    tu = np.linspace(*throttle_range, 16)
    v = steady_speed(tu, params)
    k_v, v0 = np.polyfit(tu, v, 1)
    if throttle_for_steer is None:
        throttle_for_steer = float(throttle_for_speed(min(0.4, 0.8 * float(v.max())), params))
    su = np.linspace(*steer_range, 13)
    vx, r = steady_turn(su, throttle_for_steer, params)
    delta_eff = np.arctan(params.wheelbase * r / np.maximum(vx, 1e-6))
    k_d, d0 = np.polyfit(su, delta_eff, 1)
    return RcMaps(float(k_v), float(v0), float(k_d), float(d0), params.wheelbase,
                  (float(throttle_range[0]), float(throttle_range[1])),
                  (float(steer_range[0]), float(steer_range[1])))
