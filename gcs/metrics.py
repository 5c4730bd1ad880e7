"""Tracking-error metrics: thesis eq. 6.1 (tracking error), eq. 5.1 (RMSE), eq. 5.2 (EMax).

Pure numpy. Our tracking error is eq. 6.1 evaluated against the path *interpolated* between
waypoints (projection on segments, `gcs.paths.project`) with a progress hint, so it does not
depend on the waypoint spacing and does not jump where a path passes near itself:

- ``lateral_m``: signed distance of the vehicle's CoG from the path, positive LEFT of the path's
  direction (m);
- ``heading_rad``: ``wrap(Psi_path - Psi_v)`` (eq. 2.60 / 6.1, rad).

`thesis_tracking_error` is eq. 6.1 literally: the error vector to the *nearest waypoint* rotated
into the vehicle frame; its first component ``x_e`` (which the thesis text calls the lateral
distance) measures mostly the along-track distance to the nearest waypoint, i.e. the waypoint
spacing, not the distance to the path. The benchmark prints both to explain the thesis's
~0.10 m floor in Table 6.1.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .paths import Path, project, wrap_angle


class TrackingErrors(NamedTuple):
    """Per-sample errors (B, T): signed lateral (m, left +), heading (rad), progress s (m)."""

    lateral_m: np.ndarray
    heading_rad: np.ndarray
    s_m: np.ndarray


def tracking_errors(path: Path, pose, s0=None, back_m: float = 0.5,
                    ahead_m: float = 1.5) -> TrackingErrors:
    """Eq. 6.1 against the interpolated path for poses (B, T, 3) (or (T, 3)).

    Samples are processed in time order, each projection searched around the previous
    progress (`s0` (B,) for the first sample; default: global search). NaN poses give NaN errors
    and keep the previous progress.
    """
    pose = np.asarray(pose, dtype=float)
    squeeze = pose.ndim == 2
    if squeeze:
        pose = pose[None]
    b, t = pose.shape[:2]
    lat = np.full((b, t), np.nan)
    hd = np.full((b, t), np.nan)
    s = np.full((b, t), np.nan)
    hint = None if s0 is None else np.broadcast_to(np.asarray(s0, float), (b,)).copy()
    for k in range(t):
        p = pose[:, k]
        ok = np.all(np.isfinite(p), axis=1)
        if not ok.any():
            continue
        pr = project(path, np.where(ok[:, None], p[:, :2], 0.0), s_hint=hint,
                     back_m=back_m, ahead_m=ahead_m)
        lat[ok, k] = pr.lateral_m[ok]
        hd[ok, k] = wrap_angle(pr.heading - p[:, 2])[ok]
        s[ok, k] = pr.s_m[ok]
        hint = pr.s_m if hint is None else np.where(ok, pr.s_m, hint)
    if squeeze:
        return TrackingErrors(lat[0], hd[0], s[0])
    return TrackingErrors(lat, hd, s)


def thesis_tracking_error(path: Path, pose) -> np.ndarray:
    """Eq. 6.1 verbatim: ``R(-Psi_v) [X_np - X_v, Y_np - Y_v, Psi_np - Psi_v]`` with the nearest
    waypoint ``np`` (no interpolation). pose (..., 3); returns (..., 3) ``[x_e, y_e, psi_e]``
    (m, m, rad, heading wrapped)."""
    pose = np.asarray(pose, dtype=float)
    flat = pose.reshape(-1, 3)
    out = np.full(flat.shape, np.nan)
    ok = np.all(np.isfinite(flat), axis=1)
    if ok.any():
        p = flat[ok]
        d2 = ((p[:, None, :2] - path.xy[None]) ** 2).sum(-1)
        i = np.argmin(d2, axis=1)
        dx = path.xy[i, 0] - p[:, 0]
        dy = path.xy[i, 1] - p[:, 1]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        out[ok] = np.stack([c * dx + s * dy, -s * dx + c * dy,
                            wrap_angle(path.heading[i] - p[:, 2])], axis=1)
    return out.reshape(pose.shape)


def rmse(err, axis=-1) -> np.ndarray:
    """Eq. 5.1: ``sqrt(mean_t |e_t|^2)`` along `axis` (time). For vector errors pass (..., T, D)
    with `axis=-2` after summing squares, or use `rmse_vec`. NaN samples are skipped."""
    e = np.asarray(err, dtype=float)
    return np.sqrt(np.nanmean(e * e, axis=axis))


def emax(err, axis=-1) -> np.ndarray:
    """Eq. 5.2: ``max_t |e_t|`` along `axis`; NaN samples skipped."""
    return np.nanmax(np.abs(np.asarray(err, dtype=float)), axis=axis)


def rmse_vec(err) -> np.ndarray:
    """Eq. 5.1 for vector errors (..., T, D): ``sqrt(mean_t e_t^T e_t)``."""
    e = np.asarray(err, dtype=float)
    return np.sqrt(np.nanmean(np.sum(e * e, axis=-1), axis=-1))


def emax_vec(err) -> np.ndarray:
    """Eq. 5.2 for vector errors (..., T, D): ``max_t sqrt(e_t^T e_t)``."""
    e = np.asarray(err, dtype=float)
    return np.nanmax(np.sqrt(np.sum(e * e, axis=-1)), axis=-1)
