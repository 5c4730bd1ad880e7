"""Command-line conventions (rover_common.cli): validated numbers, hidden unit-less aliases,
`--master` for the MAVLink connection and `--vehicle` for the model profile."""
from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from rover_common.cli import HelpFormatter, add_flag, finite_float, int_range


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t", formatter_class=HelpFormatter)
    add_flag(p, "--timeout-s", "--timeout", dest="timeout", type=finite_float(0.05, 10.0), default=1.0,
             help="silence limit (s)")
    p.add_argument("--count", type=int_range(1, 9), default=3, help="how many")
    return p


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "1e400", "0.01", "11", "abc", ""])
def test_bad_numbers_are_parse_errors(text, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--timeout-s", text])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--timeout-s" in err


def test_alias_sets_the_same_destination_and_is_hidden():
    p = _parser()
    assert p.parse_args(["--timeout", "2"]).timeout == 2.0
    assert p.parse_args(["--timeout-s", "3"]).timeout == 3.0
    assert p.parse_args([]).timeout == 1.0
    h = p.format_help()
    assert "--timeout-s" in h and "--timeout " not in h.replace("--timeout-s", "")
    assert "(default: 1.0)" in h and "(default: 3)" in h


@pytest.mark.parametrize("text", ["0", "10", "1.5", "x"])
def test_int_range_rejects(text):
    with pytest.raises(SystemExit):
        _parser().parse_args(["--count", text])


@pytest.mark.parametrize("argv", [
    ["rover-gcs", "run", "--master", "none", "--dry-run", "--mocap-timeout-s", "nan"],
    ["rover-gcs", "run", "--master", "none", "--dry-run", "--duration-s", "inf"],
    ["rover-gcs", "demo", "--speedup", "nan"],
    ["rover-gcs", "check", "--master", "tcp:127.0.0.1:1", "--listen-s", "-1"],
    ["rover-sitl", "--speedup", "nan"],
    ["rover-sitl", "--start", "nan,0,0"],
    ["rover-sitl", "--truth-hz", "nan"],
    ["rover-sitl", "--tcp", "99999"],
    ["rover-sitl", "--duration-s", "nan"],
    ["mocap-bridge", "--rate-hz", "inf"],
])
def test_processes_reject_non_finite_flags(argv):
    mod = {"rover-gcs": "gcs.cli", "rover-sitl": "sitl_rover.main", "mocap-bridge": "mocap_bridge.main"}[argv[0]]
    r = subprocess.run([sys.executable, "-c", f"import sys; from {mod} import main; sys.exit(main(sys.argv[1:]))",
                        *argv[1:]], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) <= 3
