"""The shared helpers of rover_common: the one angle wrap, the one `--jobs` pool, the one
subprocess wrapper."""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rover_common.angles import wrap_2pi, wrap_pi
from rover_common.pool import add_jobs_argument, n_jobs, process_map
from rover_common.procs import Child

ANGLES = st.floats(-1e4, 1e4, allow_nan=False)


@given(ANGLES)
def test_wrap_pi_range_and_equivalence(a):
    w = wrap_pi(a)
    assert -math.pi <= w <= math.pi  # -pi only by rounding, just above pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


@given(ANGLES)
def test_wrap_2pi_range(a):
    w = wrap_2pi(a)
    assert 0.0 <= w <= 2 * math.pi  # 2 pi only by rounding, just below 0
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_wrap_pi_arrays_match_floats_and_boundaries():
    a = np.array([-3 * math.pi, -math.pi, 0.0, math.pi, 3 * math.pi, 7.0, -7.0])
    w = wrap_pi(a)
    assert w.dtype == float and np.array_equal(w, [wrap_pi(float(x)) for x in a])
    assert wrap_pi(math.pi) == math.pi and wrap_pi(-math.pi) == math.pi
    assert wrap_pi(np.float64(4.0)) == pytest.approx(4.0 - 2 * math.pi)


def _square(x: int) -> int:
    return x * x + _OFFSET


_OFFSET = 0


def _set_offset(k: int) -> None:
    global _OFFSET
    _OFFSET = k


@pytest.mark.integration
def test_process_map_equals_serial():
    items = list(range(12))
    with process_map(1, initializer=_set_offset, initargs=(3,)) as pmap:
        serial = list(pmap(_square, items))
    _set_offset(0)
    with process_map(2, len(items), _set_offset, (3,)) as pmap:
        parallel = list(pmap(_square, items))
    assert parallel == serial == [x * x + 3 for x in items]


def test_jobs_argument_and_hidden_alias(capsys):
    p = argparse.ArgumentParser()
    add_jobs_argument(p, "cells", hidden_aliases=("--workers",))
    assert p.parse_args([]).jobs is None
    assert p.parse_args(["--jobs", "3"]).jobs == 3
    assert p.parse_args(["--workers", "1"]).jobs == 1
    assert "--workers" not in p.format_help()
    with pytest.raises(SystemExit):
        p.parse_args(["--jobs", "0"])
    assert "must be >= 1" in capsys.readouterr().err
    assert n_jobs(None, 1) == 1 and n_jobs(5, 3) == 3 and n_jobs(100, 100) == 8


@pytest.mark.integration
def test_child_waits_for_lines_and_cleans_up():
    code = ("import sys, time\n"
            "print('starting'); time.sleep(0.2); print('READY now')\n"
            "print('to stderr', file=sys.stderr)\n"
            "for line in sys.stdin: print('echo ' + line.strip())\n")
    c = Child("t", [sys.executable, "-c", code], separate_stderr=True, stdin=True, keep=None)
    try:
        assert c.wait_line("ready", 10.0) == "READY now"
        c.send("hello")
        i, line = c.find_line("echo", 10.0)
        assert line == "echo hello" and i == 2
        assert c.find_line("echo", 0.2, since=i + 1) is None
        assert c.wait_line("to stderr", 10.0, stderr=True) == "to stderr"
        c.close_stdin()
        assert c.wait(10.0) == 0
    finally:
        c.stop()
    assert not c.alive() and "starting" in c.out() and c.err() == "to stderr"


@pytest.mark.integration
def test_child_stop_kills_a_child_that_ignores_sigterm():
    code = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up')\ntime.sleep(60)\n"
    c = Child("t", [sys.executable, "-c", code])
    assert c.wait_ready("up", 10.0)
    c.stop(timeout_s=0.3)
    assert not c.alive()
