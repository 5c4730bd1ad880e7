"""The canonical pose log of contracts section 5.

CSV with header ``t,x,y,yaw,steer_pwm,throttle_pwm`` (or ``steer_cmd,throttle_cmd`` for
normalized commands); extra columns are kept but ignored by the tools. Reading tolerates NaN
cells, duplicate stamps and gaps (they are the tools' business) but rejects a malformed file with
a message naming the file, line and column.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal

import numpy as np

POSE_COLUMNS = ("t", "x", "y", "yaw")
PWM_COLUMNS = ("steer_pwm", "throttle_pwm")
NORM_COLUMNS = ("steer_cmd", "throttle_cmd")
_NAN_TOKENS = {"", "nan", "NaN", "NAN", "null", "None", "NA"}


class LogFormatError(ValueError):
    """A log file is malformed; the message is ``FILE:LINE: column C (NAME): problem``."""


@dataclass(frozen=True)
class PoseLog:
    """A pose log in memory. Arrays are (N,); `units` says which command columns it had."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    steer: np.ndarray
    throttle: np.ndarray
    units: Literal["pwm", "normalized"] = "pwm"
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def u(self) -> np.ndarray:
        """(N, 2) commands ``[steer, throttle]``."""
        return np.stack([self.steer, self.throttle], axis=1)

    @property
    def pose(self) -> np.ndarray:
        """(N, 3) ``[x, y, yaw]``."""
        return np.stack([self.x, self.y, self.yaw], axis=1)

    def select(self, mask_or_idx) -> "PoseLog":
        return PoseLog(self.t[mask_or_idx], self.x[mask_or_idx], self.y[mask_or_idx],
                       self.yaw[mask_or_idx], self.steer[mask_or_idx], self.throttle[mask_or_idx],
                       self.units, {k: v[mask_or_idx] for k, v in self.extra.items()}, self.source)


def _parse(cell: str, path: str, line: int, col: int, name: str) -> float:
    s = cell.strip()
    if s in _NAN_TOKENS:
        return math.nan
    try:
        return float(s)
    except ValueError:
        raise LogFormatError(f"{path}:{line}: column {col} ({name}): not a number: {cell!r}") from None


def read_pose_log(path: str | Path) -> PoseLog:
    """Read and validate a contract pose log; errors name the file, line and column."""
    path = Path(path)
    p = str(path)
    try:
        fh = path.open(newline="", encoding="utf-8")
    except OSError as e:
        raise LogFormatError(f"{p}: cannot open: {e.strerror}") from None
    with fh:
        try:
            rows = list(csv.reader(fh))
        except (csv.Error, UnicodeDecodeError) as e:
            raise LogFormatError(f"{p}: not a CSV file: {e}") from None
    # skip leading blank and comment lines
    start = 0
    while start < len(rows) and (not rows[start] or rows[start][0].lstrip().startswith("#")):
        start += 1
    if start >= len(rows):
        raise LogFormatError(f"{p}:1: empty file (expected header {','.join(POSE_COLUMNS + PWM_COLUMNS)})")
    header = [h.strip() for h in rows[start]]
    hline = start + 1
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise LogFormatError(f"{p}:{hline}: header lacks column '{missing[0]}' "
                             f"(expected {','.join(POSE_COLUMNS + PWM_COLUMNS)})")
    if all(c in header for c in PWM_COLUMNS):
        cmd_cols, units = PWM_COLUMNS, "pwm"
    elif all(c in header for c in NORM_COLUMNS):
        cmd_cols, units = NORM_COLUMNS, "normalized"
    else:
        raise LogFormatError(f"{p}:{hline}: header needs steer_pwm,throttle_pwm "
                             f"(or steer_cmd,throttle_cmd for normalized commands)")
    dup = [c for c in header if header.count(c) > 1]
    if dup:
        raise LogFormatError(f"{p}:{hline}: duplicate column '{dup[0]}'")
    idx = {c: i for i, c in enumerate(header)}
    data: list[list[float]] = []
    for k, row in enumerate(rows[start + 1:], start=start + 2):
        if not row or (len(row) == 1 and not row[0].strip()):
            continue
        if row[0].lstrip().startswith("#"):
            continue
        if len(row) != len(header):
            raise LogFormatError(f"{p}:{k}: expected {len(header)} columns, got {len(row)}")
        data.append([_parse(cell, p, k, j + 1, header[j]) for j, cell in enumerate(row)])
    if not data:
        raise LogFormatError(f"{p}:{hline + 1}: no data rows")
    arr = np.asarray(data, dtype=float)
    t = arr[:, idx["t"]]
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        line = _data_line(rows, start, bad[0])
        raise LogFormatError(f"{p}:{line}: column {idx['t'] + 1} (t): stamp is not finite")
    back = np.flatnonzero(np.diff(t) < -1e-9)
    if back.size:
        line = _data_line(rows, start, back[0] + 1)
        raise LogFormatError(f"{p}:{line}: column {idx['t'] + 1} (t): time goes backwards "
                             f"({t[back[0]]:.6f} -> {t[back[0] + 1]:.6f})")
    check_span(t, p, lambda i: _data_line(rows, start, i))
    extra = {c: arr[:, i] for c, i in idx.items() if c not in POSE_COLUMNS + cmd_cols}
    return PoseLog(t, arr[:, idx["x"]], arr[:, idx["y"]], arr[:, idx["yaw"]],
                   arr[:, idx[cmd_cols[0]]], arr[:, idx[cmd_cols[1]]], units, extra, p)


MAX_GRID_PER_ROW = 100
"""A log's span may hold at most this many of its median steps per row (plus `MAX_GRID_EXTRA`):
the tools resample onto a uniform grid, so memory must follow the rows, not the time span."""
MAX_GRID_EXTRA = 1_000_000


JOIN_GAP_S = 10.0
"""Gap (s) `join_logs` puts between two runs: far longer than a pose-gap threshold, the
command-hold limit and the tools' windows, so nothing reaches from one run into the next."""


def join_logs(logs: list[PoseLog], gap_s: float = JOIN_GAP_S) -> PoseLog:
    """Several runs of one vehicle as one log: each run's stamps follow the previous run's last
    stamp after `gap_s` seconds (a record gap to the tools); extra columns all runs share are
    kept. ValueError when the runs' command units differ or a run is empty."""
    if not logs:
        raise ValueError("join_logs: no logs")
    if len(logs) == 1:
        return logs[0]
    units = {lg.units for lg in logs}
    if len(units) > 1:
        raise ValueError("the logs to join have different command units: "
                         + ", ".join(f"{lg.source or '?'} {lg.units}" for lg in logs))
    parts, t_end = [], None
    for lg in logs:
        fin = lg.t[np.isfinite(lg.t)]
        if fin.size == 0:
            raise ValueError(f"{lg.source or 'log'}: no finite stamp to join on")
        shift = 0.0 if t_end is None else t_end + gap_s - float(fin[0])
        parts.append(lg.t + shift)
        t_end = float(fin[-1]) + shift
    keys = set.intersection(*(set(lg.extra) for lg in logs))

    def cat(name):
        return np.concatenate([getattr(lg, name) for lg in logs])
    return PoseLog(np.concatenate(parts), cat("x"), cat("y"), cat("yaw"), cat("steer"),
                   cat("throttle"), logs[0].units,
                   {k: np.concatenate([lg.extra[k] for lg in logs]) for k in sorted(keys)},
                   " + ".join(lg.source or "?" for lg in logs))


def check_span(t: np.ndarray, path: str = "log", line_of=None) -> None:
    """Raise `LogFormatError` naming the largest gap when the uniform grid of `t` at its median
    step would need far more samples than the log has rows (a gap of 1e9 s between two rows)."""
    if t.size < 3:
        return
    d = np.diff(t)
    pos = d[d > 0]
    if pos.size == 0:
        return
    step = float(np.median(pos))
    span = float(t[-1] - t[0])
    if span / step <= MAX_GRID_PER_ROW * t.size + MAX_GRID_EXTRA:
        return
    k = int(np.argmax(d))
    line = line_of(k + 1) if line_of is not None else k + 2
    raise LogFormatError(f"{path}:{line}: column 1 (t): gap of {d[k]:.6g} s between rows (median step "
                         f"{step:.3g} s); a span of {span:.6g} s for {t.size} rows is not one log: "
                         f"split it at the gap")


def _data_line(rows, start: int, i: int) -> int:
    """1-based file line of data row i (skipping blank/comment lines as the reader does)."""
    n = -1
    for k, row in enumerate(rows[start + 1:], start=start + 2):
        if not row or (len(row) == 1 and not row[0].strip()) or row[0].lstrip().startswith("#"):
            continue
        n += 1
        if n == i:
            return k
    return start + 2 + i


def write_pose_log(path: str | Path, t, pose, u, units: str = "pwm",
                   extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write a pose log in one go (t (N,), pose (N,3), u (N,2))."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with PoseLogWriter(path, units, tuple((extra or {}).keys())) as w:
        pose = np.asarray(pose, float)
        u = np.asarray(u, float)
        ex = {k: np.asarray(v, float) for k, v in (extra or {}).items()}
        for i in range(len(t)):
            w.write(float(t[i]), *pose[i], *u[i], **{k: float(v[i]) for k, v in ex.items()})
    return path


class PoseLogWriter:
    """Row-by-row pose log writer, flushed after every row so a crash or Ctrl-C loses nothing."""

    def __init__(self, path: str | Path, units: str = "pwm", extra_columns: tuple[str, ...] = (),
                 flush_every: int = 1):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = self.path.open("w", newline="", encoding="utf-8")
        cmd = PWM_COLUMNS if units == "pwm" else NORM_COLUMNS
        self.columns = POSE_COLUMNS + cmd + tuple(extra_columns)
        self._extra = tuple(extra_columns)
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self._n = 0
        self._flush_every = max(1, flush_every)

    def write(self, t: float, x: float, y: float, yaw: float, steer: float, throttle: float,
              **extra: float) -> None:
        vals = [t, x, y, yaw, steer, throttle] + [extra.get(k, math.nan) for k in self._extra]
        self._fh.write(",".join(_fmt(v) for v in vals) + "\n")
        self._n += 1
        if self._n % self._flush_every == 0:
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()

    def __enter__(self) -> "PoseLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fmt(v: float) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "nan"
    return repr(float(v)) if not float(v).is_integer() else f"{float(v):.1f}"
