"""MAVProxy (a real third-party GCS) drives rover-sitl through its stdin: it detects a rover,
downloads every parameter (after the MAVFTP NAK), `mode MANUAL`, `arm throttle`, `rc` drives."""
from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from test_sitl_support import SitlProc, recv

pytestmark = pytest.mark.integration
MAVPROXY = str(Path(sys.executable).parent / "mavproxy.py")


class MavProxy:
    def __init__(self, port: int, cwd: Path):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, MAVPROXY, f"--master=tcp:127.0.0.1:{port}", "--no-state",
             "--streamrate=4"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, cwd=str(cwd), env=env)
        self.lines: queue.Queue = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._reader, daemon=True).start()

    def _reader(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, text: str, timeout: float = 20.0) -> str:
        end = time.time() + timeout
        while time.time() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.log.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; output:\n" + "\n".join(self.log))

    def cmd(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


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


def test_mavproxy_non_interactive_cmd(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    mp = subprocess.Popen([sys.executable, MAVPROXY, f"--master=tcp:127.0.0.1:{s.tcp}",
                           "--no-state", "--non-interactive", "--cmd", "mode MANUAL; arm throttle"],
                          stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, cwd=str(tmp_path), env=env)
    try:
        watcher = s.connect(sysid=250)
        hb = recv(watcher, "HEARTBEAT", 30, lambda h: h.get_srcSystem() == 1
                  and h.base_mode == 193 and h.custom_mode == 0)
        watcher.close()
    finally:
        mp.terminate()
        try:
            out, _ = mp.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            mp.kill()
            out, _ = mp.communicate()
        code, sout, err = s.stop()
    assert hb is not None, out  # MANUAL and armed, driven by MAVProxy's --cmd
    assert "Throttle armed" in out or "ARMED" in out, out
    assert code == 0 and "handler_errors=0" in sout, sout + err
