"""Helpers for the rover-sitl integration tests: start the real process, connect pymavlink.

(No tests here; imported by the other tests/test_sitl_*.py files.)
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

from rover_common.procs import Child

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SITL = str(BIN / "rover-sitl")


LIVE: list = []
"""Every `SitlProc` started; `tests/conftest.py` kills those a test leaves running (one whose
assertion failed before it stopped the process)."""


class SitlProc:
    """A running `rover-sitl` (a `rover_common.procs.Child`); parses the ready line for the ports.
    `out`/`err` texts exclude the ready line."""

    def __init__(self, args: list[str], tmp_path: Path, params: str | None = None,
                 wipe: bool = True):
        self.params = params or str(tmp_path / "sitl.parm")
        cmd = [SITL, "--params", self.params] + (["--wipe"] if wipe else []) + list(args)
        if "--tcp" not in args and "--no-tcp" not in args:
            cmd += ["--tcp", "0"]
        self.child = Child("rover-sitl", cmd, keep=None, separate_stderr=True, cwd=ROOT)
        LIVE.append(self)
        self.proc = self.child.p
        first = self.child.wait_line("", 30.0)
        self.ready = (first or "") + "\n"
        if not self.ready.startswith("rover-sitl ready"):
            self.kill()
            raise RuntimeError(f"rover-sitl did not start: {self.ready!r} {self.child.err()}")
        self.fields = dict(kv.split("=", 1) for kv in self.ready.split()[2:] if "=" in kv)
        self.tcp = int(self.fields["tcp"]) if self.fields.get("tcp", "off") != "off" else None

    def connect(self, sysid: int = 255, compid: int = 190):
        from pymavlink import mavutil
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.tcp}", source_system=sysid,
                                       source_component=compid, autoreconnect=False)
        hb = m.wait_heartbeat(timeout=10)
        assert hb is not None, "no heartbeat"
        return m

    def alive(self) -> bool:
        return self.child.alive()

    def output(self) -> tuple[str, str]:
        """(stdout after the ready line, stderr) so far."""
        lines = list(self.child.lines)[1:]
        return "".join(ln + "\n" for ln in lines), "".join(ln + "\n" for ln in self.child.err_lines)

    def stop(self, timeout: float = 10.0, sig: int = signal.SIGTERM) -> tuple[int, str, str]:
        """`sig` (SIGTERM), SIGKILL after `timeout`; (exit code, stdout after ready, stderr)."""
        code = self.child.stop(timeout, sig=sig)
        return (code, *self.output())

    def kill(self) -> None:
        self.child.kill()
        self.child.stop(1.0)


def recv(m, types, timeout: float = 5.0, cond=None):
    """Next message of `types` (str or list) satisfying `cond`, or None after `timeout` s."""
    end = time.time() + timeout
    while time.time() < end:
        msg = m.recv_match(type=types, blocking=True, timeout=max(end - time.time(), 0.01))
        if msg is None:
            continue
        if cond is None or cond(msg):
            return msg
    return None


def command(m, cmd: int, *params, timeout: float = 5.0):
    """Send COMMAND_LONG to 1/1, return the COMMAND_ACK for it."""
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(1, 1, cmd, 0, *p)
    return recv(m, "COMMAND_ACK", timeout, lambda a: a.command == cmd)


def set_interval(m, msg_id: int, hz: float):
    from pymavlink import mavutil
    ack = command(m, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
    assert ack is not None and ack.result == 0, ack


def wait_boot_time(m, timeout=5.0):
    """A fresh sim time (s) via TIMESYNC: tc1 of the reply is boot ns at receipt."""
    ts1 = time.monotonic_ns()
    m.mav.timesync_send(0, ts1)
    r = recv(m, "TIMESYNC", timeout, lambda x: x.ts1 == ts1 and x.tc1 != 0)
    assert r is not None, "no TIMESYNC reply"
    return r.tc1 * 1e-9


def free_port() -> int:
    from rover_common.zenoh_session import free_tcp_port
    return free_tcp_port()


os.environ.setdefault("MAVLINK20", "1")
