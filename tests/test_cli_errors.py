"""Every CLI error is one line and exit 2, never a traceback: every numeric flag of every command
rejects NaN, infinities and garbage at parse time, and bad files (non-UTF-8, a directory, too
few rows, a 1e9 s gap, NaN stamps) get a specific message."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import cli
from rover_common.pose_log import write_pose_log


def _parsers():
    """(prog, parser) of every rover-gcs command and benchmark, rover-sitl and mocap-bridge."""
    from rover_common.cli import ArgumentParser

    out = []
    for table in (cli.COMMANDS, cli.BENCHES):
        for name in table:
            mod = cli._load(table, name)
            p = ArgumentParser(prog=f"rover-gcs {name}")
            p.add_argument("--json")
            mod.add_arguments(p)
            out.append((f"{'bench ' if table is cli.BENCHES else ''}{name}", p))
    from mocap_bridge.main import build_parser as bridge_parser
    from sitl_rover.main import build_parser as sitl_parser

    out += [("rover-sitl", sitl_parser()), ("mocap-bridge", bridge_parser())]
    return out


PARSERS = _parsers()


def _numeric_actions(p: argparse.ArgumentParser):
    for a in p._actions:
        if a.option_strings and a.type is not None and a.help != argparse.SUPPRESS:
            try:
                a.type("1")
            except (argparse.ArgumentTypeError, ValueError, TypeError):
                continue   # not a number type (HOST:PORT, lists, ...)
            except Exception:
                continue
            yield a


def test_no_numeric_flag_uses_bare_float_or_int():
    bare = [(prog, a.option_strings[0]) for prog, p in PARSERS for a in _numeric_actions(p)
            if a.type in (float, int)]
    assert not bare, bare


@pytest.mark.parametrize("prog,parser", PARSERS, ids=[p for p, _ in PARSERS])
def test_every_numeric_flag_rejects_nan_inf_and_garbage(prog, parser, capsys):
    for a in _numeric_actions(parser):
        for bad in ("nan", "inf", "-inf", "1e400", "abc", ""):
            nargs = a.nargs if isinstance(a.nargs, int) else 1
            v = a.type
            try:
                r = v(bad)
            except (argparse.ArgumentTypeError, ValueError):
                continue
            assert isinstance(r, (int, float)) and math.isfinite(r), (prog, a.option_strings[0], bad, r)
            del nargs


def _run(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@settings(max_examples=30, deadline=None)
@given(cmd=st.sampled_from([["datasets", "--trials"], ["datasets", "--steps"], ["sysid", "x.csv", "--segment-s"],
                            ["diagnose", "x.csv", "--horizon"], ["bench", "speed", "--repeats"],
                            ["run", "--master", "none", "--dry-run", "--mocap-timeout-s"],
                            ["run", "--master", "none", "--dry-run", "--speedup"],
                            ["demo", "--truth-hz"], ["demo", "--duration-s"], ["check", "--master", "none", "--listen-s"]]),
       val=st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e400", "0", "-1", "99999999999", "x", "1e-400"]),
                     st.text(max_size=6)))
def test_flag_values_fuzzed_give_one_line_or_run(cmd, val):
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = None
            parser = dict(PARSERS)[" ".join(cmd[:2]) if cmd[0] == "bench" else cmd[0]]
            parser.parse_args(cmd[2 if cmd[0] == "bench" else 1:] + [val])
        except SystemExit as e:
            code = e.code
    if code is not None:
        assert code == 2
        assert len(err.getvalue().strip().splitlines()) == 1 and "Traceback" not in err.getvalue()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    n = 300
    t = np.arange(n) * 0.02
    pose = np.stack([np.arange(n) * 0.01, np.zeros(n), np.zeros(n)], 1)
    u = np.full((n, 2), 1500.0)
    gap = t.copy()
    gap[150:] += 1e9
    write_pose_log(d / "gap.csv", gap, pose, u)
    write_pose_log(d / "few.csv", t[:4], pose[:4], u[:4])
    (d / "latin1.csv").write_bytes("t,x,y,yaw,steer_pwm,throttle_pwm\n0,1,2,3,1500,1500\n\xe9\xff,1\n".encode("latin-1"))
    (d / "empty.csv").write_text("")
    (d / "junk.csv").write_text("this is not a log\n\x00\x01\n")
    (d / "dart_nan.csv").write_text("vicon time,vicon x,vicon y,vicon yaw,steering,throttle,safety_value\n"
                                    "nan,0,0,0,0,0,1\n1000.00,0,0,0,0,0,1\n1000.01,0.1,0,0,0,0.2,1\n"
                                    ",0,0,0,0,0,1\ninf,0,0,0,0,0,1\n1000.02,0.2,0,0,0,0.2,1\n")
    (d / "sub").mkdir()
    return d


BAD_FILE_CASES = [
    ("sysid", "{d}/sub"), ("sysid", "{d}/latin1.csv"), ("sysid", "{d}/few.csv"), ("sysid", "{d}/gap.csv"),
    ("sysid", "{d}/missing.csv"), ("sysid", "{d}/empty.csv"), ("sysid", "{d}/junk.csv"),
    ("diagnose", "{d}/sub"), ("diagnose", "{d}/latin1.csv"), ("diagnose", "{d}/few.csv"),
    ("diagnose", "{d}/gap.csv"), ("diagnose", "{d}/junk.csv"),
    ("simulate", "{d}/sub"), ("simulate", "{d}/latin1.csv"), ("simulate", "{d}/gap.csv"),
    ("simulate", "{d}/junk.csv"),
    ("import", "{d}/sub"), ("import", "{d}/latin1.csv"), ("import", "{d}/junk.csv"), ("import", "{d}/empty.csv"),
]


@pytest.mark.parametrize("cmd,path", BAD_FILE_CASES, ids=[f"{c}-{p.split('/')[-1]}" for c, p in BAD_FILE_CASES])
def test_bad_files_are_one_line_exit_2(files, cmd, path, capsys, tmp_path):
    p = path.format(d=files)
    argv = {"sysid": ["sysid", p], "diagnose": ["diagnose", p],
            "simulate": ["simulate", p, "-o", str(tmp_path / "o.csv")],
            "import": ["import", "dart", p, "-o", str(tmp_path / "o.csv")]}[cmd]
    code, out, err = _run(argv, capsys)
    assert code == 2, (out, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err


def test_sysid_segment_zero_is_refused(files, capsys):
    code, _, err = _run(["sysid", str(files / "few.csv"), "--segment-s", "0"], capsys)
    assert code == 2 and "--segment-s" in err and len(err.strip().splitlines()) == 1


def test_unknown_filter_lists_the_names(capsys):
    code, _, err = _run(["run", "--master", "none", "--dry-run", "--filter", "kalman"], capsys)
    assert code == 2 and "ekf_b_adp" in err and len(err.strip().splitlines()) == 1


def test_sitl_tcp_port_out_of_range(capsys):
    from sitl_rover.main import build_parser

    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--tcp", "99999"])
    assert e.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_import_dart_drops_nan_stamps(files, tmp_path, capsys):
    out = tmp_path / "o.csv"
    code, text, err = _run(["import", "dart", str(files / "dart_nan.csv"), "-o", str(out), "--json",
                            str(tmp_path / "s.json")], capsys)
    assert code == 0, err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["rows"] == 3 and s["dropped_rows"] == 3 and "dropped 3 rows" in text
    from rover_common.pose_log import read_pose_log

    log = read_pose_log(out)
    assert np.isfinite(log.t).all() and log.t.size == 3


cell = st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e400", "", "x", "1e308", "-0", "0x10"]),
                 st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10 ** 6, 10 ** 6).map(str),
                 st.text(max_size=5))
log_text = st.tuples(st.sampled_from(["t,x,y,yaw,steer_pwm,throttle_pwm", "t,x,y,yaw,steer_cmd,throttle_cmd",
                                      "vicon time,vicon x,vicon y,vicon yaw,steering,throttle,safety_value",
                                      "t,x", ""]),
                     st.lists(st.lists(cell, min_size=2, max_size=7), max_size=8))


@settings(max_examples=int(__import__("os").environ.get("FUZZ_EXAMPLES", "40")), deadline=None)
@given(data=log_text, cmd=st.sampled_from(["sysid", "diagnose", "simulate", "import"]),
       raw=st.booleans(), junk=st.binary(max_size=64))
def test_fuzzed_files_never_traceback(tmp_path_factory, data, cmd, raw, junk):
    import contextlib
    import io

    d = tmp_path_factory.mktemp("ff")
    f = d / "in.csv"
    header, rows = data
    if raw:
        f.write_bytes(junk)
    else:
        f.write_text(header + "\n" + "\n".join(",".join(r) for r in rows) + "\n", encoding="utf-8",
                     errors="replace")
    argv = {"sysid": ["sysid", str(f)], "diagnose": ["diagnose", str(f)],
            "simulate": ["simulate", str(f), "-o", str(d / "o.csv")],
            "import": ["import", "dart", str(f), "-o", str(d / "o.csv")]}[cmd]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(argv)
        except SystemExit as e:
            code = e.code
    text = err.getvalue()
    assert "Traceback" not in text
    assert code in (0, 2), (code, text)
    if code == 2:
        assert len([ln for ln in text.strip().splitlines() if ln.strip()]) == 1, text


@pytest.mark.integration
def test_check_exits_after_a_connection_error_with_zenoh():
    """`check` with a zenoh endpoint and a MAVLink connection that fails: exit 1, no hang (its
    zenoh session's threads would otherwise keep the process alive)."""
    import subprocess
    import sys

    from rover_common.zenoh_session import free_tcp_port

    p = subprocess.run([sys.executable, "-m", "gcs.cli", "check", "--master", f"tcp:127.0.0.1:{free_tcp_port()}",
                        "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout-s", "1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
