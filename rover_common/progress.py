"""Progress on long work and the benchmarks' verdict lines.

`Progress` prints ``[k/N] label  elapsed 12.3 s  ETA 45 s`` lines to stderr (stdout stays the
result), at most one per `min_interval_s` except the last; `quiet` silences it. `target_line`
formats the one line every benchmark with a target prints: ``target met`` or ``target NOT met``
with the measured value and the target.

    prog = Progress(len(cases), "diagnose", quiet=args.quiet)
    for case in cases:
        ...
        prog.step(case.name)
    print(target_line("sysid elapsed", 4.2, 5.0, "s", higher_is_better=False))
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO


def _fmt_s(s: float) -> str:
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


class Progress:
    """`[k/N]` counter with elapsed time and ETA (linear in the work done), to stderr."""

    def __init__(self, total: int, label: str = "", quiet: bool = False,
                 stream: TextIO | None = None, min_interval_s: float = 0.0,
                 clock: Callable[[], float] = time.perf_counter):
        self.total = max(int(total), 0)
        self.label = label
        self.quiet = quiet
        self.stream = stream
        self.min_interval_s = min_interval_s
        self._clock = clock
        self.t0 = clock()
        self.k = 0
        self._last = -float("inf")

    @property
    def elapsed_s(self) -> float:
        return self._clock() - self.t0

    def eta_s(self) -> float | None:
        """Seconds left at the mean rate so far (None before the first step)."""
        if self.k <= 0 or self.total <= 0:
            return None
        return self.elapsed_s / self.k * max(self.total - self.k, 0)

    def line(self, note: str = "") -> str:
        el = self.elapsed_s
        eta = self.eta_s()
        parts = [f"[{self.k}/{self.total}]"]
        if self.label:
            parts.append(self.label)
        if note:
            parts.append(note)
        parts.append(f"elapsed {_fmt_s(el)}")
        if eta is not None and self.k < self.total:
            parts.append(f"ETA {_fmt_s(eta)}")
        return "  ".join(parts)

    def step(self, note: str = "", n: int = 1) -> None:
        """Count `n` more items done and print the line (unless quiet or too soon)."""
        self.update(self.k + n, note)

    def update(self, k: int, note: str = "") -> None:
        """`k` items done in all (for callers that count themselves)."""
        self.k = k
        if self.quiet:
            return
        now = self._clock()
        if self.k < self.total and now - self._last < self.min_interval_s:
            return
        self._last = now
        print(self.line(note), file=self.stream or sys.stderr, flush=True)


def target_line(what: str, value: float, target: float, unit: str = "",
                higher_is_better: bool = True) -> str:
    """``what: 12.3 unit (target >= 10 unit): target met`` (or ``target NOT met``)."""
    met = value >= target if higher_is_better else value <= target
    op = ">=" if higher_is_better else "<="
    u = f" {unit}" if unit else ""
    return (f"{what}: {value:.3g}{u} (target {op} {target:g}{u}): "
            f"target {'met' if met else 'NOT met'}")


def target_met(value: float, target: float, higher_is_better: bool = True) -> bool:
    return value >= target if higher_is_better else value <= target
