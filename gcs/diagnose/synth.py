"""Withheld-effect logs: our RC model with known effects, random manoeuvres, mocap disturbances.

The self-check of the diagnosis (`rover-gcs bench diagnose`) generates logs here, hides which
effect was on, and scores what the diagnosis selects. Pure (explicit `numpy.random.Generator`).

Truth integrated at 200 Hz (`generate(physics_hz=...)`). Manoeuvre (open loop, commands at 10 Hz): steering segments of 0.5-3 s (holds at a random level
up to full lock, straight runs, sine sweeps of 0.2-1 Hz), throttle levels 1530-1800 us held
2-8 s with occasional stops at neutral. Vehicle: the profile with each of the seven nominal
parameters scaled by up to +-`nominal_spread` (default 10 %). Observations, chosen to resemble
a lab mocap stream: Gaussian noise with variance drawn in [1e-6, 1e-5] (m^2 and rad^2), 0.5 %
outliers with variance 1e-2, packet loss starting with 1 % per 10 Hz sample for 0.3 s (the
stale frame delivered at reconnection, contracts section 4), 50 Hz rows.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mocap_bridge.disturbances import DisturbanceConfig, disturb_batch
from rover_model.dynamics import observe_pose, pose_stream, simulate_grid
from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import SYSID_PARAMS, VehicleParams

EFFECT_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "latency": {"delay_s": (0.05, 0.2)},
    "steering_rate_limit": {"rate_rad_s": (0.5, 1.5)},
    "steering_nonlinearity": {"delta_max_rad": (0.14, 0.28)},
    "steering_offset": {"offset_rad": (0.02, 0.06)},           # random sign
    "throttle_deadband": {"deadband_us": (25.0, 70.0)},
    "battery_sag": {"rate_per_s": (0.0015, 0.004)},
    "tire_saturation": {"force_max_n": (0.15, 0.35)},
    "marker_offset": {"forward_m": (0.06, 0.15), "left_m": (-0.04, 0.04)},  # forward: random sign
}
"""Realistic magnitudes for the small rover (PWM profile; see the module docstring)."""


@dataclass(frozen=True)
class SynthLog:
    t: np.ndarray        # (M,) delivery stamps (s)
    pose: np.ndarray     # (M, 3) observed marker pose
    u: np.ndarray        # (M, 2) commands in effect at each stamp
    effects: Effects
    params: VehicleParams
    truth: np.ndarray    # (M, 3) noise-free observed pose at the stamps


def random_effects(names, rng: np.random.Generator, scale_pwm: float = 1.0) -> Effects:
    """Effects with the named ones on at a random magnitude of `EFFECT_RANGES`."""
    kw = {}
    for name in names:
        for p, (lo, hi) in EFFECT_RANGES[name].items():
            v = float(rng.uniform(lo, hi))
            if (name, p) in (("steering_offset", "offset_rad"), ("marker_offset", "forward_m")):
                v *= rng.choice([-1.0, 1.0])
            if p == "deadband_us":
                v *= scale_pwm
            kw[p] = v
    return NO_EFFECTS.replace(**kw)


def random_commands(duration_s: float, rng: np.random.Generator, params: VehicleParams,
                    rate_hz: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Command times (K,) and commands (K, 2) of a random open-loop manoeuvre."""
    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    span_s = min(params.steer_max - params.steer_trim, params.steer_trim - params.steer_min)
    span_t = params.throttle_max - params.throttle_trim
    steer = np.zeros(n)
    i = 0
    while i < n:
        length = int(rng.uniform(0.5, 3.0) * rate_hz)
        kind = rng.choice(["hold", "hold", "straight", "sine"])
        seg = np.arange(min(length, n - i))
        if kind == "hold":
            steer[i:i + seg.size] = rng.uniform(-1, 1) * span_s
        elif kind == "sine":
            f = rng.uniform(0.2, 1.0)
            steer[i:i + seg.size] = rng.uniform(0.3, 1.0) * span_s * np.sin(2 * np.pi * f * seg / rate_hz
                                                                         + rng.uniform(0, 2 * np.pi))
        i += seg.size
    thr = np.zeros(n)
    i = int(1.0 * rate_hz)  # start at rest
    while i < n:
        length = int(rng.uniform(2.0, 8.0) * rate_hz)
        level = 0.0 if rng.random() < 0.12 else rng.uniform(0.075, 0.75) * span_t
        thr[i:i + length] = level
        i += length
    u = np.stack([params.steer_trim + steer, params.throttle_trim + thr], axis=1)
    return t, u


def perturb_params(params: VehicleParams, rng: np.random.Generator, spread: float) -> VehicleParams:
    if spread <= 0:
        return params
    return params.replace(**{k: getattr(params, k) * float(rng.uniform(1 - spread, 1 + spread))
                             for k in SYSID_PARAMS})


def generate(params: VehicleParams, effects: Effects, duration_s: float, rng: np.random.Generator,
             log_rate_hz: float = 50.0, disturbance: DisturbanceConfig | None = None,
             nominal_spread: float = 0.1, physics_hz: float = 200.0) -> SynthLog:
    """One withheld-effect log (see the module docstring for the manoeuvre and disturbances).

    The truth is integrated at `physics_hz` (a multiple of the log rate; 200 Hz like the SITL),
    not on the diagnosis's own 50 ms grid, so the self-check does not reward matching our
    integrator's step-by-step numbers."""
    true_params = perturb_params(params, rng, nominal_spread)
    tc, uc = random_commands(duration_s, rng, true_params)
    dt = 1.0 / log_rate_hz
    n = int(round(duration_s * log_rate_hz))
    t = np.arange(n + 1) * dt
    sub = max(1, int(round(physics_hz / log_rate_hz)))
    tf = np.arange(n * sub) * (dt / sub)
    ci = np.clip(np.searchsorted(tc, tf + 1e-9, side="right") - 1, 0, len(tc) - 1)
    states = simulate_grid(np.zeros(8), uc[ci], dt / sub, true_params, effects, 0.0)[::sub]
    truth = pose_stream(t, observe_pose(states, effects), effects)
    if disturbance is None:
        disturbance = default_disturbance(rng)
    obs = disturb_batch(truth[None], t, disturbance, rng)
    ok = ~obs.lost[0]
    u_rows = uc[np.clip(np.searchsorted(tc, t + 1e-9, side="right") - 1, 0, len(tc) - 1)]
    return SynthLog(t[ok], obs.y[0][ok], u_rows[ok], effects, true_params, truth[ok])


def default_disturbance(rng: np.random.Generator) -> DisturbanceConfig:
    var_xy = float(rng.uniform(1e-6, 1e-5))
    var_yaw = float(rng.uniform(1e-6, 1e-5))
    return DisturbanceConfig(name="lab_mocap", noise_var=(var_xy, var_xy, var_yaw),
                             outlier_prob=0.005, outlier_var=(1e-2, 1e-2, 1e-2),
                             loss_prob=0.01, loss_prob_rate_hz=10.0, loss_duration_s=0.3)


def effect_classes(pairs: int, rng: np.random.Generator) -> list[tuple[str, ...]]:
    """The bench's classes: each single effect, `pairs` random pairs, and none."""
    names = list(EFFECT_RANGES)
    out = [(n,) for n in names] + [()]
    for _ in range(pairs):
        a, b = rng.choice(len(names), size=2, replace=False)
        out.append((names[a], names[b]))
    return out


__all__ = ["EFFECT_RANGES", "SynthLog", "generate", "random_effects", "random_commands",
           "effect_classes", "default_disturbance", "dataclasses"]
