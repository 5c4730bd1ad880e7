"""Hostile Zenoh input into a real `rover-gcs run` (`--master none --dry-run`) over loopback:
property-based payloads, a future stamp, a second publisher, and a flood of 1 MiB payloads with
the mocap going silent in the middle of it. Each asserts no traceback, counted rejections, a
summary that tells the truth, and the hold when the rover must stop."""
from __future__ import annotations

import json
import threading
import time

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rover_common.procs import Child, command
from gcs.paths import make_path
from rover_common.zenoh_session import POSE_SCHEMA, ZenohEndpoints, encode, free_tcp_port, open_session, pose_key

pytestmark = pytest.mark.integration


def _rss_peak_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


class GcsRun:
    """A GCS process subscribed to `rover/r1/mocap/pose` of a session this test publishes on."""

    def __init__(self, tmp_path, duration_s: float, *extra: str):
        self.port = free_tcp_port()
        self.gcs_port = free_tcp_port()   # other peers (intruders) connect to the GCS directly
        self.zs = open_session(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{self.port}",)))
        self.pub = self.zs.declare_publisher(pose_key("r1"))
        self.out = tmp_path / "res.json"
        self.gcs = Child("gcs", command("rover-gcs", "run", "--master", "none", "--dry-run", "--name", "r1",
                                        "--zenoh-connect", f"tcp/127.0.0.1:{self.port}",
                                        "--zenoh-listen", f"tcp/127.0.0.1:{self.gcs_port}",
                                        "--duration-s", str(duration_s), "--run-dir", str(tmp_path / "run"),
                                        "--json", str(self.out), "--no-plots", *extra))
        self.x0, self.y0, self.yaw0 = make_path("sine").start_pose()
        self.t = 0.0
        self.seq = 0
        self.peak_mb = 0.0

    def genuine(self, dt: float = 0.05, src: str | None = None, **over) -> None:
        self.seq += 1
        self.t += dt
        f = {"schema": POSE_SCHEMA, "seq": self.seq, "t": self.t, "t_capture": None, "x": self.x0,
             "y": self.y0, "z": 0.0, "yaw": self.yaw0, "valid": True}
        if src is not None:
            f["src"] = src
        f.update(over)
        self.pub.put(encode(f))

    def alive(self) -> bool:
        self.peak_mb = max(self.peak_mb, _rss_peak_mb(self.gcs.p.pid))
        return self.gcs.alive()

    def finish(self, timeout_s: float = 30.0) -> tuple[int, dict, str]:
        try:
            self.gcs.p.wait(timeout_s)
        finally:
            self.gcs.stop()
            self.zs.close()
        text = self.gcs.tail()
        return self.gcs.p.returncode, json.loads(self.out.read_text()), text


def _wait_subscribed(run: GcsRun, timeout_s: float = 20.0) -> None:
    """Publish at-rest frames until the GCS has initialised its filter (it logs the line)."""
    end = time.monotonic() + timeout_s
    log = run.out.parent / "run" / "events.log"
    while time.monotonic() < end and run.alive():
        run.genuine()
        if log.exists() and "initialised" in log.read_text(errors="replace"):
            return
        time.sleep(0.02)
    raise AssertionError("the GCS did not initialise: " + run.gcs.tail())


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10 ** 30), 10 ** 30) | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12)
hostile = st.one_of(
    st.binary(max_size=200),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.fixed_dictionaries({"schema": st.just(POSE_SCHEMA)},
                          optional={"t": json_values, "seq": json_values, "x": json_values, "y": json_values,
                                    "yaw": json_values, "valid": json_values, "src": json_values}
                          ).map(lambda d: json.dumps(d).encode()),
    st.sampled_from([b'{"schema":"rover.pose/1","t":1e400}', b"[" * 100_000,
                     b'{"schema":"rover.pose/1","t":' + b"9" * 5000 + b"}",
                     b'{"schema":"rover.pose/1","t":1,"seq":"abc"}', b'{"schema":"rover.pose/1","t":NaN}',
                     b'{"schema":"rover.pose/1","t":1,"x":1e155,"y":0,"yaw":0}']))


@settings(max_examples=1, deadline=None, phases=[Phase.generate],
          suppress_health_check=list(HealthCheck))
@given(batch=st.lists(hostile, min_size=150, max_size=150))
def test_property_payloads_never_crash_the_gcs(tmp_path_factory, batch):
    tmp_path = tmp_path_factory.mktemp("fuzz")
    run = GcsRun(tmp_path, 4.0)
    _wait_subscribed(run)
    for p in batch:
        run.genuine()
        run.pub.put(p)
        time.sleep(0.01)
    end = time.monotonic() + 30
    while run.alive() and time.monotonic() < end:
        run.genuine()
        time.sleep(0.02)
    code, s, text = run.finish()
    assert "Traceback" not in text
    assert code in (0, 4), text
    assert s["mocap_rejected"] >= 1 and sum(s["mocap_rejected_by_reason"].values()) >= 1
    if code == 4:   # hostile frames that parse interleave with the stream: a held, honest end
        assert s["mocap_conflict"] and s["hold_events"] >= 1 and s["ok"] is False
    else:
        assert s["exit_reason"] == "duration reached" and s["ok"] is True


def test_future_stamp_neither_ends_the_run_nor_locks_frames_out(tmp_path):
    run = GcsRun(tmp_path, 3.0)
    _wait_subscribed(run)
    t_start = time.monotonic()
    for _ in range(20):
        run.genuine()
        time.sleep(0.05)
    run.pub.put(encode({"schema": POSE_SCHEMA, "seq": 10 ** 6, "t": run.t + 1e6, "x": run.x0, "y": run.y0,
                        "yaw": run.yaw0, "valid": True}))
    end = time.monotonic() + 30
    while run.alive() and time.monotonic() < end:
        run.genuine()
        time.sleep(0.05)
    wall = time.monotonic() - t_start
    code, s, text = run.finish()
    assert code == 0, text
    assert s["exit_reason"] == "duration reached" and s["ok"]
    assert s["mocap_rejected_by_reason"].get("future") == 1
    assert wall >= 2.5 and 2.5 <= s["duration_s"] <= 3.5     # ended by genuine stamps, not the forged one


def test_second_publisher_holds_the_rover(tmp_path):
    run = GcsRun(tmp_path, 20.0)
    _wait_subscribed(run)
    for _ in range(20):
        run.genuine(src="bridge-1")
        time.sleep(0.05)
    evil = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{run.gcs_port}",)))
    try:
        ep = evil.declare_publisher(pose_key("r1"))
        t_attack = None
        end = time.monotonic() + 30
        while run.alive() and time.monotonic() < end:
            run.genuine(src="bridge-1")
            ep.put(encode({"schema": POSE_SCHEMA, "seq": run.seq, "t": run.t + 0.01, "x": run.x0,
                           "y": run.y0 + 0.6, "yaw": run.yaw0, "valid": True, "src": "bridge-1x"}))
            t_attack = t_attack or time.monotonic()
            time.sleep(0.05)
    finally:
        evil.close()
    code, s, text = run.finish()
    assert code == 4, text
    assert s["ok"] is False and "second publisher" in (s["mocap_conflict"] or "")
    assert s["hold_events"] >= 1 and s["mocap_rejected_by_reason"].get("foreign_source", 0) >= 1
    hold_wall = [e[0] for e in s["safety_events"] if e[1] == "hold"][0]
    assert hold_wall - t_attack < 1.0


def test_flood_of_big_payloads_keeps_checks_running_and_memory_bounded(tmp_path):
    """1 MiB payloads as fast as one publisher sends them, and the genuine mocap silent for
    1.5 s in the middle of the flood: the hold comes within the mocap limit, memory stays small."""
    run = GcsRun(tmp_path, 5.0, "--mocap-timeout-s", "0.5")
    _wait_subscribed(run)
    stop = threading.Event()
    big = b"{" + b" " * (1 << 20) + b"}"
    sent = [0]

    def flood():
        fz = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{run.gcs_port}",)))
        fp = fz.declare_publisher(pose_key("r1"))
        try:
            while not stop.is_set():
                fp.put(big)
                sent[0] += 1
        finally:
            fz.close()

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        for _ in range(30):
            run.genuine()
            time.sleep(0.05)
        t_silent = time.monotonic()
        while time.monotonic() - t_silent < 1.5:   # genuine mocap stops; the flood goes on
            run.alive()
            time.sleep(0.05)
        end = time.monotonic() + 40
        while run.alive() and time.monotonic() < end:
            run.genuine()
            time.sleep(0.05)
    finally:
        stop.set()
        th.join(10)
    code, s, text = run.finish()
    assert "Traceback" not in text
    assert code == 0, text
    holds = [e for e in s["safety_events"] if e[1] == "hold" and e[0] > t_silent]
    assert holds, s["safety_events"]
    delay = holds[0][0] - t_silent
    print(f"flood: {sent[0]} payloads of 1 MiB, hold {delay:.3f} s after the mocap went silent, "
          f"GCS peak RSS {run.peak_mb:.0f} MB, rejected {s['mocap_rejected_by_reason']}")
    assert delay < 0.5 + 0.5          # mocap limit + the documented margin (docs/SAFETY.md)
    assert run.peak_mb < 600
    assert s["mocap_rejected_by_reason"].get("too_large", 0) >= 1
