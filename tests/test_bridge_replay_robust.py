"""mocap-bridge: log replay, bad input on Zenoh, signals and config errors (real processes)."""
from __future__ import annotations

import json
import signal
import subprocess

import numpy as np
import pytest

from mocap_bridge.harness import (BridgeProcess, Collector, bridge_command, client_session,
                                  truth_payload, wait_matched, warm_up)
from rover_common.pose_log import read_pose_log, write_pose_log
from rover_common.zenoh_session import TRUTH_SCHEMA, truth_key

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _log(tmp_path, n=400, nan_rows=(), dup_rows=()):
    rng = np.random.default_rng(0)
    dt = np.full(n, 0.01) + rng.uniform(-0.002, 0.004, n)  # irregular, with gaps
    dt[150] = 0.8
    t = 12.5 + np.cumsum(dt)
    for i in dup_rows:
        t[i] = t[i - 1]
    pose = np.stack([np.cos(t) * 1.7, np.sin(t) * 0.3 - 4.0, np.mod(t, 2 * np.pi) - np.pi], axis=1)
    pose = pose + rng.normal(0, 1e-6, pose.shape)  # full-precision floats
    for i in nan_rows:
        pose[i] = np.nan
    u = np.stack([np.full(n, 1500.0), np.full(n, 1600.0)], axis=1)
    return write_pose_log(tmp_path / "poses.csv", t, pose, u)


def _replay(tmp_path, path, extra_args, names=("r1",), expect: int = 0):
    """The bridge replaying `path` to a collector of `names` until it exits, then until each name
    has `expect` messages (at most 10 s): (messages by name, final stats, the bridge)."""
    # the replay starts once the collector has subscribed: after a fixed delay instead, a loaded
    # machine loses the first rows
    args = ["--source", "replay", "--log", str(path), "--stats-interval", "0",
            "--replay-wait-subscribers", "--replay-delay", "0"] + list(extra_args)
    for nm in names:
        args += ["--name", nm]
    with BridgeProcess(args, stats_json=str(tmp_path / "st.json")) as b:
        s = client_session(b.endpoint)
        try:
            col = Collector(s, names)
            rc = b.wait(30)   # the replay ends by itself
            col.wait_for(lambda: all(col.count(nm) >= expect for nm in names), 10.0)
            msgs = {nm: [m for _, m in col.msgs[nm]] for nm in names}
            col.close()
        finally:
            s.close()
    assert rc == 0, b.stderr_text
    return msgs, b.stats(), b


def test_clean_replay_reproduces_log_exactly(tmp_path):
    path = _log(tmp_path, nan_rows=(40, 41), dup_rows=(77,))
    lg = read_pose_log(path)
    ok = np.isfinite(lg.x)
    msgs, st, b = _replay(tmp_path, path, ["--replay-speed", "4", "--metadata", "full"],
                          names=("r1", "r2"), expect=int(ok.sum()))
    for nm in ("r1", "r2"):
        m = msgs[nm]
        assert len(m) == ok.sum()
        got = np.array([[x["t"], x["x"], x["y"], x["yaw"]] for x in m])
        want = np.stack([lg.t, lg.x, lg.y, lg.yaw], axis=1)[ok]
        assert np.array_equal(got, want)                  # bit-exact through JSON
        assert [x["seq"] for x in m] == list(np.flatnonzero(ok))  # full: row index
        assert [x["t_capture"] for x in m] == list(want[:, 0])
    assert st["totals"]["rejected"] == {"nonfinite": 4}  # 2 NaN rows x 2 rovers
    assert "final" in b.stderr_text


def test_replay_receive_only_paces_at_recorded_speed(tmp_path):
    path = _log(tmp_path, n=200)
    lg = read_pose_log(path)
    args = ["--source", "replay", "--log", str(path), "--stats-interval", "0",
            "--replay-wait-subscribers", "--replay-delay", "0", "--replay-speed", "2", "--name", "r1"]
    with BridgeProcess(args) as b:
        s = client_session(b.endpoint)
        col = Collector(s, ["r1"])
        b.wait(30)
        col.wait_for(lambda: col.count("r1") >= len(lg), 10.0)
        s.close()
    w = np.array([a for a, _ in col.msgs["r1"]])
    m = [x for _, x in col.msgs["r1"]]
    assert [x["seq"] for x in m] == list(range(len(lg)))
    assert all(x["t_capture"] is None for x in m)
    # wall spacing follows the log at 2x (the 0.8 s gap takes ~0.4 s); no tight timing
    span_log = (lg.t[-1] - lg.t[0]) / 2
    span = w[-1] - w[0]
    assert 0.8 * span_log < span < 1.5 * span_log + 0.3


def test_bad_input_counted_not_fatal(tmp_path):
    args = ["--source", "sitl", "--name", "r1", "--stats-interval", "0.5", "--preset", "gaussian"]
    bad = [b"{not json", b"\xff\xfe", b"[1, 2]", b'"str"',
           json.dumps({"schema": "rover.truth/0", "t": 1, "x": 0, "y": 0, "yaw": 0}).encode(),
           json.dumps({"schema": TRUTH_SCHEMA, "t": 1, "x": 0, "y": 0}).encode(),
           b'{"schema": "rover.truth/1", "t": 1.0, "x": NaN, "y": 0, "yaw": 0}',
           b'{"schema": "rover.truth/1", "t": 1.0, "x": Infinity, "y": 0, "yaw": 0}',
           json.dumps({"schema": TRUTH_SCHEMA, "t": 1, "x": None, "y": 0, "yaw": 0}).encode(),
           json.dumps({"schema": TRUTH_SCHEMA, "t": 1, "x": "1", "y": 0, "yaw": 0}).encode(),
           json.dumps({"schema": TRUTH_SCHEMA, "t": 1, "x": 0, "y": 0, "yaw": 0,
                       "marker_x": None, "marker_y": 2}).encode(),
           b""]
    import zenoh
    with BridgeProcess(args, stats_json=str(tmp_path / "st.json")) as b:
        s = client_session(b.endpoint)
        col = Collector(s, ["r1"])
        pub = s.declare_publisher(truth_key("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_matched(pub)
        # warm-up frames stamped before the test's (t < 0) until a pose comes back
        w = warm_up(pub, col, "r1", lambda k: truth_payload(k, -100.0 + 0.01 * k, 1.0, 2.0, 0.1))
        for i in range(100):
            pub.put(truth_payload(i, i * 0.01, 1.0, 2.0, 0.1))
            if i % 10 == 5:
                for p in bad:
                    pub.put(p)
        pub.put(truth_payload(100, 0.5, 1.0, 2.0, 0.1))      # time went back (< 1 s): rejected
        for i in range(101, 111):
            pub.put(truth_payload(i, i * 0.01, 1.0, 2.0, 0.1))
        assert col.wait_for(lambda: sum(m["t"] >= 0 for _, m in col.msgs["r1"]) >= 110, 15)
        assert b.child.wait_line("mocap-bridge stats:", 15, stderr=True)  # a periodic stats line
        assert b.proc.poll() is None                           # still alive
        s.close()
    st = b.stats()
    rej = st["totals"]["rejected"]
    assert rej == {"bad_json": 30, "not_object": 20, "wrong_schema": 10, "missing_field": 10,
                   "nonfinite": 40, "bad_type": 10, "time_went_back": 1}, rej
    assert st["totals"]["published"] == 110 + w
    assert st["totals"]["received"] == 110 + 1 + 10 * len(bad) + w
    assert "mocap-bridge stats:" in b.stderr_text and "mocap-bridge final:" in b.stderr_text
    assert b.returncode == 0


def test_sitl_restart_resets_stream(tmp_path):
    import zenoh
    args = ["--source", "sitl", "--name", "r1", "--stats-interval", "0", "--metadata", "full"]
    with BridgeProcess(args, stats_json=str(tmp_path / "st.json")) as b:
        s = client_session(b.endpoint)
        col = Collector(s, ["r1"])
        pub = s.declare_publisher(truth_key("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_matched(pub)
        # warm-up frames stamped just before the first run (going on from them is no restart)
        w = warm_up(pub, col, "r1", lambda k: truth_payload(10 ** 6 + k, -0.5 + 1e-4 * k, 0.0, 0.0, 0.0))
        for i in range(300):
            pub.put(truth_payload(i, i * 0.02, 0.0, 0.0, 0.0))
        for i in range(50):  # the SITL restarted: its clock starts again at 0
            pub.put(truth_payload(i, i * 0.02, 1.0, 0.0, 0.0))
        assert col.wait_for(lambda: sum(m["seq"] < 10 ** 6 for _, m in col.msgs["r1"]) >= 350, 15)
        s.close()
    st = b.stats()
    assert st["rovers"]["r1"]["clock_resets"] == 1 and st["totals"]["published"] == 350 + w


def test_sigterm_exits_zero_with_stats(tmp_path):
    sj = tmp_path / "st.json"
    with BridgeProcess(["--source", "sitl", "--name", "a", "--name", "b", "--stats-interval", "0"],
                       stats_json=str(sj)) as b:
        b.proc.send_signal(signal.SIGTERM)
        rc = b.wait(15)
    assert rc == 0
    st = json.loads(sj.read_text())
    assert set(st["rovers"]) == {"a", "b"}
    assert "mocap-bridge final:" in b.stderr_text


@pytest.mark.parametrize("argv,needle", [
    (["--preset", "nope"], "invalid choice"),
    (["--source", "replay"], "needs --log"),
    (["--rate", "-3"], "--rate"),
    (["--config", "/nonexistent/x.yaml"], "cannot read"),
    (["--name", "a/b"], "rover name"),
])
def test_bad_command_line_is_a_clear_error(argv, needle, tmp_path):
    p = subprocess.run(bridge_command() + argv, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert needle in p.stderr


def test_bad_config_and_log_name_the_problem(tmp_path):
    cfg = tmp_path / "b.yaml"
    cfg.write_text("bridge:\n  source: sitl\n  disturbance:\n    noise_var: [1, 2]\n")
    p = subprocess.run(bridge_command() + ["--config", str(cfg)], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 2 and "noise_var" in p.stderr and str(cfg) in p.stderr
    cfg.write_text("bridge:\n  sourc: sitl\n")
    p = subprocess.run(bridge_command() + ["--config", str(cfg)], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 2 and "sourc" in p.stderr
    lg = tmp_path / "bad.csv"
    lg.write_text("t,x,y,yaw,steer_pwm,throttle_pwm\n0.0,1,2,3,1500,1500\n0.1,1,zz,3,1500,1500\n")
    p = subprocess.run(bridge_command() + ["--source", "replay", "--log", str(lg)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "bad.csv:3" in p.stderr, p.stderr
