"""The one process pool behind every `--jobs` flag.

Workers are spawned, not forked: a caller may already run threads (Zenoh, log pumps), and a
forked child of a threaded process can deadlock on a lock held at fork time. Work shared by all
tasks (a benchmark's datasets) goes to each worker once through `initializer`/`initargs`.
`process_map` yields an ordered map, so a parallel run returns exactly what the serial one does
(`tests/test_common_helpers.py::test_process_map_equals_serial`).
"""
from __future__ import annotations

import argparse
import contextlib
import os
from typing import Any, Callable, Iterator

MAX_JOBS = 8


def jobs_type(text: str) -> int:
    """argparse type of `--jobs`: an integer >= 1 (a one-line error otherwise)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: '{text}'") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (got {n})")
    return n


def add_jobs_argument(p: argparse.ArgumentParser, what: str = "the independent fits",
                      hidden_aliases: tuple[str, ...] = ()) -> None:
    """Add `--jobs` (default: one worker per core, at most 8) and optional hidden aliases."""
    p.add_argument("--jobs", type=jobs_type, default=None,
                   help=f"worker processes for {what} (default: one per core, at most "
                        f"{MAX_JOBS}; 1: none). The result does not depend on it")
    for alias in hidden_aliases:
        p.add_argument(alias, dest="jobs", type=jobs_type, default=argparse.SUPPRESS,
                       help=argparse.SUPPRESS)


def n_jobs(jobs: int | None, n_tasks: int = MAX_JOBS) -> int:
    """Worker processes `process_map` uses for `jobs` (None: one per core) and `n_tasks` tasks."""
    return max(1, min(jobs if jobs is not None else (os.cpu_count() or 1), n_tasks, MAX_JOBS))


@contextlib.contextmanager
def process_map(jobs: int | None, n_tasks: int = MAX_JOBS,
                initializer: Callable[..., Any] | None = None,
                initargs: tuple = ()) -> Iterator[Callable]:
    """An ordered `map(fn, items)` over `n_jobs(jobs, n_tasks)` spawned workers, or the builtin
    map (after calling `initializer(*initargs)` here) when that is one."""
    n = n_jobs(jobs, n_tasks)
    if n <= 1:
        if initializer is not None:
            initializer(*initargs)
        yield map
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, (os.cpu_count() or 1) // n)
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_init,
                             initargs=(threads, initializer, initargs)) as ex:
        yield ex.map


def _worker_init(threads: int, initializer, initargs) -> None:
    """A worker's start: the workers share the cores, so each one's compiled kernels
    (numba, read at its import) use its share of the threads; then `initializer`."""
    own = os.environ.get("NUMBA_NUM_THREADS", "")
    os.environ["NUMBA_NUM_THREADS"] = str(max(1, min(threads, int(own))) if own.isdigit() else threads)
    if initializer is not None:
        initializer(*initargs)
