"""Map generator (thesis 3.1.1, 6.2.1): designated paths as waypoints with heading and arc length.

Pure: no I/O except `load_waypoints_csv` / `path_from_spec` reading a CSV or YAML the caller
names. Everything is numpy; a `Path` is immutable and caches its segment arrays, so the
controllers and metrics can call `project` once per frame cheaply (the live GCS, B = 1).

Shapes (`sine`, `circle`, `figure8`, `csv`):

- ``sine``: the thesis's winding path (Fig. 6.1), ``y = amplitude * sin(2 pi x / wavelength)``
  for ``0 <= x <= length`` (x extent, m). The thesis gives the shape (sinusoid, sharp turns and
  straight parts) but not its numbers; our defaults ``amplitude=1.0 m, wavelength=8.0 m,
  length=32.0 m`` give four periods, a tightest radius ``wavelength^2/(4 pi^2 amplitude)`` =
  1.62 m (the rover's full lock is about 0.9 m) and about 37 m of arc, i.e. ~92 s at
  ``v_ref = 0.4 m/s``, inside the 100 s trials of thesis Table 6.2.
- ``circle``: radius `radius` (m) about `center`, counter-clockwise, starting at angle
  `start_angle_rad`; closed.
- ``figure8``: a lemniscate of Gerono ``x = size sin t, y = size sin t cos t`` (m); closed.
- ``csv``: waypoints ``x,y`` (header optional, extra columns ignored), resampled at ``ds``.

Every generator samples the curve finely and resamples it at equal arc-length spacing ``ds``
(default 0.05 m); waypoint headings are the curve's tangent directions.

Call for one frame (B = 1)::

    path = make_path("sine:amplitude=1,wavelength=8,length=32")   # once
    proj = project(path, xy[None, :], s_hint=np.array([s_prev]))    # each frame
    s_prev = proj.s_m[0]
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any, Mapping, NamedTuple

import numpy as np

from rover_common.angles import wrap_pi
from rover_common.config import ConfigError

DEFAULT_DS_M = 0.05
"""Default waypoint spacing (m)."""

SHAPE_DEFAULTS: dict[str, dict[str, Any]] = {
    "sine": {"amplitude": 1.0, "wavelength": 8.0, "length": 32.0, "ds": DEFAULT_DS_M},
    "circle": {"radius": 1.5, "center_x": 0.0, "center_y": 0.0, "start_angle_rad": -math.pi / 2,
               "ds": DEFAULT_DS_M},
    "figure8": {"size": 2.0, "ds": DEFAULT_DS_M},
    "csv": {"file": None, "ds": DEFAULT_DS_M, "closed": False},
}


class PathError(ConfigError):
    """A path config, spec string or waypoint file is malformed (message names the key/line)."""


wrap_angle = wrap_pi


@dataclass(frozen=True, eq=False)
class Path:
    """Waypoints of a designated path (thesis 3.1.1): ``w_i = [X_i, Y_i, Psi_i]``.

    xy: (N, 2) m; heading: (N,) rad (tangent direction, CCW from +x); s: (N,) arc length (m)
    from the first waypoint, ``s[0] = 0``; closed: the last waypoint connects back to the first
    (then `length` includes that closing segment).
    """

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    closed: bool = False
    name: str = "path"
    _seg: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        xy = np.array(self.xy, dtype=float)
        hd = np.array(self.heading, dtype=float)
        s = np.array(self.s, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise PathError(f"path '{self.name}': xy must be (N>=2, 2), got {xy.shape}")
        if hd.shape != (xy.shape[0],) or s.shape != (xy.shape[0],):
            raise PathError(f"path '{self.name}': heading and s must be (N,)")
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(hd)) and np.all(np.isfinite(s))):
            raise PathError(f"path '{self.name}': non-finite waypoint")
        if np.any(np.diff(s) <= 0):
            raise PathError(f"path '{self.name}': arc length must increase")
        for a in (xy, hd, s):
            a.setflags(write=False)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "heading", hd)
        object.__setattr__(self, "s", s)
        # segments: i -> i+1 (and N-1 -> 0 when closed)
        end = np.vstack([xy[1:], xy[:1]]) if self.closed else xy[1:]
        start = xy if self.closed else xy[:-1]
        vec = end - start
        seg_len = np.hypot(vec[:, 0], vec[:, 1])
        if np.any(seg_len <= 0):
            raise PathError(f"path '{self.name}': repeated waypoint")
        length = float(s[-1] + (seg_len[-1] if self.closed else 0.0))
        h_end = np.append(hd[1:], hd[0]) if self.closed else hd[1:]
        h_start = hd if self.closed else hd[:-1]
        curv = wrap_angle(h_end - h_start) / seg_len
        self._seg.update(start=start, vec=vec, len=seg_len, unit=vec / seg_len[:, None],
                         s0=s.copy() if self.closed else s[:-1].copy(), h0=h_start,
                         dh=wrap_angle(h_end - h_start), length=length, curv=curv)

    @property
    def length(self) -> float:
        """Total arc length (m), including the closing segment of a closed path."""
        return self._seg["length"]

    @property
    def n(self) -> int:
        return int(self.xy.shape[0])

    def segments(self) -> dict:
        """Cached segment arrays: start (M,2), vec, unit, len (M,), s0 (M,), h0, dh, curv."""
        return self._seg

    def point_at(self, s_m) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) and heading (...) at arc length `s_m` (linear between waypoints,
        heading interpolated along the turn; wrapped for closed paths, clamped for open ones)."""
        seg = self._seg
        s_m = np.asarray(s_m, dtype=float)
        if self.closed:
            s_m = np.mod(s_m, self.length)
        else:
            s_m = np.clip(s_m, 0.0, self.length)
        i = np.clip(np.searchsorted(seg["s0"], s_m, side="right") - 1, 0, len(seg["s0"]) - 1)
        f = np.clip((s_m - seg["s0"][i]) / seg["len"][i], 0.0, 1.0)
        xy = seg["start"][i] + f[..., None] * seg["vec"][i]
        hd = wrap_angle(seg["h0"][i] + f * seg["dh"][i])
        return xy, hd

    def curvature_at(self, s_m) -> np.ndarray:
        """Signed curvature (1/m, left positive) of the segment holding `s_m`."""
        seg = self._seg
        s_m = np.asarray(s_m, dtype=float)
        s_m = np.mod(s_m, self.length) if self.closed else np.clip(s_m, 0.0, self.length)
        i = np.clip(np.searchsorted(seg["s0"], s_m, side="right") - 1, 0, len(seg["s0"]) - 1)
        return seg["curv"][i]

    def start_pose(self) -> np.ndarray:
        """``[x, y, yaw]`` of the first waypoint (the simulation's initial state, thesis 3.1.1)."""
        return np.array([self.xy[0, 0], self.xy[0, 1], self.heading[0]])


class Projection(NamedTuple):
    """Projection of points on a path (thesis eq. 6.1 against the interpolated path).

    s_m: arc length of the foot point; foot: (B, 2); heading: path heading at the foot (rad);
    lateral_m: signed distance, positive when the point lies LEFT of the path direction;
    segment: segment index; distance_m: |lateral| (or the end-point distance past an open end).
    """

    s_m: np.ndarray
    foot: np.ndarray
    heading: np.ndarray
    lateral_m: np.ndarray
    segment: np.ndarray
    distance_m: np.ndarray


def project(path: Path, xy, s_hint=None, back_m: float = 0.5, ahead_m: float = 1.5) -> Projection:
    """Project points `xy` (B, 2) on the path's segments (not only its waypoints).

    With `s_hint` (B,) (the previous progress) only segments overlapping
    ``[s_hint - back_m, s_hint + ahead_m]`` are candidates, so a path that passes near itself
    does not make the progress jump (and only those few segments are computed); `None`
    searches the whole path. Vectorised over B.
    """
    seg = path.segments()
    p = np.atleast_2d(np.asarray(xy, dtype=float))
    bsz = p.shape[0]
    m_all = len(seg["s0"])
    if s_hint is None:
        idx = np.broadcast_to(np.arange(m_all), (bsz, m_all))
    else:
        hint = np.broadcast_to(np.asarray(s_hint, dtype=float), (bsz,))
        if path.closed:
            hint = np.mod(hint, path.length)
        i0 = np.searchsorted(seg["s0"], hint - back_m, side="right") - 1
        if path.closed:
            i0 = np.where(hint - back_m < 0,
                          np.searchsorted(seg["s0"], hint - back_m + path.length, side="right") - 1, i0)
        ds_min = float(np.min(seg["len"]))
        w = min(m_all, int(math.ceil((back_m + ahead_m) / ds_min)) + 2)
        idx = i0[:, None] + np.arange(w)[None, :]
        idx = np.mod(idx, m_all) if path.closed else np.clip(idx, 0, m_all - 1)
    st = seg["start"][idx]                                            # (B, W, 2)
    un = seg["unit"][idx]
    ln = seg["len"][idx]
    dx = p[:, None, 0] - st[..., 0]
    dy = p[:, None, 1] - st[..., 1]
    t = np.clip(dx * un[..., 0] + dy * un[..., 1], 0.0, ln)
    rx = dx - t * un[..., 0]
    ry = dy - t * un[..., 1]
    dist2 = rx * rx + ry * ry
    j = np.argmin(dist2, axis=1)
    b = np.arange(bsz)
    m = idx[b, j]
    tf = t[b, j]
    u = seg["unit"][m]
    fp = seg["start"][m] + tf[:, None] * u
    lat = u[:, 0] * ry[b, j] - u[:, 1] * rx[b, j]
    s_m = seg["s0"][m] + tf
    hd = wrap_angle(seg["h0"][m] + (tf / seg["len"][m]) * seg["dh"][m])
    if path.closed:
        s_m = np.mod(s_m, path.length)
    return Projection(s_m, fp, hd, lat, m, np.sqrt(dist2[b, j]))


# --- generators ---------------------------------------------------------------------------------

def resample(curve_xy, ds: float = DEFAULT_DS_M, closed: bool = False, name: str = "path",
             heading=None) -> Path:
    """Waypoints at equal arc-length spacing `ds` along a finely sampled polyline (M, 2).

    `heading` (M,) of the fine samples (analytic tangents) is interpolated if given, otherwise
    tangents come from central differences of the resampled points.
    """
    c = np.asarray(curve_xy, dtype=float)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
        raise PathError(f"path '{name}': need at least 2 points")
    if not ds > 0:
        raise PathError(f"path '{name}': key 'ds': must be > 0, got {ds}")
    keep = np.ones(len(c), dtype=bool)
    keep[1:] = np.hypot(*np.diff(c, axis=0).T) > 1e-12
    c = c[keep]
    if heading is not None:
        heading = np.asarray(heading, float)[keep]
    if closed and np.hypot(*(c[-1] - c[0])) < 1e-9:
        c = c[:-1]
        heading = heading[:-1] if heading is not None else None
    pts = np.vstack([c, c[:1]]) if closed else c
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s_fine = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_fine[-1]
    if total <= 0:
        raise PathError(f"path '{name}': zero length")
    if closed:
        n = max(3, int(round(total / ds)))
        s_new = np.arange(n) * (total / n)
    else:
        n = max(1, int(round(total / ds)))
        s_new = np.linspace(0.0, total, n + 1)
    x = np.interp(s_new, s_fine, pts[:, 0])
    y = np.interp(s_new, s_fine, pts[:, 1])
    xy = np.stack([x, y], axis=1)
    if heading is not None:
        h_un = np.unwrap(np.concatenate([heading, heading[:1]]) if closed else heading)
        hd = wrap_angle(np.interp(s_new, s_fine, h_un))
    else:
        if closed:
            nxt, prv = np.roll(xy, -1, axis=0), np.roll(xy, 1, axis=0)
        else:
            nxt = np.vstack([xy[1:], 2 * xy[-1] - xy[-2]])
            prv = np.vstack([2 * xy[0] - xy[1], xy[:-1]])
        dv = nxt - prv
        hd = np.arctan2(dv[:, 1], dv[:, 0])
    # arc length of the resampled polyline itself (what the segments measure)
    s_poly = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return Path(xy, hd, s_poly, closed, name)


def sine_path(amplitude: float = 1.0, wavelength: float = 8.0, length: float = 32.0,
              ds: float = DEFAULT_DS_M) -> Path:
    """Thesis 6.2.1 winding path ``y = A sin(2 pi x / wavelength)``, 0 <= x <= length (m)."""
    if not wavelength > 0 or not length > 0 or amplitude < 0:
        raise PathError("sine: need wavelength > 0, length > 0, amplitude >= 0")
    k = 2 * math.pi / wavelength
    n = max(200, int(length / min(ds, wavelength / 50) * 8))
    x = np.linspace(0.0, length, n)
    y = amplitude * np.sin(k * x)
    hd = np.arctan2(amplitude * k * np.cos(k * x), 1.0)
    return resample(np.stack([x, y], 1), ds, False, "sine", hd)


def circle_path(radius: float = 1.5, center_x: float = 0.0, center_y: float = 0.0,
                start_angle_rad: float = -math.pi / 2, ds: float = DEFAULT_DS_M) -> Path:
    """Counter-clockwise circle of `radius` (m); starts at `start_angle_rad` about the centre."""
    if not radius > 0:
        raise PathError(f"circle: key 'radius': must be > 0, got {radius}")
    n = max(64, int(2 * math.pi * radius / ds * 8))
    a = start_angle_rad + np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    xy = np.stack([center_x + radius * np.cos(a), center_y + radius * np.sin(a)], 1)
    return resample(xy, ds, True, "circle", a + math.pi / 2)


def figure8_path(size: float = 2.0, ds: float = DEFAULT_DS_M) -> Path:
    """Figure-eight (lemniscate of Gerono) `size` m from centre to each lobe's tip; closed."""
    if not size > 0:
        raise PathError(f"figure8: key 'size': must be > 0, got {size}")
    n = max(400, int(8 * size / ds * 8))
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    x = size * np.sin(t)
    y = size * np.sin(t) * np.cos(t)
    dx, dy = size * np.cos(t), size * np.cos(2 * t)
    return resample(np.stack([x, y], 1), ds, True, "figure8", np.arctan2(dy, dx))


def load_waypoints_csv(file: str | FsPath) -> np.ndarray:
    """Read ``x,y`` waypoints (m) from a CSV; a header line is optional, extra columns ignored."""
    file = FsPath(file)
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise PathError(f"{file}: cannot read: {e.strerror}") from None
    pts = []
    xi, yi = 0, 1
    first = True
    for ln, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = [c.strip() for c in line.split(",")]
        if first:
            first = False
            try:
                float(cols[0])
            except ValueError:  # header line
                low = [c.lower() for c in cols]
                if "x" in low and "y" in low:
                    xi, yi = low.index("x"), low.index("y")
                continue
        try:
            x, y = float(cols[xi]), float(cols[yi])
        except (ValueError, IndexError):
            raise PathError(f"{file}: line {ln}: expected numbers in columns x,y, got {line!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PathError(f"{file}: line {ln}: non-finite waypoint")
        pts.append((x, y))
    if len(pts) < 2:
        raise PathError(f"{file}: need at least 2 waypoints")
    return np.asarray(pts)


def csv_path(file: str | FsPath, ds: float = DEFAULT_DS_M, closed: bool = False) -> Path:
    """Waypoint CSV resampled at spacing `ds` (headings from the polyline's tangents)."""
    return resample(load_waypoints_csv(file), ds, closed, FsPath(file).stem)


def mission_path(file: str | FsPath, ds: float = DEFAULT_DS_M) -> Path:
    """A QGroundControl `.plan` or `.waypoints` mission as a path (gcs.paths_qgc: lat/lon to
    local ENU metres about the plan's home), resampled at spacing `ds`."""
    from .paths_qgc import QgcFormatError, load_mission

    try:
        xy = load_mission(file)
    except QgcFormatError as e:
        raise PathError(str(e)) from None
    return resample(xy, ds, False, FsPath(file).stem)


_BUILDERS = {
    "sine": lambda c: sine_path(c["amplitude"], c["wavelength"], c["length"], c["ds"]),
    "circle": lambda c: circle_path(c["radius"], c["center_x"], c["center_y"],
                                    c["start_angle_rad"], c["ds"]),
    "figure8": lambda c: figure8_path(c["size"], c["ds"]),
    "csv": lambda c: csv_path(c["file"], c["ds"], c["closed"]),
}


def make_path(cfg: Mapping[str, Any] | str | FsPath) -> Path:
    """A path from a dict ``{"shape": "sine", "amplitude": 1, ...}``, a spec string, or a file.

    Spec strings (the GCS's ``--path``): ``sine``, ``sine:amplitude=1,wavelength=6,length=20``,
    ``circle:radius=1.5``, ``figure8:size=2``, a waypoint ``.csv`` path, a QGroundControl
    ``.plan`` / ``.waypoints`` mission (`mission_path`), or a ``.yaml`` file /
    a name in ``config/paths/`` holding ``path: {shape: ..., ...}``. Unknown keys are errors.
    """
    if isinstance(cfg, (str, FsPath)):
        return path_from_spec(str(cfg))
    if not isinstance(cfg, Mapping):
        raise PathError(f"path config must be a mapping, got {type(cfg).__name__}")
    shape = cfg.get("shape", "sine")
    if shape not in SHAPE_DEFAULTS:
        raise PathError(f"key 'shape': must be one of {sorted(SHAPE_DEFAULTS)}, got {shape!r}")
    allowed = dict(SHAPE_DEFAULTS[shape])
    out = dict(allowed)
    for k, v in cfg.items():
        if k == "shape":
            continue
        if k not in allowed:
            raise PathError(f"unknown key '{k}' for shape {shape} (allowed: {', '.join(sorted(allowed))})")
        if k == "file":
            out[k] = str(v)
        elif k == "closed":
            if not isinstance(v, bool):
                raise PathError(f"key 'closed': expected true/false, got {v!r}")
            out[k] = v
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PathError(f"key '{k}': expected a finite number, got {v!r}")
            out[k] = float(v)
    if shape == "csv" and not out["file"]:
        raise PathError("csv path: missing key 'file'")
    return _BUILDERS[shape](out)


def _parse_value(k: str, v: str) -> Any:
    if v.lower() in ("true", "false"):
        return v.lower() == "true"
    try:
        return float(v)
    except ValueError:
        if k == "file":
            return v
        raise PathError(f"path spec: key '{k}': expected a number, got {v!r}") from None


def path_from_spec(spec: str) -> Path:
    """Parse a compact spec (see `make_path`)."""
    spec = spec.strip()
    if not spec:
        raise PathError("empty path spec")
    low = spec.lower()
    if low.endswith(".csv"):
        return csv_path(spec)
    if low.endswith((".plan", ".waypoints")):
        return mission_path(spec)
    if low.endswith((".yaml", ".yml")) or (FsPath(spec).exists() and not ":" in spec):
        return _from_yaml(FsPath(spec))
    shape, _, rest = spec.partition(":")
    shape = shape.strip()
    if shape not in SHAPE_DEFAULTS:
        from rover_common.config import CONFIG_DIR

        cand = CONFIG_DIR / "paths" / f"{shape}.yaml"
        if cand.exists() and not rest:
            return _from_yaml(cand)
        raise PathError(f"unknown path '{spec}' (shapes: {', '.join(SHAPE_DEFAULTS)}; "
                        f"or a .csv/.yaml file, or a name in config/paths/)")
    cfg: dict[str, Any] = {"shape": shape}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        k, eq, v = item.partition("=")
        if not eq:
            raise PathError(f"path spec: expected key=value, got {item!r}")
        cfg[k.strip()] = _parse_value(k.strip(), v.strip())
    return make_path(cfg)


def _from_yaml(file: FsPath) -> Path:
    from rover_common.config import ConfigError, load_yaml

    try:
        data = load_yaml(file)
    except ConfigError as e:
        raise PathError(str(e)) from None
    if not isinstance(data, Mapping) or "path" not in data:
        raise PathError(f"{file}: missing top-level key 'path'")
    cfg = dict(data["path"] or {})
    if cfg.get("shape") == "csv" and cfg.get("file") and not FsPath(cfg["file"]).is_absolute():
        cfg["file"] = str(file.parent / cfg["file"])
    try:
        return make_path(cfg)
    except PathError as e:
        raise PathError(f"{file}: {e}") from None
