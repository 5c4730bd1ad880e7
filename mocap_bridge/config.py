"""`mocap-bridge` configuration: one YAML schema (`bridge:` section), validated at load.

A `--config FILE` is either a bridge file (top-level `bridge:`, see config/bridge/*.yaml) or a
disturbance file (top-level `disturbance:`, the schema of config/disturbances/*.yaml). Command-line
flags override the file.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

from mocap_bridge.disturbances import DisturbanceConfig, load_disturbance
from mocap_bridge.frames import AxisMap
from rover_common.config import ConfigError, field_range, from_mapping, load_yaml


@dataclass(frozen=True)
class RoverEntry:
    """One rover of the process; its NatNet rigid body (natnet source only) by streaming id
    `rigid_body_id` or by Motive asset name `rigid_body_name` (resolved from the model
    description; a name survives Motive renumbering its assets)."""

    name: str
    rigid_body_id: Optional[int] = None
    rigid_body_name: Optional[str] = None

    def __post_init__(self):
        if not self.name or "/" in self.name or any(c in self.name for c in "*$?#"):
            raise ValueError(f"rover name {self.name!r}: must be non-empty, without / * $ ? #")


@dataclass(frozen=True)
class NatNetConfig:
    """OptiTrack NatNet client. `server` is Motive's command address HOST:PORT (default 1510).

    Unicast (default): the bridge sends NAT_CONNECT from one UDP socket and Motive streams the
    frames back to it; keep-alives every `keepalive_s`. Multicast: frames are read from
    `multicast_group:data_port` on interface `local_ip`.
    """

    server: str = "127.0.0.1:1510"
    local_ip: str = "127.0.0.1"
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    data_port: int = field_range(1, 65535, default=1511)
    keepalive_s: float = field_range(0.0, None, lo_open=True, default=1.0)
    reconnect_s: float = field_range(0.0, None, lo_open=True, default=2.0)
    """Resend NAT_CONNECT this often while no server info / no frames arrive (s)."""
    axes: AxisMap = AxisMap()


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the process needs besides the Zenoh endpoints."""

    source: Literal["sitl", "replay", "natnet"] = "sitl"
    rovers: tuple[RoverEntry, ...] = ()
    disturbance: Any = "clean"
    """A preset name, a path to a disturbance YAML, or an inline mapping (contracts section 4)."""
    metadata: Literal["receive_only", "full"] = "receive_only"
    seed: int = 0
    stats_interval_s: float = field_range(0.0, None, default=5.0)
    debug_fields: bool = False
    replay_speed: float = field_range(0.0, None, default=1.0)
    """Replay at K x the recorded speed; 0 = as fast as possible."""
    replay_log: Optional[str] = None
    natnet: NatNetConfig = NatNetConfig()


def resolve_disturbance(spec: Any, base_dir: Optional[Path] = None) -> DisturbanceConfig:
    """A preset name, a YAML path (relative to `base_dir` if given) or an inline mapping."""
    if isinstance(spec, DisturbanceConfig):
        return spec
    if isinstance(spec, dict):
        return from_mapping(DisturbanceConfig, spec, prefix="disturbance.")
    if isinstance(spec, str):
        p = Path(spec)
        if base_dir is not None and not p.is_absolute() and (base_dir / p).exists():
            p = base_dir / p
            return load_disturbance(p)
        return load_disturbance(spec)
    raise ConfigError(f"key 'disturbance': expected a preset name, a path or a mapping, got {spec!r}")


def load_config_file(path: str | Path) -> tuple[Optional[BridgeConfig], Optional[DisturbanceConfig]]:
    """Read `--config FILE`: (bridge config or None, disturbance config or None)."""
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict) or not ({"bridge", "disturbance"} & set(data)):
        raise ConfigError(f"{path}: expected a top-level 'bridge:' or 'disturbance:' section")
    unknown = set(data) - {"bridge", "disturbance"}
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key '{sorted(unknown)[0]}' "
                          "(allowed: bridge, disturbance)")
    bridge = dist = None
    try:
        if "bridge" in data:
            bridge = from_mapping(BridgeConfig, data["bridge"], prefix="bridge.")
            if "disturbance" not in data:
                dist = resolve_disturbance(bridge.disturbance, path.parent)
        if "disturbance" in data:
            dist = from_mapping(DisturbanceConfig, data["disturbance"], prefix="disturbance.")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return bridge, dist


def replace(cfg, **kw):
    return dataclasses.replace(cfg, **kw)
