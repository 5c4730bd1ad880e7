"""Process behaviour: MAVLink1 input accepted, SIGINT exits 0 with a summary, --duration ends the
run, bad flags are clear errors, and the benchmark entry points run (no speed assertions)."""
from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import time

import pytest
from pymavlink.dialects.v10 import ardupilotmega as mav1

from test_sitl_support import SITL, SitlProc

pytestmark = pytest.mark.integration


def test_mavlink1_command_gets_ack(tmp_path):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        sock = socket.create_connection(("127.0.0.1", s.tcp), timeout=5)
        tx = mav1.MAVLink(None, srcSystem=255, srcComponent=190)
        sock.sendall(tx.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0).pack(tx))
        rx = mav1.MAVLink(None)
        rx.robust_parsing = True
        ack = None
        end = time.time() + 5
        while time.time() < end and ack is None:
            data = sock.recv(65536)
            # replies are MAVLink2; the v1 codec of pymavlink parses both
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK" and m.command == 176:
                    ack = m
        sock.close()
        assert ack is not None and ack.result == 0
    finally:
        code, out, err = s.stop()
    assert code == 0 and "mode=HOLD" in out, out + err


def test_sigint_exits_cleanly_with_summary(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "3"], tmp_path)
    s.connect().close()   # interrupted while it runs: it has served a client a HEARTBEAT
    code, out, err = s.stop(sig=signal.SIGINT)
    assert code == 0, err
    assert out.startswith("rover-sitl exit ") and "Traceback" not in err


def test_duration_ends_run(tmp_path):
    r = subprocess.run([SITL, "--no-zenoh", "--tcp", "0", "--speedup", "50", "--duration", "5",
                        "--params", str(tmp_path / "p.parm")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("rover-sitl ready") and "sim_s=5.000" in lines[-1]


@pytest.mark.parametrize("flags, text", [
    (["--speedup", "0"], "argument --speedup: must be >= 0.01"),
    (["--udp-out", "nohostport"], "expected HOST:PORT"),
    (["--vehicle", "no_such_profile"], "no_such_profile"),
])
def test_bad_flags_are_clear_errors(tmp_path, flags, text):
    r = subprocess.run([SITL, "--no-zenoh", "--tcp", "0", "--params", str(tmp_path / "p.parm")]
                       + flags, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_port_in_use_is_a_clear_error(tmp_path):
    s = SitlProc(["--no-zenoh"], tmp_path)
    try:
        r = subprocess.run([SITL, "--no-zenoh", "--tcp", str(s.tcp), "--params",
                            str(tmp_path / "q.parm")], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and "cannot open MAVLink sockets" in r.stderr
    finally:
        assert s.stop()[0] == 0


def test_bench_entry_points_run(capsys):
    from sitl_rover import bench
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--duration", "2", "--paced-speedup", "40"])
    assert bench.run(args) == 0
    out = capsys.readouterr().out
    assert "simulated s per wall s with default telemetry" in out
    assert "paced --speedup 40" in out
    r = subprocess.run([SITL, "--bench", "--duration", "1", "--no-zenoh", "--paced-speedup", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "x real time" in r.stdout, r.stderr


def test_scripted_runs_are_deterministic_at_any_speedup(tmp_path):
    from rover_common.pose_log import read_pose_log
    script = tmp_path / "cmds.csv"
    script.write_text("t,steer_pwm,throttle_pwm\n0.5,1500,1650\n2.0,1750,1650\n4.0,1300,1600\n")
    logs = []
    for k in ("20", "80"):
        log = tmp_path / f"truth_{k}.csv"
        r = subprocess.run([SITL, "--no-tcp", "--no-zenoh", "--params", str(tmp_path / "p.parm"),
                            "--script", str(script), "--truth-log", str(log), "--duration", "6",
                            "--speedup", k, "--seed", "7"], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stderr
        logs.append(log.read_text())
    assert logs[0] == logs[1]  # lockstep: wall timing does not enter the trajectory
    pl = read_pose_log(tmp_path / "truth_20.csv")
    assert len(pl) == 721 and pl.t[-1] == pytest.approx(6.0)
    assert pl.x[-1] > 1.0  # drove east
    i2, i4 = int(2.0 * 120), int(4.0 * 120)
    assert pl.yaw[i4] < pl.yaw[i2] - 0.1  # steering above trim turned right (ENU yaw down)


def test_bad_script_is_a_clear_error(tmp_path):
    script = tmp_path / "cmds.csv"
    script.write_text("t,steer_pwm,throttle_pwm\n0.5,1500,1650\n0.2,abc,1650\n")
    r = subprocess.run([SITL, "--no-tcp", "--no-zenoh", "--script", str(script), "--params",
                        str(tmp_path / "p.parm")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and f"{script}:3: expected numbers" in r.stderr, r.stderr
