"""Reading the shared DART (TU Delft JetRacer) logs for the diagnosis, and a starting profile.

Used only when the project's own importer (`rover-gcs import dart`, `gcs.importers`) or the
`dart_jetracer` vehicle profile are not available. The commands are normalized: steering
-1..1, throttle 0..1 times `safety_value` (the dead-man switch forces throttle to 0). Poses
are the Vicon reference point (a documented marker offset from the CoG).

The starting profile (`dart_profile`) uses the authors' mass and geometry (README: 1.58 kg,
wheelbase 0.1735 m, 0.847 kg on the front axle, so the CoG is 0.093 m ahead of the rear
axle) and rough guesses for everything the fit identifies (cornering stiffness, drag,
gains, time constants); the diagnosis fits those seven within x/÷5 of the guesses.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from rover_common.pose_log import LogFormatError, PoseLog
from rover_model.vehicle import VehicleParams

DART_COLUMNS = ("throttle", "steering", "safety_value", "vicon time", "vicon x", "vicon y", "vicon yaw")


def read_dart(path: str | Path) -> PoseLog:
    """A DART CSV as a normalized-command `PoseLog` (t from the Vicon clock)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as e:
        raise LogFormatError(f"{p}: cannot open: {e.strerror}") from None
    if not rows:
        raise LogFormatError(f"{p}:1: empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in DART_COLUMNS if c not in header]
    if missing:
        raise LogFormatError(f"{p}:1: not a DART log (no column '{missing[0]}')")
    idx = [header.index(c) for c in DART_COLUMNS]
    data = []
    for k, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise LogFormatError(f"{p}:{k}: expected {len(header)} columns, got {len(row)}")
        try:
            data.append([float(row[i]) for i in idx])
        except ValueError:
            bad = next(i for i in idx if not _is_float(row[i]))
            raise LogFormatError(f"{p}:{k}: column {bad + 1} ({header[bad]}): not a number: {row[bad]!r}") from None
    a = np.asarray(data, float)
    t = a[:, 3] - a[0, 3]
    thr = a[:, 0] * a[:, 2]
    return PoseLog(t, a[:, 4], a[:, 5], a[:, 6], a[:, 1], thr, "normalized", {}, str(p))


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def dart_profile(steer_sign: float = 1.0) -> VehicleParams:
    """Starting guesses for the DART JetRacer in normalized units (see the module docstring)."""
    return VehicleParams(
        name="dart_jetracer_guess", input_units="normalized", m=1.58, I_z=None,
        C_alpha=30.0, C_sigma=8.0, mu=0.3, K_delta=0.4, K_omega=150.0, tau_delta=0.05, tau_omega=0.3,
        l_f=0.0805, l_r=0.093, r_wheel=0.0325, steer_trim=0.0, throttle_trim=0.0, steer_sign=steer_sign,
        steer_min=-1.0, steer_max=1.0, throttle_min=-1.0, throttle_max=1.0)


def steer_sign_from_log(log: PoseLog) -> float:
    """+1 if positive steering commands turn left (yaw rate > 0) in this log, else -1."""
    yaw = np.unwrap(log.yaw[np.isfinite(log.yaw)])
    t = log.t[np.isfinite(log.yaw)]
    r = np.gradient(yaw, t)
    s = log.steer[np.isfinite(log.yaw)]
    speed = np.hypot(np.gradient(log.x[np.isfinite(log.yaw)], t), np.gradient(log.y[np.isfinite(log.yaw)], t))
    m = speed > 0.3
    if m.sum() < 10:
        return 1.0
    c = np.corrcoef(s[m], r[m])[0, 1]
    return 1.0 if c >= 0 else -1.0
