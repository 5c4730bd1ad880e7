"""The one subprocess wrapper: start a program in its own process group, read its output line by
line on a thread, wait for a line with a deadline, and always clean up (a signal to the group,
then SIGKILL).

`demo`, the live benches, the bridge harness and the tests all start their children with
`Child`, so a ready line is awaited the same way everywhere (poll with a deadline, never a
blind sleep) and no child outlives its owner (`tests/test_common_helpers.py`).
"""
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
    """A child in its own session. Its stdout (and stderr, unless `separate_stderr`) is kept line
    by line in `lines` (the last `keep`; None keeps all), optionally echoed and written to a log
    file; with `separate_stderr` stderr goes to `err_lines`. `stdin=True` opens a pipe for
    `send`."""

    def __init__(self, name: str, argv: list[str], log_path: Path | None = None, echo: bool = False,
                 env: dict | None = None, keep: int | None = 2000, *, separate_stderr: bool = False,
                 stdin: bool = False, cwd: str | Path | None = None):
        self.name = name
        self.argv = argv
        self.lines: deque[str] = deque(maxlen=keep)
        self.err_lines: deque[str] = deque(maxlen=keep)
        self.echo = echo
        self._log = open(log_path, "w", encoding="utf-8") if log_path else None
        self._cv = threading.Condition()
        e = dict(os.environ)
        e["PYTHONUNBUFFERED"] = "1"
        if env:
            e.update(env)
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE if separate_stderr else subprocess.STDOUT,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  text=True, bufsize=1, start_new_session=True, env=e,
                                  cwd=None if cwd is None else str(cwd))
        self._threads = [threading.Thread(target=self._pump, args=(self.p.stdout, self.lines, True),
                                          daemon=True)]
        if separate_stderr:
            self._threads.append(threading.Thread(target=self._pump,
                                                  args=(self.p.stderr, self.err_lines, False),
                                                  daemon=True))
        self._open = len(self._threads)
        for t in self._threads:
            t.start()

    def _pump(self, stream, into: deque, is_stdout: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            with self._cv:
                into.append(line)
                self._cv.notify_all()
            if is_stdout and self._log:
                try:
                    self._log.write(line + "\n")
                    self._log.flush()
                except ValueError:
                    pass
            if self.echo:
                print(f"[{self.name}] {line}", flush=True)
        with self._cv:
            self._open -= 1
            self._cv.notify_all()

    def find_line(self, pattern: str, timeout_s: float = 30.0, *, since: int = 0,
                  stderr: bool = False, start: bool = False) -> tuple[int, str] | None:
        """(index, line) of the first line from index `since` on that contains `pattern`
        (case-insensitive; at the line's start if `start`), waiting up to `timeout_s`; None if
        the timeout passed or the output ended without it. Indices are stable with keep=None."""
        pat = pattern.lower()
        src = self.err_lines if stderr else self.lines
        deadline = time.monotonic() + timeout_s
        i = since
        with self._cv:
            while True:
                while i < len(src):
                    low = src[i].lower()
                    if low.startswith(pat) if start else pat in low:
                        return i, src[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self._open == 0:
                    return None
                self._cv.wait(min(left, 0.1))

    def wait_line(self, pattern: str, timeout_s: float = 30.0, *, stderr: bool = False,
                  start: bool = False) -> str | None:
        """The first line containing `pattern` (see `find_line`), or None."""
        hit = self.find_line(pattern, timeout_s, stderr=stderr, start=start)
        return None if hit is None else hit[1]

    def wait_ready(self, pattern: str = "ready", timeout_s: float = 30.0) -> bool:
        """Wait for a line containing `pattern` (case-insensitive); False if the child died or
        the timeout passed."""
        return self.wait_line(pattern, timeout_s) is not None

    def send(self, line: str) -> None:
        """Write one line to the child's stdin (`stdin=True`)."""
        assert self.p.stdin is not None, "started without stdin=True"
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def close_stdin(self) -> None:
        if self.p.stdin is not None:
            try:
                self.p.stdin.close()
            except OSError:
                pass

    def alive(self) -> bool:
        return self.p.poll() is None

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self, timeout_s: float) -> int:
        """Wait for the exit and for the output to be read; returns the exit code (raises
        subprocess.TimeoutExpired)."""
        rc = self.p.wait(timeout_s)
        for t in self._threads:
            t.join(2.0)
        return rc

    def stop(self, timeout_s: float = 5.0, sig: int | None = None) -> int | None:
        """`sig` (default SIGTERM) to the process group, SIGKILL after `timeout_s`; returns the
        exit code."""
        if self.p.poll() is None:
            self.signal(signal.SIGTERM if sig is None else sig)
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
        for t in self._threads:
            t.join(1.0)
        self.close_stdin()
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

    def out(self) -> str:
        """The kept stdout lines as one text."""
        with self._cv:
            return "\n".join(self.lines)

    def err(self) -> str:
        """The kept stderr lines as one text (`separate_stderr`)."""
        with self._cv:
            return "\n".join(self.err_lines)

    def tail(self, n: int = 20) -> str:
        with self._cv:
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
