"""Unmodelled effects, the sim-to-real catalogue of contracts section 3.

Each effect is a structural addition to the RC dynamic model that re-fitting the nominal
parameters cannot absorb. All are off when their parameter is 0 (the default). The same
`Effects` value is used by the SITL (`--effects FILE`), `rover-gcs simulate`, the datasets and the
diagnosis, so a live run can play "the real rover".
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from rover_common.config import ConfigError, field_range, from_mapping, load_yaml

EFFECT_PARAMS: dict[str, tuple[str, ...]] = {
    "latency": ("delay_s",),
    "steering_rate_limit": ("rate_rad_s",),
    "steering_nonlinearity": ("delta_max_rad",),
    "steering_offset": ("offset_rad",),
    "throttle_deadband": ("deadband_us",),
    "battery_sag": ("rate_per_s",),
    "tire_saturation": ("force_max_n",),
    "marker_offset": ("forward_m", "left_m"),
    "steering_asymmetric": ("delta_left_max_rad", "delta_right_max_rad", "trim_offset_rad"),
    "tire_pacejka": ("mu_front", "mu_rear", "shape_c", "curvature_e", "shape_c_rear"),
    "drivetrain": ("lag_s", "v_free_mps"),
    "pose_time_offset": ("pose_lag_s",),
    "rolling_friction": ("force_n",),
    "motor_force": ("gain_n_per_unit",),
    "steering_drag": ("force_n_per_rad",),
    "viscous_friction": ("coeff_n_s_per_m",),
    "tire_balance": ("rear_bias",),
}
"""Effect name -> its parameter names (contracts section 3)."""


@dataclass(frozen=True)
class Effects:
    """Parameters of every effect; 0 switches an effect off.

    delay_s: commands act this late (s). rate_rad_s: steering slew limit (rad/s).
    delta_max_rad: steering target saturates as delta_max*tanh(d/delta_max) (rad).
    offset_rad: added to the steering target (rad). deadband_us: throttle dead band around trim
    (us, or normalized units). rate_per_s: K_omega decays as max(1 - rate*t, 0) (1/s).
    force_max_n: lateral tyre forces saturate as F_max*tanh(F/F_max) (N).
    forward_m, left_m: the reported pose is that of this body-fixed point (m from the CoG).
    delta_left_max_rad, delta_right_max_rad, trim_offset_rad: the linear steering target plus
    the trim offset saturates as L*tanh(d/L) with L the left (d > 0) or right (d < 0) limit
    (rad; a limit of 0 leaves that side linear).
    mu_front, mu_rear, shape_c, curvature_e, shape_c_rear: Pacejka magic-formula lateral force
    on each axle whose peak friction coefficient is set (-), with shape factor C (`shape_c`;
    the rear axle's `shape_c_rear` where set, 0 = the same) and curvature factor E (-); the
    slope at zero slip stays C_alpha.
    lag_s: first-order lag of the throttle command (s). v_free_mps: the driving force falls
    linearly to 0 at this ground speed (m/s).
    pose_lag_s: the pose stamped t is the vehicle's at t - pose_lag_s (s; < 0: stamped early).
    force_n: a Coulomb-like rolling resistance force_n*tanh(vx/RESIST_SIGN_MPS) against the
    motion (N; `dynamics_ref.RESIST_SIGN_MPS`).
    gain_n_per_unit: the drive force is this gain times the wheel-speed actuator's state over
    K_omega (the lagged throttle command above trim and dead band), without wheel slip (N per
    throttle unit: per us, or per normalized unit).
    force_n_per_rad: a longitudinal drag force_n_per_rad*|delta|*tanh(vx/RESIST_SIGN_MPS) of the
    steered wheels against the motion, delta the steering angle (N/rad).
    coeff_n_s_per_m: a viscous longitudinal friction coeff*vx against the motion (N s/m).
    rear_bias: the axles' cornering stiffnesses are C_alpha*(1 - rear_bias) front and
    C_alpha*(1 + rear_bias) rear (-; > 0 understeers more).
    """

    delay_s: float = field_range(0.0, 2.0, default=0.0)
    rate_rad_s: float = field_range(0.0, 1e4, default=0.0)
    delta_max_rad: float = field_range(0.0, 1.5, default=0.0)
    offset_rad: float = field_range(-0.5, 0.5, default=0.0)
    deadband_us: float = field_range(0.0, 1000.0, default=0.0)
    rate_per_s: float = field_range(0.0, 1.0, default=0.0)
    force_max_n: float = field_range(0.0, 1e5, default=0.0)
    forward_m: float = field_range(-1.0, 1.0, default=0.0)
    left_m: float = field_range(-1.0, 1.0, default=0.0)
    delta_left_max_rad: float = field_range(0.0, 1.5, default=0.0)
    delta_right_max_rad: float = field_range(0.0, 1.5, default=0.0)
    trim_offset_rad: float = field_range(-0.5, 0.5, default=0.0)
    mu_front: float = field_range(0.0, 5.0, default=0.0)
    mu_rear: float = field_range(0.0, 5.0, default=0.0)
    shape_c: float = field_range(0.0, 2.0, default=0.0)
    curvature_e: float = field_range(-2.0, 1.0, default=0.0)
    shape_c_rear: float = field_range(0.0, 2.0, default=0.0)
    lag_s: float = field_range(0.0, 2.0, default=0.0)
    v_free_mps: float = field_range(0.0, 100.0, default=0.0)
    pose_lag_s: float = field_range(-1.0, 1.0, default=0.0)
    force_n: float = field_range(0.0, 1e4, default=0.0)
    gain_n_per_unit: float = field_range(0.0, 1e5, default=0.0)
    force_n_per_rad: float = field_range(0.0, 1e4, default=0.0)
    coeff_n_s_per_m: float = field_range(0.0, 1e4, default=0.0)
    rear_bias: float = field_range(-0.9, 0.9, default=0.0)

    def __post_init__(self) -> None:
        # the magic formula needs its shape factor; shape factors alone would be silently off
        mu = (self.mu_front, self.mu_rear, self.shape_c, self.curvature_e, self.shape_c_rear)
        if all(isinstance(v, (int, float)) for v in mu):
            on = self.mu_front != 0 or self.mu_rear != 0
            if on and not self.shape_c > 0:
                raise ConfigError("key 'shape_c': must be > 0 when mu_front or mu_rear is set "
                                  "(tire_pacejka)")
            if not on and (self.shape_c != 0 or self.curvature_e != 0 or self.shape_c_rear != 0):
                raise ConfigError("key 'shape_c': tire_pacejka needs mu_front or mu_rear "
                                  "(the shape factors alone leave the tyres linear)")

    def active(self) -> tuple[str, ...]:
        """Names of the effects switched on."""
        return tuple(n for n, ps in EFFECT_PARAMS.items() if any(getattr(self, p) != 0 for p in ps))

    def replace(self, **kw) -> "Effects":
        return dataclasses.replace(self, **kw)

    def of(self, effect: str) -> dict[str, float]:
        return {p: getattr(self, p) for p in EFFECT_PARAMS[effect]}


NO_EFFECTS = Effects()


def effects_from_mapping(data) -> Effects:
    """Accept either the nested form ``{latency: {delay_s: 0.1}, ...}`` (optionally under a
    top-level ``effects:`` key) or the flat form ``{delay_s: 0.1}``."""
    if data is None:
        return NO_EFFECTS
    if not isinstance(data, dict):
        raise ConfigError("effects: expected a mapping")
    if set(data) == {"effects"}:
        data = data["effects"] or {}
    flat: dict = {}
    for k, v in data.items():
        if k in EFFECT_PARAMS:
            if not isinstance(v, dict):
                raise ConfigError(f"key '{k}': expected a mapping of {', '.join(EFFECT_PARAMS[k])}")
            for pk, pv in v.items():
                if pk not in EFFECT_PARAMS[k]:
                    raise ConfigError(f"unknown key '{k}.{pk}' (allowed: {', '.join(EFFECT_PARAMS[k])})")
                flat[pk] = pv
        else:
            flat[k] = v
    return from_mapping(Effects, flat)


def load_effects(path: str | Path | None) -> Effects:
    """Load an effects YAML file (see `config/effects/`); None means no effects."""
    if path is None:
        return NO_EFFECTS
    try:
        return effects_from_mapping(load_yaml(path))
    except ConfigError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def dump_effects(effects: Effects, header: str = "") -> str:
    """The effects YAML of `effects` that `load_effects` reads back (`rover-sitl --effects`,
    `rover-gcs simulate --effects`): the nested form, one line per effect switched on (all of
    its parameters); a field outside `EFFECT_PARAMS` that differs from its default is written
    flat. Every `Effects` field is covered; all off gives ``effects: {}``."""
    from .vehicle import yaml_scalar

    grouped = {p for ps in EFFECT_PARAMS.values() for p in ps}
    body = []
    for name, ps in EFFECT_PARAMS.items():
        if any(getattr(effects, p) != 0 for p in ps):
            body.append(f"  {name}: {{{', '.join(f'{p}: {yaml_scalar(getattr(effects, p))}' for p in ps)}}}")
    for f in dataclasses.fields(effects):
        if f.init and f.name not in grouped and getattr(effects, f.name) != f.default:
            body.append(f"  {f.name}: {yaml_scalar(getattr(effects, f.name))}")
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    lines += ["effects:"] + body if body else ["effects: {}"]
    return "\n".join(lines) + "\n"
