"""Run directory of a live run: `runs/<id>/` with the tlog, the run log CSV, the contract pose
log, events, the summary JSON and plots. Every writer flushes as it goes (Ctrl-C loses nothing).
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import time
from pathlib import Path
from typing import IO, Any

from rover_common.pose_log import PoseLogWriter

RUN_COLUMNS = (
    "wall_s", "t", "seq", "dt_s", "mocap_x", "mocap_y", "mocap_yaw", "mocap_valid",
    "est_x", "est_y", "est_yaw", "var_x", "var_y", "var_yaw", "inlier_prob", "q_norm",
    "ctrl", "lateral_m", "heading_err_rad", "delta_rad", "v_mps", "steer_pwm", "throttle_pwm",
    "rc1", "rc3", "servo1", "servo3", "action", "truth_t", "truth_x", "truth_y", "truth_yaw",
    "est_err_xy", "truth_lateral_m",
)

TLOG_NAME = "mavlink.tlog"
RUN_LOG_NAME = "run.csv"
POSE_LOG_NAME = "pose_log.csv"
SUMMARY_NAME = "summary.json"
EVENTS_NAME = "events.log"


def new_run_dir(base: str | Path = "runs", name: str = "rover") -> Path:
    """A fresh `base/<UTC time>-<name>[-n]/`."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(base)
    for n in range(1000):
        d = base / (f"{stamp}-{name}" + (f"-{n}" if n else ""))
        try:
            d.mkdir(parents=True, exist_ok=False)
            return d
        except FileExistsError:
            continue
    raise RuntimeError(f"cannot create a run directory under {base}")


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.10g}"
    return str(v)


class RunLog:
    """CSV writer with the fixed `RUN_COLUMNS`; unknown keys are an error, missing ones blank."""

    def __init__(self, path: str | Path, columns: tuple[str, ...] = RUN_COLUMNS, flush_every: int = 1):
        self.path = Path(path)
        self.columns = columns
        self._fh: IO[str] = self.path.open("w", newline="", encoding="utf-8")
        self._w = csv.writer(self._fh)
        self._w.writerow(columns)
        self._fh.flush()
        self._n = 0
        self._every = max(1, flush_every)

    def write(self, **row: Any) -> None:
        bad = [k for k in row if k not in self.columns]
        if bad:
            raise KeyError(f"run log has no column {bad[0]!r}")
        self._w.writerow([_cell(row.get(c)) for c in self.columns])
        self._n += 1
        if self._n % self._every == 0:
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()


class EventLog:
    """Human-readable events (mode changes, safety verdicts, warnings), also echoed to stdout."""

    def __init__(self, path: str | Path, echo: bool = True, prefix: str = ""):
        self._fh = Path(path).open("a", encoding="utf-8")
        self.echo = echo
        self.prefix = prefix
        self.t0 = time.monotonic()
        self.lines: list[str] = []

    def __call__(self, msg: str) -> None:
        line = f"[{time.monotonic() - self.t0:8.3f}] {self.prefix}{msg}"
        self.lines.append(line)
        if not self._fh.closed:
            self._fh.write(line + "\n")
            self._fh.flush()
        if self.echo:
            print(line, flush=True)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def open_pose_log(run_dir: Path) -> PoseLogWriter:
    """Contract pose log (t,x,y,yaw,steer_pwm,throttle_pwm = mocap pose + SERVO1/SERVO3)."""
    return PoseLogWriter(run_dir / POSE_LOG_NAME, "pwm", ("valid", "seq"))


def write_summary(run_dir: Path, summary: dict) -> Path:
    from gcs.cli import to_json_text

    p = run_dir / SUMMARY_NAME
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(to_json_text(summary) + "\n", encoding="utf-8")
    os.replace(tmp, p)
    return p


def read_run_log(path: str | Path) -> dict[str, "Any"]:
    """The run CSV as numpy columns (numeric where possible)."""
    import numpy as np

    with Path(path).open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    head, data = rows[0], rows[1:]
    out: dict[str, Any] = {}
    for j, c in enumerate(head):
        col = [r[j] if j < len(r) else "" for r in data]
        try:
            out[c] = np.array([float(v) if v not in ("",) else math.nan for v in col])
        except ValueError:
            out[c] = np.array(col, dtype=object)
    return out


def load_summary(run_dir: str | Path) -> dict:
    return json.loads((Path(run_dir) / SUMMARY_NAME).read_text(encoding="utf-8"))
