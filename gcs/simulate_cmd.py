"""`rover-gcs simulate CMDS.csv -o OUT.csv`: open-loop run of the RC dynamic model on a command log.

From rest at the origin (yaw 0), commands held (zero-order hold) from each row's stamp to the
next; OUT has ``t,x,y,yaw,vx,vy,yaw_rate,steer,wheel_speed`` at the input rows' times (contracts
section 8). Rows with NaN commands hold the previous command.
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from rover_common.pose_log import LogFormatError, read_pose_log

OUT_COLUMNS = ("t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "steer", "wheel_speed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("commands", help="CSV with t and steer_pwm,throttle_pwm (or steer_cmd,throttle_cmd)")
    p.add_argument("-o", "--output", required=True, help="output CSV")
    p.add_argument("--vehicle", default="dcsc_rover", help="vehicle profile name or YAML path")
    p.add_argument("--effects", default=None, help="unmodelled effects YAML (contracts section 3)")


def read_commands(path: str | Path):
    """t (N,), u (N, 2) and the units from a command log; the pose columns are optional."""
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as fh:
        header = next(csv.reader(fh), None)
    if header is None:
        raise LogFormatError(f"{path}:1: empty file")
    header = [h.strip() for h in header]
    if all(c in header for c in ("t", "x", "y", "yaw")):
        log = read_pose_log(path)
        return log.t, log.u, log.units
    # a pure command file: t + command columns
    for cols, units in ((("steer_pwm", "throttle_pwm"), "pwm"), (("steer_cmd", "throttle_cmd"), "normalized")):
        if "t" in header and all(c in header for c in cols):
            break
    else:
        raise LogFormatError(f"{path}:1: header needs t and steer_pwm,throttle_pwm "
                             f"(or steer_cmd,throttle_cmd)")
    idx = [header.index(c) for c in ("t",) + cols]
    rows = []
    with path.open(newline="", encoding="utf-8") as fh:
        r = csv.reader(fh)
        next(r)
        for line, row in enumerate(r, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise LogFormatError(f"{path}:{line}: expected {len(header)} columns, got {len(row)}")
            vals = []
            for j in idx:
                try:
                    vals.append(float(row[j]) if row[j].strip() not in ("", "nan", "NaN") else np.nan)
                except ValueError:
                    raise LogFormatError(f"{path}:{line}: column {j + 1} ({header[j]}): "
                                         f"not a number: {row[j]!r}") from None
            rows.append(vals)
    a = np.asarray(rows, float)
    if a.size == 0:
        raise LogFormatError(f"{path}:2: no data rows")
    if not np.all(np.isfinite(a[:, 0])):
        raise LogFormatError(f"{path}: column 1 (t): non-finite stamp")
    if np.any(np.diff(a[:, 0]) < 0):
        raise LogFormatError(f"{path}: column 1 (t): time goes backwards")
    return a[:, 0], a[:, 1:3], units


def hold_nan(u: np.ndarray, trims: tuple[float, float]) -> np.ndarray:
    """Replace NaN commands by the previous command (trim before the first)."""
    u = u.copy()
    for j in range(u.shape[1]):
        last = trims[j]
        col = u[:, j]
        for i in range(col.shape[0]):
            if np.isfinite(col[i]):
                last = col[i]
            else:
                col[i] = last
    return u


def run(args: argparse.Namespace) -> int:
    from rover_common.jsonout import write_json
    from rover_model.dynamics import simulate_log
    from rover_model.effects import load_effects
    from rover_model.vehicle import load_vehicle

    t0 = time.perf_counter()
    params = load_vehicle(args.vehicle)
    effects = load_effects(args.effects)
    t, u, units = read_commands(args.commands)
    if units != params.input_units:
        print(f"warning: log commands are {units} but vehicle '{params.name}' expects "
              f"{params.input_units}")
    u = hold_nan(u, (params.steer_trim, params.throttle_trim))
    states = simulate_log(t, u, params, effects)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(OUT_COLUMNS)
        for i in range(t.shape[0]):
            s = states[i]
            w.writerow([f"{t[i]:.6f}"] + [f"{v:.9g}" for v in
                                          (s[0], s[1], s[2], s[3], s[4], s[5], s[7], s[6])])
    el = time.perf_counter() - t0
    dist = float(np.sum(np.hypot(np.diff(states[:, 0]), np.diff(states[:, 1]))))
    print(f"simulated {t[-1] - t[0]:.2f} s ({len(t)} rows) of '{params.name}'"
          f"{' with ' + ', '.join(effects.active()) if effects.active() else ''}: "
          f"path length {dist:.2f} m, final pose x={states[-1, 0]:.3f} m y={states[-1, 1]:.3f} m "
          f"yaw={states[-1, 2]:.3f} rad, top speed {np.max(states[:, 3]):.3f} m/s -> {out} "
          f"({el:.2f} s)")
    write_json(args, {"rows": int(len(t)), "duration_s": float(t[-1] - t[0]), "output": str(out),
                      "final": dict(zip(OUT_COLUMNS[1:], [float(v) for v in
                                        (states[-1, 0], states[-1, 1], states[-1, 2], states[-1, 3],
                                         states[-1, 4], states[-1, 5], states[-1, 7], states[-1, 6])])),
                      "elapsed_s": el})
    return 0
