"""MAVProxy (a real third-party GCS) drives rover-sitl through its stdin: it detects a rover,
downloads every parameter (after the MAVFTP NAK), `mode MANUAL`, `arm throttle`, `rc` drives."""
from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import pytest

from rover_common.procs import Child
from test_sitl_support import SitlProc, recv

pytestmark = pytest.mark.integration
MAVPROXY = str(Path(sys.executable).parent / "mavproxy.py")


class MavProxy:
    """MAVProxy on stdin/stdout; `expect` waits for the next line containing a text."""

    def __init__(self, port: int, cwd: Path, extra: tuple[str, ...] = ("--streamrate=4",),
                 stdin: bool = True):
        self.child = Child("mavproxy", [sys.executable, MAVPROXY, f"--master=tcp:127.0.0.1:{port}",
                                        "--no-state", *extra], keep=None, stdin=stdin, cwd=cwd)
        self.pos = 0

    def expect(self, text: str, timeout: float = 20.0) -> str:
        """The next line (after the last one expected) containing `text`, polled until
        `timeout` s; an AssertionError with the output otherwise."""
        hit = self.child.find_line(text, timeout, since=self.pos)
        if hit is None:
            raise AssertionError(f"MAVProxy never printed {text!r}; output:\n" + self.child.out())
        self.pos = hit[0] + 1
        return hit[1]

    def cmd(self, line: str) -> None:
        self.child.send(line)

    def close(self) -> None:
        self.child.close_stdin()
        self.child.stop(10.0)


def test_mavproxy_params_mode_arm_and_rc(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    mp = MavProxy(s.tcp, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1")
        line = mp.expect("parameters", timeout=30)  # "Received 307 parameters"
        n = int(line.split("Received")[1].split()[0])
        watcher = s.connect(sysid=250)
        watcher.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        assert recv(watcher, "PARAM_VALUE", 5, lambda p: p.param_id == "SYSID_MYGCS") \
            .param_count == n
        mp.cmd("mode HOLD")
        mp.expect("DO_SET_MODE: ACCEPTED")
        assert recv(watcher, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1
                    and h.custom_mode == 4)
        mp.cmd("mode MANUAL")
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.cmd("arm throttle")
        mp.expect("Throttle armed")
        assert recv(watcher, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1
                    and h.base_mode == 193)
        mp.cmd("rc 3 1650")
        mp.cmd("rc 1 1700")
        rc = recv(watcher, "RC_CHANNELS", 10, lambda r: r.chan3_raw == 1650 and r.chan1_raw == 1700)
        assert rc is not None  # MAVProxy's overrides (sysid 255) are obeyed
        g0 = recv(watcher, "GLOBAL_POSITION_INT", 5)
        g1 = recv(watcher, "GLOBAL_POSITION_INT", 10,
                  lambda g: g.time_boot_ms > g0.time_boot_ms + 3000)
        assert (g1.lat, g1.lon) != (g0.lat, g0.lon)
        mp.cmd("rc 3 1500")
        mp.cmd("rc 1 1500")
        mp.cmd("disarm")
        mp.expect("Throttle disarmed")
        watcher.close()
    finally:
        mp.close()
        code, out, err = s.stop()
    assert code == 0 and "handler_errors=0" in out, out + err


ARMED = re.compile(r"\bThrottle armed\b|(?<!DIS)\bARMED\b")


def _armed_line(mp: MavProxy, timeout_s: float) -> str | None:
    """MAVProxy's next arming line ("Throttle armed" or "ARMED", not "DISARMED"), polled."""
    deadline = time.monotonic() + timeout_s
    since = 0
    while True:
        hit = mp.child.find_line("armed", max(0.0, deadline - time.monotonic()), since=since)
        if hit is None:
            return None
        if ARMED.search(hit[1]):
            return hit[1]
        since = hit[0] + 1


def test_mavproxy_non_interactive_cmd(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    mp = MavProxy(s.tcp, tmp_path, ("--non-interactive", "--cmd", "mode MANUAL; arm throttle"),
                  stdin=False)
    try:
        watcher = s.connect(sysid=250)
        hb = recv(watcher, "HEARTBEAT", 30, lambda h: h.get_srcSystem() == 1
                  and h.base_mode == 193 and h.custom_mode == 0)
        watcher.close()
        assert hb is not None, mp.child.out()  # MANUAL and armed, driven by MAVProxy's --cmd
        # MAVProxy prints its arming line when it sees the armed heartbeat, which may be after
        # ours: wait for it
        armed = _armed_line(mp, 20.0)
        assert armed is not None, mp.child.out()
    finally:
        mp.close()
        code, sout, err = s.stop()
    assert code == 0 and "handler_errors=0" in sout, sout + err
