"""mocap-bridge core without network: pipeline metadata, hold queue, encoder, clocks, config."""
from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, strategies as st

from mocap_bridge.bridge import POSE, TRUTH, Bridge, parse_truth
from mocap_bridge.clocks import ReplayClock, SimClock
from mocap_bridge.config import load_config_file
from mocap_bridge.disturbances import load_disturbance
from mocap_bridge.harness import truth_payload
from mocap_bridge.main import build_parser, resolve
from mocap_bridge.pipeline import RoverPipeline, encode_pose, rover_rng
from rover_common.config import CONFIG_DIR as CFG, ConfigError


def _run(pipe, n, dt=0.01, release_lag=0.0):
    out = []
    for i in range(n):
        t = i * dt
        pipe.feed(t, 1.0 + t, 2.0, 0.1, frame=100 + i, t_capture=t)
        out += [json.loads(b) for b, _ in pipe.release(t - release_lag)]
    return out


def test_receive_only_and_full_metadata():
    cfg = load_disturbance("gaussian")
    a = _run(RoverPipeline("r", cfg, rover_rng(1, "r"), "receive_only"), 50)
    b = _run(RoverPipeline("r", cfg, rover_rng(1, "r"), "full"), 50)
    assert [m["seq"] for m in a] == list(range(50)) and all(m["t_capture"] is None for m in a)
    assert [m["seq"] for m in b] == list(range(100, 150))
    assert [m["t_capture"] for m in b] == [m["t"] for m in b]
    assert [m["x"] for m in a] == [m["x"] for m in b]     # same seed, same noise
    assert set(a[0]) == {"schema", "seq", "t", "t_capture", "x", "y", "z", "yaw", "valid"}


def test_latency_hold_releases_on_due_time_only():
    cfg = load_disturbance("clean").replace(latency_s=0.05)
    p = RoverPipeline("r", cfg, rover_rng(0, "r"), debug_fields=True)
    p.feed(0.0, 1, 2, 3)
    p.feed(0.01, 1, 2, 3)
    assert p.release(0.049) == []
    got = [json.loads(b) for b, _ in p.release(0.05)]
    assert [m["t"] for m in got] == [0.05] and got[0]["t_source"] == 0.0
    assert p.next_due() == pytest.approx(0.06)
    assert len(p.flush()) == 1


def test_stale_frame_keeps_the_stored_frames_metadata():
    cfg = load_disturbance("packet_loss").replace(noise_var=(0.0, 0.0, 0.0), loss_prob=0.5)
    p = RoverPipeline("r", cfg, rover_rng(3, "r"), "full", debug_fields=True)
    out = _run(p, 2000)
    stale = [m for m in out if m["stale"]]
    assert stale and p.stats.stale == len(stale)
    for m in stale:
        assert m["t"] - m["t_capture"] >= 1.5 - 1e-9
        assert m["seq"] == 100 + round(m["t_capture"] / 0.01)
        assert m["x"] == pytest.approx(1.0 + m["t_capture"])   # the pose of the loss instant


def test_clean_is_bit_exact_passthrough():
    p = RoverPipeline("r", load_disturbance("clean"), rover_rng(0, "r"))
    yaws = [3.141592653589793, -3.0000000000000004, 7.5, 1e-300]
    for i, yw in enumerate(yaws):
        p.feed(float(i), 0.1 * i, -0.3, yw)
    got = [json.loads(b)["yaw"] for b, _ in p.release(10)]
    assert got == yaws


@given(st.integers(0, 2 ** 40), st.floats(allow_nan=False, allow_infinity=False),
       st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False)),
       st.floats(allow_nan=False, allow_infinity=False))
def test_encode_pose_is_exact_json(seq, t, tc, x):
    m = json.loads(encode_pose(seq, t, tc, x, -x, 0.5, 0.25))
    assert (m["seq"], m["t"], m["t_capture"], m["x"], m["y"]) == (seq, t, tc, x, -x)


def test_encode_pose_nonfinite_falls_back_to_null():
    m = json.loads(encode_pose(1, 0.0, None, math.nan, 0.0, 0.0, 0.0))
    assert m["x"] is None


def test_parse_truth_reasons():
    assert parse_truth(truth_payload(1, 0.5, 1, 2, 3))[:4] == (0.5, 1.0, 2.0, 3.0)
    assert parse_truth(truth_payload(1, 0.5, 1, 2, 3, marker_x=7.0, marker_y=8.0))[1:3] == (7.0, 8.0)
    assert parse_truth(b"{") == "bad_json"
    assert parse_truth(b"null") == "not_object"
    assert parse_truth(b'{"schema": "x"}') == "wrong_schema"
    assert parse_truth(truth_payload(1, 0.5, True, 2, 3)) == "bad_type"
    assert parse_truth(truth_payload(1, 0.5, 1e999, 2, 3)) == "nonfinite"


def test_bridge_counts_and_time_order():
    out = []
    br = Bridge(["a", "b"], load_disturbance("clean"), source="sitl",
                publish=lambda n, d: out.append((n, json.loads(d))), stats_interval_s=0)
    for i in range(10):
        br.handle((TRUTH, "a", truth_payload(i, i * 0.1, i, 0, 0), 0.0))
    br.handle((TRUTH, "a", truth_payload(99, 0.35, 0, 0, 0), 0.0))     # back in time
    br.handle((TRUTH, "zzz", truth_payload(1, 0.0, 0, 0, 0), 0.0))     # not ours
    br.handle((POSE, "b", (0.0, math.nan, 0.0, 0.0, 0.0, None, None), 0.0))
    s = br.stats()
    assert s["rovers"]["a"]["published"] == 10 and s["rovers"]["a"]["rejected"] == {"time_went_back": 1}
    assert s["rovers"]["b"]["rejected"] == {"nonfinite": 1}
    assert s["unattributed_rejected"] == {"unknown_rover": 1}
    assert [m["seq"] for n, m in out] == list(range(10))


def test_sim_clock_extrapolates_at_most_one_period():
    c = SimClock()
    for k in range(10):
        c.observe(k * 0.01, 100.0 + k * 0.005)     # speed-up 2
    assert c.now(100.045) == pytest.approx(0.09)
    assert c.now(100.0475) == pytest.approx(0.095)
    assert c.now(101.0) == pytest.approx(0.10)     # SITL paused: at most one period ahead
    assert c.wall_wait(0.10, 100.045) == pytest.approx(0.005)
    r = ReplayClock(4.0)
    r.start(10.0, 50.0)
    assert r.now(51.0) == 14.0 and r.wall_wait(16.0, 51.0) == 0.5


def test_cli_precedence_and_config_files(tmp_path):
    p = build_parser()
    cfg, dist = resolve(p.parse_args(["--config", str(CFG / "bridge/lab_packet_loss.yaml")]))
    assert dist.loss_duration_s == 1.5 and dist.latency_s == 0.02 and dist.rate_hz == 60.0
    cfg, dist = resolve(p.parse_args(["--config", str(CFG / "bridge/lab_packet_loss.yaml"),
                                      "--preset", "outliers", "--rate", "10", "--latency", "0"]))
    assert dist.outlier_prob == 0.05 and dist.rate_hz == 10.0 and dist.latency_s == 0.0
    cfg, _ = resolve(p.parse_args(["--source", "natnet", "--name", "a", "--name", "b=1",
                                   "--name", "c"]))
    assert [(r.name, r.rigid_body_id) for r in cfg.rovers] == [("a", 2), ("b", 1), ("c", 3)]
    cfg, _ = resolve(p.parse_args(["--config", str(CFG / "bridge/optitrack.yaml")]))
    assert cfg.natnet.axes.y == "-z" and [r.rigid_body_id for r in cfg.rovers] == [1, 2]
    cfg, dist = resolve(p.parse_args(["--config", str(CFG / "disturbances/packet_loss.yaml")]))
    assert cfg.source == "sitl" and dist.name == "packet_loss"
    with pytest.raises(ConfigError, match="duplicate"):
        resolve(p.parse_args(["--name", "a", "--name", "a"]))
    bad = tmp_path / "x.yaml"
    bad.write_text("bridge:\n  natnet:\n    axes: {x: x, y: x, z: y}\n")
    with pytest.raises(ConfigError, match="permutation"):
        load_config_file(bad)
    bad.write_text("bridge:\n  metadata: partial\n")
    with pytest.raises(ConfigError, match="metadata"):
        load_config_file(bad)
