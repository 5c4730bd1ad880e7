"""Vehicle connection profiles (config/profiles/*.yaml): how to reach a vehicle and what to
expect of its firmware. `rover-gcs run/check --profile NAME` applies the profile's `gcs:`
overrides (a partial `LiveConfig`) and its defaults (connection string, zenoh endpoint)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from rover_common.config import ConfigError, field_range, from_mapping, load_yaml, resolve_named


@dataclass(frozen=True)
class MocapAxes:
    """Documentation of the mocap frame as mapped by mocap-bridge (`mocap_bridge.frames`):
    which mocap axis becomes ENU x / y / z, e.g. OptiTrack Motive (Y up): x: x, y: -z, z: y."""

    x: str = "x"
    y: str = "y"
    z: str = "z"


@dataclass(frozen=True)
class Profile:
    name: str
    description: str = ""
    connection: str = ""
    zenoh_connect: tuple[str, ...] = ()
    firmware: Literal["sitl", "rover3", "rover4"] = "rover4"
    sysid_mygcs: int = field_range(1, 255, default=255)
    signing_key: str = ""
    """MAVLink2 signing key file (`rover_common.signing_key`; `~` expanded); "" = unsigned."""
    rover_name: str = "rover1"
    mocap_axes: MocapAxes = MocapAxes()
    gcs: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def gcs_overrides(self) -> dict:
        """The `gcs:` mapping as validated LiveConfig field values."""
        from .loop import LiveConfig

        if not self.gcs:
            return {}
        cfg = from_mapping(LiveConfig, self.gcs, prefix="profile.gcs.")
        return {k: getattr(cfg, k) for k in self.gcs}


def load_profile(name_or_path: str) -> Profile:
    p = resolve_named("profiles", name_or_path)
    data = load_yaml(p)
    if not isinstance(data, dict) or "profile" not in data:
        raise ConfigError(f"{p}: missing top-level key 'profile'")
    try:
        return from_mapping(Profile, data["profile"])
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None
