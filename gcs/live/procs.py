"""Child-process orchestration for `demo`, the e2e tests and the benches: start the project's
console programs in their own process groups, wait for their ready lines, and always clean up
(SIGTERM to the group, then SIGKILL)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

ENTRY = {"rover-sitl": "sitl_rover.main", "mocap-bridge": "mocap_bridge.main", "rover-gcs": "gcs.cli"}


def command(prog: str, *args: str) -> list[str]:
    """argv that runs a console program with this interpreter (no PATH lookup needed)."""
    mod = ENTRY[prog]
    return [sys.executable, "-c", f"import sys; from {mod} import main; sys.exit(main())", *args]


class Child:
    """A child in its own session; stdout+stderr captured line by line (kept, optionally echoed,
    optionally written to a log file)."""

    def __init__(self, name: str, argv: list[str], log_path: Path | None = None, echo: bool = False,
                 env: dict | None = None, keep: int = 2000):
        self.name = name
        self.argv = argv
        self.lines: deque[str] = deque(maxlen=keep)
        self.echo = echo
        self._log = open(log_path, "w", encoding="utf-8") if log_path else None
        self._ready = threading.Event()
        self._ready_pat: str | None = None
        e = dict(os.environ)
        e.setdefault("PYTHONUNBUFFERED", "1")
        e["PYTHONUNBUFFERED"] = "1"
        if env:
            e.update(env)
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  bufsize=1, start_new_session=True, env=e)
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            if self._log:
                try:
                    self._log.write(line + "\n")
                    self._log.flush()
                except ValueError:
                    pass
            if self.echo:
                print(f"[{self.name}] {line}", flush=True)
            if self._ready_pat is not None and self._ready_pat in line.lower():
                self._ready.set()

    def wait_ready(self, pattern: str = "ready", timeout_s: float = 30.0) -> bool:
        """Wait for a line containing `pattern` (case-insensitive); False if the child died or
        the timeout passed."""
        self._ready_pat = pattern.lower()
        if any(self._ready_pat in ln.lower() for ln in list(self.lines)):
            return True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._ready.wait(0.05):
                return True
            if self.p.poll() is not None:
                time.sleep(0.1)  # let the pump read the last lines
                return self._ready.is_set()
        return False

    def alive(self) -> bool:
        return self.p.poll() is None

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM the process group, SIGKILL after `timeout_s`; returns the exit code."""
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                try:
                    self.p.wait(5.0)
                except subprocess.TimeoutExpired:
                    pass
        else:
            self.signal(signal.SIGKILL)   # stragglers left in the group
        self._t.join(1.0)
        if self._log:
            self._log.close()
            self._log = None
        return self.p.returncode

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        try:
            self.p.wait(5.0)
        except subprocess.TimeoutExpired:
            pass

    def tail(self, n: int = 20) -> str:
        return "\n".join(list(self.lines)[-n:])


class Children:
    """Context manager owning several children; stops them in reverse order on exit."""

    def __init__(self):
        self.items: list[Child] = []

    def add(self, c: Child) -> Child:
        self.items.append(c)
        return c

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop_all()

    def stop_all(self) -> None:
        for c in reversed(self.items):
            c.stop()
