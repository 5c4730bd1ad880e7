"""Command-line conventions shared by `rover-sitl`, `mocap-bridge` and `rover-gcs`.

- Every numeric flag is checked when it is parsed: NaN and infinities never pass, and ranges are
  part of the type (a `--mocap-timeout-s nan` would otherwise switch a failsafe off). A bad value
  is argparse's one-line error and exit 2.
- Units are in flag names (`--duration-s`, `--rate-hz`). A flag's earlier unit-less spelling stays
  accepted as a hidden alias, so scripts keep working while `--help` shows one name.
- `--help` shows every default (`HelpFormatter`).
"""
from __future__ import annotations

import argparse
import math
from typing import Any, Callable


class ArgumentParser(argparse.ArgumentParser):
    """argparse with every usage error on one line (`PROG: error: MSG`), exit 2; `--help` shows
    defaults. A wrapped usage block before the message hides it in a terminal and in logs."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        kw.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kw)

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows `(default: X)` after each help text unless the text already states its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if "default" in h.lower() or action.default in (None, False, argparse.SUPPRESS, []):
            return h
        return super()._get_help_string(action)


def finite_float(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 hi_open: bool = False) -> Callable[[str], float]:
    """An argparse `type=`: a finite float in [lo, hi] (open ends with `lo_open`/`hi_open`)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise argparse.ArgumentTypeError(f"must be {'<' if hi_open else '<='} {hi:g}, got {v:g}")
        return v

    parse.__name__ = "number"
    return parse


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse `type=`: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if lo is not None and v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


POSITIVE = finite_float(0.0, lo_open=True)
NON_NEGATIVE = finite_float(0.0)
PORT = int_range(0, 65535)
SPEEDUP = finite_float(0.01, 1000.0)


def add_flag(p: argparse.ArgumentParser | Any, flag: str, *aliases: str, **kw: Any) -> argparse.Action:
    """`p.add_argument(flag, **kw)` plus hidden `aliases` that set the same destination."""
    action = p.add_argument(flag, **kw)
    for a in aliases:
        alias_kw = {k: v for k, v in kw.items() if k not in ("default", "help", "required", "dest")}
        p.add_argument(a, dest=action.dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS,
                       **alias_kw)
    return action
