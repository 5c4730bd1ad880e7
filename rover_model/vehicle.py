"""Vehicle parameters (contracts section 2, thesis Table 4.1) and profile loading.

The one place the model's numbers live: `config/vehicles/<name>.yaml` is loaded into the frozen
`VehicleParams`. Change a parameter there (or pass another profile with `--vehicle`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from rover_common.config import ConfigError, field_range, load_dataclass, resolve_named

STATE_NAMES = ("x", "y", "yaw", "vx", "vy", "yaw_rate", "wheel_speed", "steer")
"""RC dynamic model state: m, m, rad (ENU, CCW from +x), m/s, m/s (body), rad/s, rad/s, rad (left +)."""
IX, IY, IPSI, IVX, IVY, IR, IW, ID = range(8)

SYSID_PARAMS = ("C_alpha", "C_sigma", "mu", "K_delta", "K_omega", "tau_delta", "tau_omega")
"""Thesis Table 4.1 parameters identified from pose data (m and geometry stay fixed)."""


_CMD_ABS = 1e5
"""Bound on command trims and limits (us for pwm, units for normalized): any real command."""


@dataclass(frozen=True)
class VehicleParams:
    """RC dynamic model parameters (thesis eq. 3.5, 3.8; Table 4.1).

    Units: kg, N/rad, N (per unit slip), kg/m, rad/us (or rad per normalized unit), rad/s/us,
    s, m. `I_z` None means the documented assumption `m*l_f*l_r` (the thesis does not give it).

    Every number has a physical range (checked at load, wherever a value enters: profile YAML,
    the SITL's `.parm` file and PARAM_SET): wide enough for any wheeled model from a toy car to a
    tonne-class rover, closed so that no value makes the integrator's substep count unbounded
    (a stiffness like C_sigma / (m v_slip_min) stays finite).
    """

    name: str = "dcsc_rover"
    input_units: Literal["pwm", "normalized"] = "pwm"
    m: float = field_range(0.01, 1000.0, default=3.70492)
    I_z: Optional[float] = field_range(1e-6, 1000.0, default=None)
    C_alpha: float = field_range(1e-4, 1e5, default=5.10405)
    C_sigma: float = field_range(1e-4, 1e5, default=2.3854)
    mu: float = field_range(0.0, 1e4, default=9.96977)
    K_delta: float = field_range(0.0, 10.0, default=0.000812959)
    K_omega: float = field_range(0.0, 1e4, default=0.164756)
    tau_delta: float = field_range(1e-6, 100.0, default=0.00128383)
    tau_omega: float = field_range(1e-6, 100.0, default=0.928954)
    l_f: float = field_range(1e-3, 10.0, default=0.2214)
    l_r: float = field_range(1e-3, 10.0, default=0.11)
    r_wheel: float = field_range(1e-3, 2.0, default=0.056)
    steer_trim: float = field_range(-_CMD_ABS, _CMD_ABS, default=1500.0)
    throttle_trim: float = field_range(-_CMD_ABS, _CMD_ABS, default=1500.0)
    steer_sign: float = field_range(-1.0, 1.0, default=-1.0)
    steer_min: float = field_range(-_CMD_ABS, _CMD_ABS, default=1100.0)
    steer_max: float = field_range(-_CMD_ABS, _CMD_ABS, default=1900.0)
    throttle_min: float = field_range(-_CMD_ABS, _CMD_ABS, default=1100.0)
    throttle_max: float = field_range(-_CMD_ABS, _CMD_ABS, default=1900.0)
    v_slip_min: float = field_range(1e-3, 10.0, default=0.05)
    """Floor of the slip-ratio denominator (m/s): regularises eq. 2.3 at standstill."""
    v_kin_lo: float = field_range(0.0, 10.0, default=0.02)
    """Below this |vx| (m/s) the lateral/yaw dynamics are the kinematic model's."""
    v_kin_hi: float = field_range(1e-3, 10.0, default=0.05)
    """Above this |vx| (m/s) they are fully dynamic (eq. 3.8); blended in between. Narrow: the
    contract fixes the model only above it (with 0.08 a strongly saturated tyre's slide at
    walking pace was 11 cm RMS off an independent simulator after 2 s; with 0.05, 2.5 mm)."""

    def __post_init__(self) -> None:
        if self.steer_sign not in (-1.0, 1.0):
            raise ConfigError(f"key 'steer_sign': must be -1 or 1, got {self.steer_sign}")
        if self.v_kin_hi <= self.v_kin_lo:
            raise ConfigError("key 'v_kin_hi': must be > v_kin_lo")
        if not self.steer_min < self.steer_trim < self.steer_max:
            raise ConfigError("key 'steer_trim': must lie strictly between steer_min and steer_max")
        if not self.throttle_min < self.throttle_trim < self.throttle_max:
            raise ConfigError("key 'throttle_trim': must lie strictly between throttle_min and throttle_max")

    @property
    def inertia(self) -> float:
        """Yaw inertia I_z (kg m^2), defaulting to m*l_f*l_r."""
        return self.I_z if self.I_z is not None else self.m * self.l_f * self.l_r

    @property
    def wheelbase(self) -> float:
        return self.l_f + self.l_r

    def replace(self, **kw) -> "VehicleParams":
        return dataclasses.replace(self, **kw)

    def sysid_vector(self) -> tuple[float, ...]:
        return tuple(getattr(self, k) for k in SYSID_PARAMS)


def load_vehicle(name_or_path: str | Path = "dcsc_rover") -> VehicleParams:
    """Load a profile by name (`dcsc_rover`, `dart_jetracer`) or path; errors name file and key."""
    path = resolve_named("vehicles", name_or_path)
    return load_dataclass(VehicleParams, path, section="vehicle")


def yaml_scalar(v) -> str:
    """A YAML scalar the config loader reads back to the same value: floats exactly (repr),
    with the mantissa dot YAML 1.1 needs to read an exponent form as a number (1.0e-05)."""
    import json
    import math

    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        x = float(v)
        if not math.isfinite(x):
            return ".nan" if math.isnan(x) else (".inf" if x > 0 else "-.inf")
        t = repr(x)
        if "e" in t and "." not in t.split("e")[0]:
            m, e = t.split("e")
            t = f"{m}.0e{e}"
        return t
    return json.dumps(str(v))   # a JSON string is a YAML double-quoted scalar


def dump_vehicle(params: VehicleParams, header: str = "") -> str:
    """The profile YAML of `params` (every field, under `vehicle:`), the schema `load_vehicle`
    loads; `header` becomes leading comment lines."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    lines.append("vehicle:")
    for f in dataclasses.fields(params):
        if f.init:
            lines.append(f"  {f.name}: {yaml_scalar(getattr(params, f.name))}")
    return "\n".join(lines) + "\n"
