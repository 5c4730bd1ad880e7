"""Run a real `mocap-bridge` process on loopback and talk to it over Zenoh (tests, bench).

`BridgeProcess` starts the console script from the same environment, waits for its ready line
and stops it with SIGINT (collecting the final statistics); `Collector` subscribes to the pose
keys and keeps every decoded message with its receive time.
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Optional

from rover_common.procs import Child
from rover_common.zenoh_session import (TRUTH_SCHEMA, ZenohEndpoints, encode, free_tcp_port,
                                        open_session, pose_key, truth_key)


def bridge_command() -> list[str]:
    exe = Path(sys.executable).with_name("mocap-bridge")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-m", "mocap_bridge.main"]


class BridgeProcess:
    """`with BridgeProcess(args) as b:` -> the bridge listens on `b.endpoint` (tcp loopback)."""

    def __init__(self, args: list[str], *, listen: bool = True, endpoint: Optional[str] = None,
                 stats_json: Optional[str] = None, ready_timeout_s: float = 20.0):
        self.port = free_tcp_port()
        self.endpoint = endpoint or f"tcp/127.0.0.1:{self.port}"
        self.args = list(args) + (["--zenoh-listen", self.endpoint] if listen
                                  else ["--zenoh-connect", self.endpoint])
        self.stats_json = stats_json
        if stats_json:
            self.args += ["--stats-json", stats_json]
        self.ready_timeout_s = ready_timeout_s
        self.child: Optional[Child] = None
        self.ready_line = ""
        self.returncode: Optional[int] = None

    @property
    def proc(self):
        return self.child.p if self.child else None

    @property
    def stdout_lines(self) -> list[str]:
        return list(self.child.lines) if self.child else []

    @property
    def stderr_text(self) -> str:
        return self.child.err() if self.child else ""

    def __enter__(self) -> "BridgeProcess":
        self.child = Child("mocap-bridge", bridge_command() + self.args, keep=None,
                           separate_stderr=True)
        line = self.child.wait_line("mocap-bridge ready", self.ready_timeout_s, start=True)
        if line is not None:
            self.ready_line = line.strip()
            return self
        self.stop()
        raise RuntimeError(f"mocap-bridge did not become ready: rc={self.returncode} "
                           f"stdout={self.child.out()!r} stderr={self.stderr_text[-2000:]!r}")

    def wait(self, timeout: float) -> int:
        self.returncode = self.child.wait(timeout)
        return self.returncode

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT (the bridge prints and writes its final statistics), SIGKILL after `timeout`."""
        if self.child is None:
            return -1
        self.returncode = self.child.stop(timeout, sig=signal.SIGINT)
        return self.returncode

    def stats(self) -> dict:
        return json.loads(Path(self.stats_json).read_text()) if self.stats_json else {}

    def __exit__(self, *exc) -> None:
        self.stop()


class Collector:
    """Subscribes to `rover/<name>/mocap/pose` for each name; `msgs[name]` = [(recv_mono, dict)]."""

    def __init__(self, session, names):
        self.msgs: dict[str, list] = {n: [] for n in names}
        self.raw_errors = 0
        self._subs = []
        self._cv = threading.Condition()
        for n in names:
            self._subs.append(session.declare_subscriber(pose_key(n), self._cb(n)))

    def _cb(self, name):
        lst = self.msgs[name]
        mono = time.monotonic

        def cb(sample):
            w = mono()
            try:
                obj = json.loads(sample.payload.to_bytes())
            except ValueError:
                self.raw_errors += 1
                return
            with self._cv:
                lst.append((w, obj))
                self._cv.notify_all()
        return cb

    def count(self, name=None) -> int:
        if name is None:
            return sum(len(v) for v in self.msgs.values())
        return len(self.msgs[name])

    def wait_for(self, pred, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cv:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.1))
        return True

    def wait_quiet(self, quiet_s: float = 0.5, timeout: float = 20.0) -> None:
        """Wait until nothing has arrived for `quiet_s` (or `timeout`)."""
        deadline = time.monotonic() + timeout
        last = -1
        while time.monotonic() < deadline:
            n = self.count()
            if n == last:
                return
            last = n
            time.sleep(quiet_s)

    def close(self):
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


def client_session(endpoint: str):
    """A peer session that connects to `endpoint` (the bridge listens)."""
    return open_session(ZenohEndpoints(connect=(endpoint,)))


def truth_payload(seq: int, t: float, x: float, y: float, yaw: float, **extra) -> bytes:
    obj = {"schema": TRUTH_SCHEMA, "seq": seq, "t": t, "x": x, "y": y, "yaw": yaw, "vx": 0.0,
           "vy": 0.0, "yaw_rate": 0.0, "steer": 0.0, "wheel_speed": 0.0}
    obj.update(extra)
    return encode(obj)


def wait_matched(publisher, timeout: float = 10.0) -> bool:
    """Wait until a publisher has at least one matching subscriber (zenoh matching status)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if publisher.matching_status.matching:
                return True
        except AttributeError:
            time.sleep(1.0)
            return True
        time.sleep(0.02)
    return False


def warm_up(pub, col: Collector, name: str, payload, timeout: float = 15.0,
            period_s: float = 0.01) -> int:
    """Put `payload(k)` (k = 0, 1, ...) on the truth publisher `pub` until `col` has a pose of
    `name`; -> how many warm-up frames were put.

    `wait_matched(pub)` shows only that the test's truth reaches the bridge; a pose arriving shows
    that the bridge's pose publisher reaches the collector too, so every later pose is delivered.
    The bridge counts the warm-up frames like any others: the caller adds the returned count to
    the totals it asserts and tells the warm-up poses from the rest (by their stamps or seq).
    """
    deadline = time.monotonic() + timeout
    k = 0
    while time.monotonic() < deadline:
        pub.put(payload(k))
        k += 1
        if col.wait_for(lambda: col.count(name) > 0, period_s):
            return k
    raise RuntimeError(f"no pose of {name!r} reached the collector within {timeout:g} s "
                       f"({k} warm-up frames put)")


__all__ = ["BridgeProcess", "Collector", "client_session", "truth_payload", "wait_matched",
           "warm_up", "truth_key", "pose_key"]
