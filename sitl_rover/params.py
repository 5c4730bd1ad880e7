"""ArduPilot Rover parameter table (names, types, defaults) and its persistence file.

Names follow Rover 4.x (`SYSID_THISMAV`, `SYSID_MYGCS`, `SRn_*`), the firmware generation of the
real vehicles this project drives (reference section 0). The 4.7-dev names `MAV_SYSID` and
`MAV_GCS_SYSID` are listed too, linked to the same values (setting one sets both, and both are
echoed); the 4.7 stream-rate names `MAVm_*` are accepted by name for READ/SET. The vehicle model's parameters appear
as `SIM_*` (defaults from the `--vehicle` profile).

Persistence file: one ``NAME VALUE`` per line (the format of MAVProxy's `param save` and of
ArduPilot `.parm` files; ``NAME,VALUE`` is accepted too), ``#`` comments. Only values that differ
from the default are written. A bad line (not ``NAME VALUE``, not a finite number, out of the
parameter's range, refused by the caller's check) is a counted rejection naming file, line and
reason (`ParamStore.rejected_in_file`); that parameter keeps its default, the rest load. Only a
file that cannot be read at all raises `ParamFileError`.

Saving is asynchronous, as ArduPilot's (a PARAM_SET queues the write; its storage thread writes
later): `ParamSaver` writes from its own thread, coalescing any number of changes into one
atomic write, so a PARAM_SET flood costs the loop a flag per message and never an fsync.

SYSID_ENFORCE (Rover 4.x) and bit 0 of MAV_OPTIONS (4.7, GCS_SYSID_ENFORCE) are one setting:
setting either sets the other.
"""
from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from rover_common.atomic import write_atomic
from rover_model.vehicle import VehicleParams

# MAV_PARAM_TYPE values
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9
_INT_RANGE = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-2 ** 31, 2 ** 31 - 1)}


class ParamFileError(ValueError):
    """The parameter file cannot be read; the message names the file and line."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    ptype: int
    default: float
    readonly: bool = False


STREAM_GROUPS = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION", "EXTRA1", "EXTRA2",
                 "EXTRA3", "PARAMS", "ADSB")
_STREAM_DEFAULTS = {"RAW_SENS": 1, "EXT_STAT": 1, "RC_CHAN": 1, "RAW_CTRL": 1, "POSITION": 1,
                    "EXTRA1": 1, "EXTRA2": 1, "EXTRA3": 1, "PARAMS": 10, "ADSB": 0}

SIM_FIELDS = {  # SIM_ name -> VehicleParams field (0 for SIM_I_Z means m*l_f*l_r)
    "SIM_M": "m", "SIM_I_Z": "I_z", "SIM_C_ALPHA": "C_alpha", "SIM_C_SIGMA": "C_sigma",
    "SIM_MU": "mu", "SIM_K_DELTA": "K_delta", "SIM_K_OMEGA": "K_omega",
    "SIM_TAU_DELTA": "tau_delta", "SIM_TAU_OMEGA": "tau_omega", "SIM_L_F": "l_f",
    "SIM_L_R": "l_r", "SIM_R_WHEEL": "r_wheel", "SIM_STEER_TRIM": "steer_trim",
    "SIM_THR_TRIM": "throttle_trim", "SIM_STEER_SIGN": "steer_sign",
}

RANGES = {  # name -> (lo, hi): values outside are refused (ArduPilot's documented ranges)
    "SYSID_THISMAV": (1, 255), "SYSID_MYGCS": (1, 255), "MAV_SYSID": (1, 255),
    "MAV_GCS_SYSID": (1, 255), "SYSID_ENFORCE": (0, 1), "SCHED_LOOP_RATE": (50, 400),
    "FS_TIMEOUT": (0, 100), "FS_GCS_TIMEOUT": (0, 120), "MODE_CH": (0, 16),
    "RCMAP_ROLL": (1, 16), "RCMAP_THROTTLE": (1, 16), "RCMAP_PITCH": (1, 16), "RCMAP_YAW": (1, 16),
}
for _ch in range(1, 17):
    for _k in ("MIN", "TRIM", "MAX"):
        RANGES[f"RC{_ch}_{_k}"] = (800, 2200)
        RANGES[f"SERVO{_ch}_{_k}"] = (500, 2200)
    RANGES[f"RC{_ch}_DZ"] = (0, 200)

LINKED = {"MAV_SYSID": "SYSID_THISMAV", "MAV_GCS_SYSID": "SYSID_MYGCS"}
"""4.7-dev names listed too (one value, two names), for scripts written against either."""
LINK_OF = {**LINKED, **{v: k for k, v in LINKED.items()}}
ALIASES: dict[str, str] = {}
"""Accepted by name (READ/SET) but not listed: the 4.7-dev MAVm_* stream-rate names."""
for _n in range(7):
    for _g in STREAM_GROUPS:
        ALIASES[f"MAV{_n + 1}_{_g}"] = f"SR{_n}_{_g}"


def build_specs(vehicle: VehicleParams, rate_hz: float = 240.0,
                home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[ParamSpec]:
    """The full table, sorted by name (indices 0..N-1 are stable for a given vehicle)."""
    s: list[ParamSpec] = []
    add = lambda n, t, d, ro=False: s.append(ParamSpec(n, t, float(d), ro))  # noqa: E731
    add("FORMAT_VERSION", INT16, 16, True)
    add("SYSID_THISMAV", INT16, 1)
    add("SYSID_MYGCS", INT16, 255)
    add("SYSID_ENFORCE", INT8, 0)
    add("MAV_OPTIONS", INT16, 0)
    add("MAV_SYSID", INT16, 1)
    add("MAV_GCS_SYSID", INT16, 255)
    add("FRAME_CLASS", INT8, 1)
    add("INITIAL_MODE", INT8, 0)
    add("MODE_CH", INT8, 8)
    for i in range(1, 7):
        add(f"MODE{i}", INT8, 0)
    add("ARMING_CHECK", INT32, 1)
    add("ARMING_REQUIRE", INT8, 1)
    add("ARMING_RUDDER", INT8, 2)
    add("FS_ACTION", INT8, 2)
    add("FS_TIMEOUT", REAL32, 1.5)
    add("FS_THR_ENABLE", INT8, 1)
    add("FS_THR_VALUE", INT16, 910)
    add("FS_GCS_ENABLE", INT8, 0)
    add("FS_GCS_TIMEOUT", REAL32, 5.0)
    add("FS_OPTIONS", INT32, 0)
    add("FS_CRASH_CHECK", INT8, 0)
    add("RC_OVERRIDE_TIME", REAL32, 3.0)
    add("RC_OPTIONS", INT32, 32)
    add("RC_PROTOCOLS", INT32, 1)
    add("RCMAP_ROLL", INT8, 1)
    add("RCMAP_PITCH", INT8, 2)
    add("RCMAP_THROTTLE", INT8, 3)
    add("RCMAP_YAW", INT8, 4)
    for ch in range(1, 17):
        add(f"RC{ch}_MIN", INT16, 1100)
        add(f"RC{ch}_TRIM", INT16, 1500)
        add(f"RC{ch}_MAX", INT16, 1900)
        add(f"RC{ch}_REVERSED", INT8, 0)
        add(f"RC{ch}_DZ", INT16, 30 if ch in (1, 3, 4) else 0)
        add(f"RC{ch}_OPTION", INT16, 0)
    for ch in range(1, 17):
        add(f"SERVO{ch}_MIN", INT16, 1100)
        add(f"SERVO{ch}_TRIM", INT16, 1500)
        add(f"SERVO{ch}_MAX", INT16, 1900)
        add(f"SERVO{ch}_REVERSED", INT8, 0)
        add(f"SERVO{ch}_FUNCTION", INT16, {1: 26, 3: 70}.get(ch, 0))
    for n in range(7):
        for g in STREAM_GROUPS:
            add(f"SR{n}_{g}", INT16, _STREAM_DEFAULTS[g])
    add("SCHED_LOOP_RATE", INT16, 50)
    add("CRUISE_SPEED", REAL32, 2.0)
    add("CRUISE_THROTTLE", INT8, 50)
    add("WP_SPEED", REAL32, 2.0)
    add("WP_RADIUS", REAL32, 2.0)
    add("PILOT_STEER_TYPE", INT8, 0)
    add("MANUAL_STR_EXPO", REAL32, 0.0)
    add("MOT_SAFE_DISARM", INT8, 0)
    add("STICK_MIXING", INT8, 0)
    add("BATT_MONITOR", INT8, 4)
    add("LOG_BITMASK", INT32, 0)
    add("SIM_RATE_HZ", INT16, int(round(rate_hz)), True)
    add("SIM_OPOS_LAT", REAL32, home[0], True)
    add("SIM_OPOS_LNG", REAL32, home[1], True)
    add("SIM_OPOS_ALT", REAL32, home[2], True)
    for pname, field in SIM_FIELDS.items():
        v = getattr(vehicle, field)
        add(pname, REAL32, 0.0 if v is None else v)
    s.sort(key=lambda p: p.name)
    return s


def cast_value(ptype: int, value: float) -> float:
    """The value as the parameter type stores it (integers rounded and saturated)."""
    if ptype in _INT_RANGE:
        lo, hi = _INT_RANGE[ptype]
        return float(min(max(int(round(value)), lo), hi))
    # REAL32: keep float32 precision so that echoes compare equal on the GCS side
    import struct
    return struct.unpack("<f", struct.pack("<f", value))[0]


class ParamStore:
    """Values of every parameter, lookup by name and index, and the persistence file."""

    def __init__(self, specs: Iterable[ParamSpec], path: str | Path | None = None):
        self.specs = list(specs)
        self.index = {p.name: i for i, p in enumerate(self.specs)}
        self.values = {p.name: cast_value(p.ptype, p.default) for p in self.specs}
        self.path = Path(path) if path is not None else None
        self.unknown_in_file: list[str] = []
        self.rejected_in_file: list[str] = []

    def __len__(self) -> int:
        return len(self.specs)

    def resolve(self, name: str) -> str | None:
        """Canonical name for `name` (aliases included) or None if unknown."""
        if name in self.index:
            return name
        alias = ALIASES.get(name)
        return alias if alias in self.index else None

    def get(self, name: str) -> float:
        return self.values[name]

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def spec(self, name: str) -> ParamSpec:
        return self.specs[self.index[name]]

    def set(self, name: str, value: float) -> float:
        """Set (cast to the type) and return the stored value; no persistence."""
        v = cast_value(self.spec(name).ptype, float(value))
        self.values[name] = v
        twin = LINK_OF.get(name)
        if twin is not None and twin in self.values:
            self.values[twin] = v
        if name == "SYSID_ENFORCE" and "MAV_OPTIONS" in self.values:
            opts = int(self.values["MAV_OPTIONS"])
            self.values["MAV_OPTIONS"] = float((opts | 1) if v else (opts & ~1))
        elif name == "MAV_OPTIONS" and "SYSID_ENFORCE" in self.values:
            self.values["SYSID_ENFORCE"] = float(int(v) & 1)
        return v

    def out_of_range(self, name: str, value: float) -> str | None:
        """Why `value` is refused for `name` (finite, within RANGES), or None."""
        if not math.isfinite(value):
            return f"{name} must be finite"
        rng = RANGES.get(name)
        if rng is not None and not rng[0] <= value <= rng[1]:
            return f"{name} must be {rng[0]}..{rng[1]}, got {value:g}"
        return None

    @property
    def sysid_enforce(self) -> bool:
        return bool(int(self.values.get("SYSID_ENFORCE", 0)))

    # -- persistence -----------------------------------------------------------------------
    def load(self, check=None) -> int:
        """Apply the file's values; returns how many were applied. Missing file = nothing.

        `check(name, value) -> str | None` may refuse a value (e.g. a SIM_* value the model
        cannot take); a refused or malformed line goes to `rejected_in_file` as
        ``"FILE:LINE: reason"`` and the parameter keeps its value.
        """
        if self.path is None or not self.path.exists():
            return 0
        try:
            data = self.path.read_bytes()
        except OSError as e:
            raise ParamFileError(f"{self.path}: cannot read parameter file: {e}") from None
        text = data.decode("utf-8", errors="replace")
        n = 0

        def reject(lineno: int, why: str) -> None:
            self.rejected_in_file.append(f"{self.path}:{lineno}: {why}")

        for lineno, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                reject(lineno, f"expected 'NAME VALUE', got {raw[:60]!r}")
                continue
            name, sval = parts
            try:
                val = float(sval)
            except ValueError:
                reject(lineno, f"value of {name[:20]} is not a number: {sval[:30]!r}")
                continue
            if not math.isfinite(val):
                reject(lineno, f"value of {name[:20]} is not finite")
                continue
            canon = self.resolve(name)
            if canon is None:
                self.unknown_in_file.append(name[:40])
                continue
            if self.spec(canon).readonly:
                continue
            why = self.out_of_range(canon, val)
            old = self.values[canon]
            if why is None:
                self.set(canon, val)
                why = check(canon, old) if check is not None else None
                if why is not None:
                    self.set(canon, old)
            if why is not None:
                reject(lineno, f"{name} {sval} refused ({why}); keeping {old:g}")
                continue
            n += 1
        return n

    def file_text(self, values: dict | None = None) -> str:
        """The file contents for `values` (default: the current values)."""
        values = self.values if values is None else values
        lines = ["# rover-sitl parameters that differ from the defaults (NAME VALUE)"]
        for p in self.specs:
            v = values[p.name]
            if p.readonly or p.name in LINKED or v == cast_value(p.ptype, p.default):
                continue
            lines.append(f"{p.name} {int(v) if p.ptype != REAL32 else repr(v)}")
        return "\n".join(lines) + "\n"

    def save(self) -> None:
        """Write the non-default values atomically (temp file + fsync + rename), now."""
        if self.path is not None:
            write_atomic(self.path, self.file_text())


class ParamSaver:
    """Writes a `ParamStore` to its file from a background thread.

    `request()` only sets a flag (cheap enough for every PARAM_SET of a flood); the thread
    waits `coalesce_s`, snapshots the values (one dict copy) and writes them once, so N
    changes inside the window cost one write. `close()` writes any pending change and joins.
    Write errors are counted (`errors`, `last_error`), never raised into the loop.
    """

    def __init__(self, store: ParamStore, coalesce_s: float = 0.2):
        self.store = store
        self.coalesce_s = coalesce_s
        self.writes = 0
        self.requests = 0
        self.errors = 0
        self.last_error: str | None = None
        self._dirty = threading.Event()
        self._stop = False
        self._thread = None
        if store.path is not None:
            self._thread = threading.Thread(target=self._run, name="param-saver", daemon=True)
            self._thread.start()

    def request(self) -> None:
        self.requests += 1
        self._dirty.set()

    def _write_once(self) -> None:
        self._dirty.clear()
        snapshot = dict(self.store.values)
        try:
            write_atomic(self.store.path, self.store.file_text(snapshot))
            self.writes += 1
        except OSError as e:
            self.errors += 1
            self.last_error = str(e)

    def _run(self) -> None:
        while not self._stop:
            self._dirty.wait()
            if self._stop:
                break
            # coalesce a burst of changes into one write (an Event wait the stop can cut short)
            threading.Event().wait(self.coalesce_s)
            self._write_once()

    def close(self) -> None:
        """Flush pending changes and stop the thread."""
        if self._thread is None:
            return
        pending = self._dirty.is_set()
        self._stop = True
        self._dirty.set()
        self._thread.join(timeout=5.0)
        self._thread = None
        if pending:
            self._write_once()


def default_params_path(name: str, instance: int) -> Path:
    """Per-vehicle file under $XDG_STATE_HOME (default ~/.local/state)/rover-sitl/."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local",
                                                            "state")
    return Path(base) / "rover-sitl" / f"{name}-I{instance}.parm"


def vehicle_from_params(base: VehicleParams, store: ParamStore) -> VehicleParams:
    """`base` with the SIM_* parameter values applied (raises ConfigError if invalid)."""
    kw = {}
    for pname, field in SIM_FIELDS.items():
        v = store.get(pname)
        if v == cast_value(REAL32, store.spec(pname).default):
            continue  # unchanged: keep the profile's exact (float64) value
        if field == "I_z":
            kw[field] = None if v <= 0 else v
        else:
            kw[field] = v
    import dataclasses

    from rover_common.config import from_mapping
    merged = dataclasses.asdict(base)
    merged.update(kw)
    return from_mapping(VehicleParams, merged)
