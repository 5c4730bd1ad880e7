"""Ground truth on Zenoh: `rover/<name>/truth` at 120 Hz of sim time, schema rover.truth/1,
sim-time stamps, and the marker pose fields when the marker_offset effect is on."""
from __future__ import annotations

import math
import threading

import pytest

from rover_common import zenoh_session as zs
from test_sitl_support import SitlProc, free_port

pytestmark = pytest.mark.integration
FIELDS = ("x", "y", "yaw", "vx", "vy", "yaw_rate", "steer", "wheel_speed")


def collect(port: int, name: str, count: int, timeout_s: float = 30.0) -> list[dict]:
    """The first `count` truth messages a new subscriber gets (fewer if `timeout_s` passes)."""
    got: list[dict] = []
    cv = threading.Condition()
    sess = zs.open_session(zs.ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        def cb(sample):
            d = zs.decode(sample.payload.to_bytes(), zs.TRUTH_SCHEMA, ("t",) + FIELDS)
            with cv:
                got.append(d)
                cv.notify_all()
        sub = sess.declare_subscriber(zs.truth_key(name), cb)
        with cv:
            cv.wait_for(lambda: len(got) >= count, timeout_s)
        sub.undeclare()
    finally:
        sess.close()
    with cv:
        return got[:count]


def test_truth_rate_and_payload(tmp_path):
    port = free_port()
    s = SitlProc(["--name", "zt", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--speedup", "3"],
                 tmp_path)
    try:
        assert s.fields["zenoh"] == f"listen=tcp/127.0.0.1:{port}"
        msgs = collect(port, "zt", 600)   # 5 s of sim time
    finally:
        code, out, err = s.stop()
    assert code == 0, err
    assert len(msgs) > 300
    ts = [d["t"] for d in msgs]
    seqs = [d["seq"] for d in msgs]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost on loopback
    rate = (len(ts) - 1) / (ts[-1] - ts[0])  # in sim time
    assert rate == pytest.approx(120.0, rel=0.01)
    d = msgs[-1]
    assert d["schema"] == "rover.truth/1"
    assert all(math.isfinite(d[k]) for k in FIELDS)
    assert (d["x"], d["y"], d["yaw"]) == (0.0, 0.0, 0.0)  # at rest at the origin
    assert "marker_x" not in d


def test_truth_marker_fields_with_effects(tmp_path):
    eff = tmp_path / "eff.yaml"
    eff.write_text("effects:\n  marker_offset: {forward_m: 0.2, left_m: 0.0}\n"
                   "  latency: {delay_s: 0.05}\n")
    port = free_port()
    s = SitlProc(["--name", "zm", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--effects",
                  str(eff), "--speedup", "2"], tmp_path)
    try:
        msgs = collect(port, "zm", 10)
    finally:
        assert s.stop()[0] == 0
    d = msgs[-1]
    assert d["x"] == 0.0 and d["marker_x"] == pytest.approx(0.2) and d["marker_y"] == 0.0


def test_bad_effects_file_is_a_clear_error(tmp_path):
    import subprocess
    from test_sitl_support import SITL
    eff = tmp_path / "eff.yaml"
    eff.write_text("effects:\n  latency: {delay_ms: 5}\n")
    r = subprocess.run([SITL, "--effects", str(eff), "--no-zenoh", "--tcp", "0", "--params",
                        str(tmp_path / "p.parm")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "latency.delay_ms" in r.stderr, r.stderr
