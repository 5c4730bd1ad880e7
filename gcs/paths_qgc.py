"""Paths from QGroundControl / Mission Planner mission files: `.plan` (QGC's JSON) and
`.waypoints` (the plain-text `QGC WPL 110` format).

Mission items with a position become waypoints, in mission order: the navigation commands
NAV_WAYPOINT (16), LOITER_UNLIM/TURNS/TIME (17, 18, 19), LAND (21), TAKEOFF (22), SPLINE_WAYPOINT
(82); other commands (DO_*, CONDITION_*) carry no position and are skipped, as are items at
latitude = longitude = 0. QGC's complex items (survey, corridor scan) contribute their generated
`TransectStyleComplexItem.Items`.

Frames: global ones (0, 3, 10 and their _INT twins 5, 6, 11) hold latitude/longitude in degrees
and are mapped to local ENU metres about an origin (the plan's home: `plannedHomePosition`, or
item 0 of a `.waypoints` file, which is home by that format's convention), by the local tangent
plane approximation (equirectangular on the WGS-84 mean radius: under 1 mm of error over a
100 m lab). The origin is where the mocap frame's (0, 0) is taken to be. Local frames (1
LOCAL_NED: x north, y east) are metres already: NED becomes ENU
(x east = y_ned, y north = x_ned).
"""
from __future__ import annotations

import json
import math
from pathlib import Path as FsPath

import numpy as np

NAV_COMMANDS = {16, 17, 18, 19, 21, 22, 82}
GLOBAL_FRAMES = {0, 3, 5, 6, 10, 11}
LOCAL_NED = 1
EARTH_RADIUS_M = 6_371_008.8


class QgcFormatError(ValueError):
    """A mission file is malformed; the message names the file and the item or line."""


def ll_to_enu(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """(N, 2) east, north metres of lat/lon about (lat0, lon0), local tangent plane."""
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.radians(np.asarray(lon_deg, float))
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    dlon = (lon - lon0 + np.pi) % (2 * np.pi) - np.pi
    return np.stack([EARTH_RADIUS_M * math.cos(lat0) * dlon, EARTH_RADIUS_M * (lat - lat0)], axis=-1)


def _items_to_xy(items: list[tuple[int, int, float, float]], origin: tuple[float, float] | None,
                 src: str) -> np.ndarray:
    """items: (frame, command, lat_or_x, lon_or_y) -> (N, 2) ENU metres."""
    pts = []
    glob = [(la, lo) for fr, cmd, la, lo in items if fr in GLOBAL_FRAMES and cmd in NAV_COMMANDS
            and not (la == 0 and lo == 0)]
    if origin is None and glob:
        origin = glob[0]
    for k, (fr, cmd, a, b) in enumerate(items):
        if cmd not in NAV_COMMANDS:
            continue
        if not (math.isfinite(a) and math.isfinite(b)):
            raise QgcFormatError(f"{src}: item {k}: position is not a number ({a}, {b})")
        if fr in GLOBAL_FRAMES:
            if a == 0 and b == 0:
                continue
            if not (-90 <= a <= 90 and -180 <= b <= 180):
                raise QgcFormatError(f"{src}: item {k}: latitude/longitude out of range ({a}, {b})")
            pts.append(ll_to_enu([a], [b], *origin)[0])
        elif fr == LOCAL_NED:
            pts.append(np.array([b, a], float))
        else:
            raise QgcFormatError(f"{src}: item {k}: unsupported MAV_FRAME {fr}")
    xy = np.array(pts, float).reshape(-1, 2)
    if len(xy) < 2:
        raise QgcFormatError(f"{src}: needs at least 2 waypoints with a position, found {len(xy)}")
    return xy


def parse_plan(text: str, src: str = "<plan>") -> np.ndarray:
    """Waypoints (N, 2) ENU metres of a QGroundControl `.plan` JSON text."""
    try:
        doc = json.loads(text)
    except ValueError as e:
        raise QgcFormatError(f"{src}: not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise QgcFormatError(f"{src}: not a QGroundControl plan (fileType is not 'Plan')")
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise QgcFormatError(f"{src}: no mission.items list")
    home = mission.get("plannedHomePosition")
    origin = None
    if isinstance(home, list) and len(home) >= 2 and all(isinstance(v, (int, float)) for v in home[:2]) \
            and not (home[0] == 0 and home[1] == 0):
        origin = (float(home[0]), float(home[1]))
    items: list[tuple[int, int, float, float]] = []

    def simple(it, where):
        try:
            p = it["params"]
            items.append((int(it.get("frame", 3)), int(it["command"]),
                          math.nan if p[4] is None else float(p[4]), math.nan if p[5] is None else float(p[5])))
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise QgcFormatError(f"{src}: {where}: malformed SimpleItem ({e!r})") from None

    for k, it in enumerate(mission["items"]):
        if not isinstance(it, dict):
            raise QgcFormatError(f"{src}: mission item {k}: not an object")
        if it.get("type") == "SimpleItem":
            simple(it, f"mission item {k}")
        elif it.get("type") == "ComplexItem":
            sub = (it.get("TransectStyleComplexItem") or {}).get("Items") or []
            for j, s in enumerate(sub):
                if isinstance(s, dict) and s.get("type") == "SimpleItem":
                    simple(s, f"mission item {k} ({it.get('complexItemType', 'complex')}) sub-item {j}")
        else:
            raise QgcFormatError(f"{src}: mission item {k}: unknown type {it.get('type')!r}")
    return _items_to_xy(items, origin, src)


def parse_waypoints(text: str, src: str = "<waypoints>") -> np.ndarray:
    """Waypoints (N, 2) ENU metres of a `QGC WPL 110` text (item 0 = home = the origin)."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].strip().startswith("QGC WPL"):
        raise QgcFormatError(f"{src}: line 1: expected 'QGC WPL <version>'")
    rows = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split()
        if len(f) < 12:
            raise QgcFormatError(f"{src}: line {n}: expected 12 fields, got {len(f)}")
        try:
            rows.append((int(f[0]), int(f[2]), int(f[3]), float(f[8]), float(f[9])))
        except ValueError as e:
            raise QgcFormatError(f"{src}: line {n}: {e}") from None
    if not rows:
        raise QgcFormatError(f"{src}: no mission items")
    origin = None
    if rows[0][0] == 0 and rows[0][1] in GLOBAL_FRAMES and not (rows[0][3] == 0 and rows[0][4] == 0):
        origin = (rows[0][3], rows[0][4])
        rows = rows[1:]   # home is not a waypoint to drive to
    return _items_to_xy([(fr, cmd, a, b) for _, fr, cmd, a, b in rows], origin, src)


def load_mission(file: str | FsPath) -> np.ndarray:
    p = FsPath(file)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise QgcFormatError(f"{p}: {e.strerror}") from None
    if p.suffix.lower() == ".plan":
        return parse_plan(text, str(p))
    return parse_waypoints(text, str(p))
