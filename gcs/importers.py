"""`rover-gcs import dart FILE -o LOG.csv`: third-party logs to the contract pose log.

DART (github.com/Lorenzo-Lyons/DART, MIT licence, "Copyright (c) 2024 Lorenzo Lyons"; see
`shared/data/real/dart/README.md`): Vicon pose at 100 Hz (`vicon time` Unix s, `vicon x/y` m,
`vicon yaw` rad) and the normalized commands `steering` (-1..1) and `throttle` (0..1) at the
Vicon rate. The throttle actually applied is `throttle * safety_value` (the dead-man switch
forces it to 0), so that product is written as `throttle_cmd`; `steer_cmd` is `steering`.
Stamps are made relative to the first row (`t_unix0` in the header comment keeps the
origin). The pose is the Vicon reference point (0.115 m ahead of the rear axle, 0.01 m to the
side): a `marker_offset`, left to the tools; where the poses place that point relative to the
rear axle, and the heading's offset, are estimated (`gcs.ident.marker_geometry`) and printed.
The IMU/encoder columns are kept as extra columns, and how far each lags the Vicon pose is
estimated (`gcs.ident.stream_lag`) and printed. The throttle's dead band and lag and the
longitudinal forces are estimated from the poses and commands (`gcs.ident.drive_force`, at the
`dart_jetracer` profile's mass) and printed where one log determines them.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from gcs.ident.drive_force import drive_force
from gcs.ident.marker_geometry import marker_geometry
from gcs.ident.prepare import prepare
from gcs.ident.stream_lag import LagEstimate, pose_stream_lags
from rover_common.pose_log import LogFormatError, PoseLog, PoseLogWriter, check_span

DART_COLUMNS = ("vicon time", "vicon x", "vicon y", "vicon yaw", "steering", "throttle",
                "safety_value")
DART_EXTRA = {"W (IMU)": "imu_yaw_rate", "vel encoder": "encoder_speed"}
LICENSE_NOTE = ("# converted from DART (https://github.com/Lorenzo-Lyons/DART), MIT License, "
                "Copyright (c) 2024 Lorenzo Lyons")


def read_dart(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a DART recording; errors name file, line and column."""
    path = Path(path)
    p = str(path)
    try:
        fh = path.open(newline="", encoding="utf-8")
    except OSError as e:
        raise LogFormatError(f"{p}: cannot open: {e.strerror}") from None
    with fh:
        try:
            rows = list(csv.reader(fh))
        except UnicodeDecodeError as e:
            raise LogFormatError(f"{p}: not UTF-8 text (byte {e.start}): not a DART CSV") from None
        except csv.Error as e:
            raise LogFormatError(f"{p}: not a CSV file: {e}") from None
    if not rows:
        raise LogFormatError(f"{p}:1: empty file")
    header = [h.strip() for h in rows[0]]
    for c in DART_COLUMNS:
        if c not in header:
            raise LogFormatError(f"{p}:1: header lacks DART column '{c}'")
    idx = {c: header.index(c) for c in header}
    want = list(DART_COLUMNS) + [c for c in DART_EXTRA if c in idx]
    data = {c: [] for c in want}
    for ln, row in enumerate(rows[1:], start=2):
        if not row or (len(row) == 1 and not row[0].strip()):
            continue
        if len(row) != len(header):
            raise LogFormatError(f"{p}:{ln}: expected {len(header)} columns, got {len(row)}")
        for c in want:
            cell = row[idx[c]].strip()
            try:
                v = float(cell) if cell not in ("", "nan", "NaN") else math.nan
                if not math.isfinite(v):
                    v = math.nan
            except ValueError:
                raise LogFormatError(f"{p}:{ln}: column {idx[c] + 1} ({c}): not a number: "
                                     f"{cell!r}") from None
            data[c].append(v)
    out = {c: np.asarray(v, float) for c, v in data.items()}
    if out["vicon time"].size == 0:
        raise LogFormatError(f"{p}:2: no data rows")
    return out


def _dart_log(src: str | Path) -> tuple[PoseLog, float, int]:
    """One DART CSV as the normalized-command pose log (the IMU and encoder columns as
    extras), its first kept Vicon stamp (Unix s) and the rows dropped: a row without a finite
    stamp cannot be placed in time, so it is dropped and counted, never written as a NaN stamp
    (every tool would reject the log)."""
    d = read_dart(src)
    t_abs = d["vicon time"]
    keep = np.flatnonzero(np.isfinite(t_abs))
    dropped = int(t_abs.size - keep.size)
    if keep.size < 2:
        raise LogFormatError(f"{src}: {keep.size} rows with a finite 'vicon time' "
                             f"({dropped} without): nothing to convert")
    order = keep[np.argsort(t_abs[keep], kind="stable")]  # the Vicon clock is monotonic; sort defensively
    t0 = float(t_abs[order[0]])
    check_span(t_abs[order] - t0, str(src))
    lg = PoseLog(t_abs[order] - t0, d["vicon x"][order], d["vicon y"][order], d["vicon yaw"][order],
                 d["steering"][order], d["throttle"][order] * d["safety_value"][order], "normalized",
                 {DART_EXTRA[c]: d[c][order] for c in DART_EXTRA if c in d}, str(src))
    return lg, t0, dropped


def dart_pose_log(src: str | Path) -> PoseLog:
    """One DART CSV as the pose log `dart_to_pose_log` writes, in memory."""
    return _dart_log(src)[0]


def stream_lags(lg: PoseLog) -> dict:
    """How far each on-board stream of `lg` (its extras `gcs.ident.stream_lag` knows) lags its
    pose: name -> the `LagEstimate` fields, or {"error": why}."""
    lags = pose_stream_lags(lg.t, lg.x, lg.y, lg.yaw, lg.extra, np.random.default_rng(0))
    return {k: (dataclasses.asdict(v) if isinstance(v, LagEstimate) else {"error": v}) for k, v in lags.items()}


GEOMETRY_GRID_S = 0.02
"""Grid step of the marker geometry's and the drive force's samples (s; a log's own row spacing
if coarser)."""


def _prepared(logs: list[PoseLog]) -> list:
    """`logs` prepared on the grid of the pose measurements (`GEOMETRY_GRID_S`, or coarser rows)."""
    return [prepare(lg.t, lg.pose, lg.u, lg.units, dt_s=lambda native: max(native, GEOMETRY_GRID_S),
                    source=lg.source) for lg in logs]


def geometry(logs: list[PoseLog]) -> dict:
    """Where the pose point sits ahead of the rear axle and how its heading is turned, from the
    poses of `logs` (one car; `gcs.ident.marker_geometry`): the `MarkerGeometry` fields, or
    {"error": why}."""
    try:
        return dataclasses.asdict(marker_geometry(_prepared(logs), np.random.default_rng(0)))
    except ValueError as e:
        return {"error": str(e)}


def geometry_text(g: dict) -> str:
    """The marker geometry for a person."""
    if "error" in g:
        return f"not estimated ({g['error']})"
    pct = f"{g['level'] * 100:g} %"
    return (f"{g['ahead_m'] * 100:.1f} cm ahead of the rear axle ({pct} interval {g['ahead_lo_m'] * 100:.1f} to "
            f"{g['ahead_hi_m'] * 100:.1f} cm), heading offset {g['yaw_offset_rad'] * 1000:.1f} mrad "
            f"({g['yaw_offset_lo_rad'] * 1000:.1f} to {g['yaw_offset_hi_rad'] * 1000:.1f}; pose yaw = car yaw "
            f"- offset), from {g['n_samples']} samples in {g['n_blocks']} blocks")


DART_PROFILE = "dart_jetracer"
"""The vehicle profile of the DART car (its mass sets the drive force's units)."""


def _finite(d: dict) -> dict:
    """`d` with non-finite floats as None (JSON has no inf or NaN)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def drive(logs: list[PoseLog], mass_kg: float | None = None, keep=None) -> dict:
    """The throttle's dead band and lag and the longitudinal forces from the poses and commands
    of `logs` (one car; `gcs.ident.drive_force`; `keep`: per log the intervals (s) to use) at
    `mass_kg` (default: the `DART_PROFILE` mass): the `DriveForce` fields (non-finite ones
    None), or {"error": why}."""
    if mass_kg is None:
        from rover_model.vehicle import load_vehicle
        mass_kg = load_vehicle(DART_PROFILE).m
    try:
        return _finite(dataclasses.asdict(drive_force(_prepared(logs), np.random.default_rng(0), mass_kg, keep=keep)))
    except ValueError as e:
        return {"error": str(e)}


DRIVE_EFFECTS = ("throttle_deadband", "motor_force", "drivetrain", "rolling_friction", "viscous_friction")
"""The catalogue entries the drive's estimate fills (`drive_effects`)."""


def drive_effects(d: dict) -> dict | None:
    """The catalogue entries (contracts section 3) of one `drive` estimate, None where it has an
    error: the dead band, the motor force, the drivetrain's lag and fall-off speed (0, off, where
    the fit shows no fall-off), and the Coulomb and viscous friction (a negative estimate is held
    at 0, the entries' bound)."""
    if "error" in d:
        return None
    return {"throttle_deadband": {"deadband_us": d["deadband"]},
            "motor_force": {"gain_n_per_unit": max(d["gain_n"], 0.0)},
            "drivetrain": {"lag_s": d["lag_s"], "v_free_mps": d["v_free_mps"] or 0.0},
            "rolling_friction": {"force_n": max(d["coulomb_n"], 0.0)},
            "viscous_friction": {"coeff_n_s_per_m": max(d["coefficients"]["viscous_n_s_per_m"], 0.0)}}


def drive_text(g: dict) -> str:
    """The drive force for a person."""
    if "error" in g:
        return f"not estimated ({g['error']})"
    pct = f"{g['level'] * 100:g} %"

    def iv(v, lo, hi, f=".3f", scale=1.0):
        if v is None:
            return "none"
        if lo is None or hi is None:
            return f"{v * scale:{f}}"
        return f"{v * scale:{f}} ({lo * scale:{f}} to {hi * scale:{f}})"
    return (f"throttle dead band {iv(g['deadband'], g['deadband_lo'], g['deadband_hi'])}, lag "
            f"{iv(g['lag_s'], g['lag_lo_s'], g['lag_hi_s'], '.0f', 1000)} ms, motor gain "
            f"{iv(g['gain_n'], g['gain_lo_n'], g['gain_hi_n'], '.1f')} N per unit, fall-off speed "
            f"{iv(g['v_free_mps'], g['v_free_lo_mps'], g['v_free_hi_mps'], '.2f')} m/s, Coulomb friction "
            f"{iv(g['coulomb_n'], g['coulomb_lo_n'], g['coulomb_hi_n'], '.2f')} N ({pct} intervals; residual "
            f"{g['rms_n']:.2f} N RMS; {g['n_samples']} samples in {g['n_blocks']} blocks"
            + (f"; left out, not separable here: {', '.join(g['left_out'])}" if g.get("left_out") else "") + ")")


def dart_to_pose_log(src: str | Path, dst: str | Path) -> dict:
    """Convert one DART CSV; returns a summary dict."""
    lg, t0, dropped = _dart_log(src)
    dst = Path(dst)
    with PoseLogWriter(dst, "normalized", tuple(lg.extra), flush_every=1000) as w:
        w._fh.write(LICENSE_NOTE + f"; source {Path(src).name}; t_unix0 {t0:.6f}\n")
        for i in range(len(lg)):
            w.write(float(lg.t[i]), float(lg.x[i]), float(lg.y[i]), float(lg.yaw[i]),
                    float(lg.steer[i]), float(lg.throttle[i]),
                    **{k: float(v[i]) for k, v in lg.extra.items()})
    return {"rows": len(lg), "dropped_rows": dropped, "duration_s": float(lg.t[-1]), "out": str(dst),
            "stream_lags": stream_lags(lg), "marker_geometry": geometry([lg]), "drive_force": drive([lg])}


def lag_text(name: str, lag: dict) -> str:
    """One stream's lag behind the pose, for a person."""
    if "error" in lag:
        return f"{name}: not estimated ({lag['error']})"
    def ms(v: float) -> str:
        out = f"{v * 1000:.0f}"
        return "0" if out == "-0" else out
    return (f"{name} {ms(lag['lag_s'])} ms ({lag['level'] * 100:g} % interval "
            f"{ms(lag['lo_s'])} to {ms(lag['hi_s'])} ms, r={lag['corr']:.3f})")


IMPORTERS = {"dart": dart_to_pose_log}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("format", choices=sorted(IMPORTERS), help="source format")
    p.add_argument("file", help="source file")
    p.add_argument("-o", "--output", required=True, help="contract pose log to write")


def run(args) -> int:
    summary = IMPORTERS[args.format](args.file, args.output)
    print(f"imported {summary['rows']} rows ({summary['duration_s']:.1f} s) from {args.file} "
          f"-> {summary['out']} (normalized commands steer_cmd, throttle_cmd)"
          + (f"; dropped {summary['dropped_rows']} rows without a finite stamp" if summary["dropped_rows"] else ""))
    if summary["stream_lags"]:
        print("on-board streams behind the Vicon pose (rows as logged, hold included): "
              + "; ".join(lag_text(k, v) for k, v in summary["stream_lags"].items()))
    print("the pose point: " + geometry_text(summary["marker_geometry"]))
    print("the drive (from the poses and commands): " + drive_text(summary["drive_force"]))
    from rover_common.jsonout import write_json
    write_json(args, summary)
    return 0
