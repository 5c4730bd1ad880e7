"""mocap-bridge with the SITL source over real Zenoh sessions on loopback.

The test publishes fake `rover.truth/1` messages (a known trajectory, sim time), the real
`mocap-bridge` process disturbs them, and a Zenoh subscriber checks the published stream's
statistics against the configuration (thesis 5.2 presets).
"""
from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from scipy import stats as sps

from mocap_bridge.harness import BridgeProcess, Collector, client_session, truth_payload, wait_matched
from rover_common.angles import wrap_pi
from rover_common.zenoh_session import pose_key, truth_key

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

RATE_HZ = 120.0


def traj(t):
    """Known true trajectory: a slow circle, yaw wrapping through +-pi."""
    t = np.asarray(t, dtype=float)
    x = 2.0 * np.cos(0.25 * t)
    y = 2.0 * np.sin(0.25 * t)
    yaw = np.mod(0.25 * t + np.pi / 2 + np.pi, 2 * np.pi) - np.pi
    return x, y, yaw


WARM = "warmup"
"""A rover of the bridge that only the warm-up uses (each rover's stream and random generator are
its own: the test rovers' streams do not depend on it); `run_bridge` leaves it out of the stats."""


class _Warm:
    """WARM's truth and its poses, through a subscription matching every rover's pose key."""

    def __init__(self, session, pub):
        self.pub = pub
        self.frames = 0
        self.poses = 0
        self.sub = session.declare_subscriber("rover/*/mocap/pose", self._on_pose)

    def _on_pose(self, sample) -> None:
        if str(sample.key_expr) == pose_key(WARM):
            self.poses += 1

    def route(self, timeout_s: float = 15.0) -> None:
        """Truth for WARM until its pose comes back: the bridge then routes the test rovers' poses
        to the test's Zenoh session too (the subscription matches their keys as well)."""
        deadline = time.monotonic() + timeout_s
        while self.poses == 0:
            assert time.monotonic() < deadline, f"no warm-up pose after {self.frames} truth frames"
            self.pub.put(truth_payload(self.frames, 0.1 * self.frames, 0.0, 0.0, 0.0))  # 10 Hz: kept
            self.frames += 1
            time.sleep(0.01)


def _drain(b, col, warm, received: int, timeout_s: float = 30.0) -> None:
    """Wait until the bridge has handled `received` truth frames (its periodic stats line says so,
    WARM's included) and every pose it had published by then has arrived here."""
    hit = b.child.find_line(f" received={received} ", timeout_s, stderr=True)
    assert hit is not None, f"the bridge never reported received={received}: {b.stderr_text[-2000:]}"
    published = int(re.search(r" published=(\d+) ", hit[1]).group(1))
    assert col.wait_for(lambda: col.count() + warm.poses >= published, timeout_s), (col.count(), published)


def _without_warm(st: dict) -> dict:
    """The bridge's statistics with WARM's counters taken out of the totals."""
    w = st["rovers"].pop(WARM)
    tot = st["totals"]
    for k, v in w.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                tot[k][kk] -= vv
                if tot[k][kk] == 0:
                    del tot[k][kk]
        else:
            tot[k] -= v
    return st


def run_bridge(tmp_path, bridge_args, n, names=("r1",), rate_hz=RATE_HZ, pace_hz=None,
               extra=None, debug=True):
    """Start the bridge, publish `n` truth samples per rover, return (msgs, stats, send_wall)."""
    args = ["--source", "sitl", "--stats-interval", "0.1"] + list(bridge_args)   # the stats lines: _drain
    for nm in (*names, WARM):
        args += ["--name", nm]
    if debug:
        args.append("--debug-fields")
    sj = str(tmp_path / f"stats_{time.monotonic_ns()}.json")
    import zenoh
    send_wall = np.zeros(n)
    with BridgeProcess(args, stats_json=sj) as b:
        s = client_session(b.endpoint)
        try:
            col = Collector(s, names)
            pubs = {nm: s.declare_publisher(truth_key(nm), congestion_control=zenoh.CongestionControl.BLOCK)
                    for nm in names}
            warm_pub = s.declare_publisher(truth_key(WARM), congestion_control=zenoh.CongestionControl.BLOCK)
            for p in (*pubs.values(), warm_pub):
                assert wait_matched(p), "bridge subscriber never matched"
            warm = _Warm(s, warm_pub)
            warm.route()
            ts = np.arange(n) / rate_hz
            x, y, yaw = traj(ts)
            w0 = time.monotonic()
            for i in range(n):
                if pace_hz:
                    d = w0 + i / pace_hz - time.monotonic()
                    if d > 0:
                        time.sleep(d)
                send_wall[i] = time.monotonic()
                for nm in names:
                    ex = extra(i, ts[i]) if extra else {}
                    pubs[nm].put(truth_payload(i, float(ts[i]), float(x[i]), float(y[i]),
                                               float(yaw[i]), **ex))
            _drain(b, col, warm, n * len(names) + warm.frames)
            msgs = {nm: [m for _, m in col.msgs[nm]] for nm in names}
            arrivals = {nm: np.array([w for w, _ in col.msgs[nm]]) for nm in names}
            col.close()
            warm.sub.undeclare()
        finally:
            s.close()
    assert b.returncode == 0, b.stderr_text
    st = _without_warm(b.stats())
    return msgs, st, send_wall, arrivals


def residuals(msgs):
    src = np.array([m["t_source"] for m in msgs])
    x, y, yaw = traj(src)
    got = np.array([[m["x"], m["y"], m["yaw"]] for m in msgs])
    return np.stack([got[:, 0] - x, got[:, 1] - y, wrap_pi(got[:, 2] - yaw)], axis=1)


def test_gaussian_noise_matches_thesis_R(tmp_path):
    n = 6000
    msgs, st, _, _ = run_bridge(tmp_path, ["--preset", "gaussian", "--seed", "11"], n)
    m = msgs["r1"]
    assert len(m) == n
    assert [x["seq"] for x in m] == list(range(n))           # receive_only: counts published
    assert all(x["t_capture"] is None and x["valid"] is True for x in m)
    assert [x["t"] for x in m] == pytest.approx(list(np.arange(n) / RATE_HZ), abs=1e-12)
    r = residuals(m)
    std = r.std(axis=0)
    assert np.all(np.abs(std / math.sqrt(1e-3) - 1) < 0.05), std
    assert np.all(np.abs(r.mean(axis=0)) < 4 * math.sqrt(1e-3 / n))
    assert st["totals"]["published"] == n and st["totals"]["rejected"] == {}


def test_outlier_fraction_within_binomial_bounds(tmp_path):
    n = 8000
    msgs, st, _, _ = run_bridge(tmp_path, ["--preset", "outliers", "--seed", "5"], n)
    m = msgs["r1"]
    assert len(m) == n
    flags = np.array([x["outlier"] for x in m])
    lo, hi = sps.binom.interval(0.99, n, 0.05)
    assert lo <= flags.sum() <= hi, flags.sum()
    assert st["totals"]["outliers"] == flags.sum()
    r = residuals(m)
    inl = r[~flags].std(axis=0)
    out = r[flags].std(axis=0)
    assert np.all(np.abs(inl / math.sqrt(1e-3) - 1) < 0.05), inl
    # replacement noise N(0, 0.1 I): ~400 samples, std within 15 %
    assert np.all(np.abs(out[:2] / math.sqrt(0.1) - 1) < 0.15), out
    # without the debug flags, an independent observer sees ~5 % far-off frames
    far = np.max(np.abs(r[:, :2]), axis=1) > 6 * math.sqrt(1e-3)
    assert 0.03 < far.mean() < 0.06


def test_packet_loss_periods_end_in_one_stale_frame(tmp_path):
    n = int(240 * RATE_HZ)  # 240 s of sim time, ~20 losses at 0.1 /s of connected time
    msgs, st, _, _ = run_bridge(tmp_path, ["--preset", "packet_loss", "--seed", "2",
                                           "--metadata", "full"], n)
    m = msgs["r1"]
    dt = 1 / RATE_HZ
    t = np.array([x["t"] for x in m])
    tc = np.array([x["t_capture"] for x in m])
    seq = np.array([x["seq"] for x in m])
    stale = np.array([x["stale"] for x in m])
    assert np.all(np.diff(t) > 0)
    gaps = np.flatnonzero(np.diff(t) > 1.5 * dt)
    assert len(gaps) >= 8, len(gaps)
    assert len(gaps) == stale.sum() == st["totals"]["stale"]
    # a loss still running when the stream ends has no reconnection yet
    unfinished = st["totals"]["loss_periods"] - stale.sum()
    assert unfinished in (0, 1)
    assert (t[-1] < (n - 1) / RATE_HZ - 1e-9) == bool(unfinished)
    # each gap ends with exactly one stale frame, stamped at reconnection, then normal frames
    for g in gaps:
        k = g + 1
        assert stale[k] and not stale[k - 1] and (k + 1 >= len(m) or not stale[k + 1])
        t_loss = t[g] + dt                          # the sample the loss started at (stored)
        assert tc[k] == pytest.approx(t_loss, abs=1e-9)   # full metadata: capture time passed
        assert seq[k] == round(t_loss * RATE_HZ)
        # reconnection: first sample at or after t_loss + 1.5 s, and the stamp is that time
        assert 1.5 - 1e-9 <= t[k] - t_loss < 1.5 + dt + 1e-9
        if k + 1 < len(m):
            assert t[k + 1] == pytest.approx(t[k] + dt, abs=1e-9)
    # the stale pose is the stored observation of the loss instant (noise level from truth there)
    r = residuals([m[g + 1] for g in gaps])
    assert np.all(np.abs(r[:, :2]) < 6 * math.sqrt(1e-3))
    # non-stale frames: t_capture == t (no latency)
    assert np.allclose(tc[~stale], t[~stale])
    # the loss rate: 1 % per 0.1 s of connected time, rescaled to 120 Hz (Poisson 99 % bounds)
    p = 1 - 0.99 ** (10 / RATE_HZ)
    n_conn = st["totals"]["accepted"] - st["totals"]["lost"]
    lo, hi = sps.poisson.interval(0.99, n_conn * p)
    assert lo <= len(gaps) <= hi


def test_latency_stamps_and_hold(tmp_path):
    n, pace = 240, 120.0  # real time: 2 s
    lat = 0.05
    msgs, st, send_wall, arr = run_bridge(tmp_path, ["--preset", "clean", "--latency", str(lat)],
                                          n, pace_hz=pace)
    m = msgs["r1"]
    ts = np.arange(n) / RATE_HZ
    # deliveries due after the last truth message are never released (sim clock stops there)
    lo = (ts + lat <= ts[-1] + 0.5 / RATE_HZ).sum()
    assert lo <= len(m) <= lo + 1
    t = np.array([x["t"] for x in m])
    src = np.array([x["t_source"] for x in m])
    assert np.allclose(t, src + lat, atol=1e-12)
    x, y, yaw = traj(src)
    assert np.allclose([x_["x"] for x_ in m], x) and np.allclose([x_["yaw"] for x_ in m], yaw)
    # held on the SITL clock: not published before the truth of (due - one period) was sent
    idx = np.clip(np.round((t - 1 / RATE_HZ) * RATE_HZ).astype(int), 0, n - 1)
    assert np.all(arr["r1"] >= send_wall[idx] - 1e-4)


def test_full_metadata_two_rovers_and_marker_pose(tmp_path):
    n = 600

    def extra(i, t):
        return {"marker_x": 100.0 + t, "marker_y": -50.0}

    msgs, st, _, _ = run_bridge(tmp_path, ["--preset", "gaussian", "--metadata", "full",
                                           "--seed", "9"], n, names=("r1", "r2"), extra=extra)
    for nm in ("r1", "r2"):
        m = msgs[nm]
        assert len(m) == n
        assert [x["seq"] for x in m] == list(range(n))        # truth seq passed through
        assert [x["t_capture"] for x in m] == [x["t"] for x in m]
        mx = np.array([x["x"] for x in m]) - (100.0 + np.array([x["t"] for x in m]))
        assert abs(mx.std() / math.sqrt(1e-3) - 1) < 0.15       # the marker is what is seen
        assert abs(np.mean([x["y"] for x in m]) + 50.0) < 0.01
    # the two rovers get independent noise
    a = np.array([x["x"] for x in msgs["r1"]])
    b = np.array([x["x"] for x in msgs["r2"]])
    assert not np.allclose(a, b)
    assert st["rovers"]["r1"]["published"] == st["rovers"]["r2"]["published"] == n


def test_decimation_and_frame_drop(tmp_path):
    n = 2400
    msgs, st, _, _ = run_bridge(tmp_path, ["--preset", "clean", "--rate", "30",
                                           "--drop-prob", "0.1", "--seed", "3"], n)
    m = msgs["r1"]
    t = np.array([x["t"] for x in m])
    kept = n // 4
    assert st["totals"]["decimated"] == n - kept
    lo, hi = sps.binom.interval(0.99, kept, 0.9)
    assert lo <= len(m) <= hi
    assert st["totals"]["dropped"] == kept - len(m)
    # every published stamp is on the 30 Hz grid
    assert np.allclose(np.round(t * 30) / 30, t, atol=1e-9)
    assert "outlier" in m[0] and "stale" in m[0]


def test_same_seed_same_stream_and_no_debug_fields(tmp_path):
    a, _, _, _ = run_bridge(tmp_path, ["--preset", "outliers", "--seed", "7"], 300, debug=False)
    b, _, _, _ = run_bridge(tmp_path, ["--preset", "outliers", "--seed", "7"], 300, debug=False)
    # `src` names the publishing process (the GCS's second-publisher check), the rest repeats
    assert len({m["src"] for m in a["r1"]}) == 1 and a["r1"][0]["src"] != b["r1"][0]["src"]
    strip = lambda ms: [{k: v for k, v in m.items() if k != "src"} for m in ms]  # noqa: E731
    assert strip(a["r1"]) == strip(b["r1"])
    assert set(a["r1"][0]) == {"schema", "seq", "t", "t_capture", "x", "y", "z", "yaw", "valid", "src"}


def test_subscriber_connected_only_to_the_sitl_sees_the_poses(tmp_path):
    """SITL listens, the bridge and an observer both connect to it (the demo topology)."""
    import zenoh

    from rover_common.zenoh_session import ZenohEndpoints, free_tcp_port, open_session

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sitl = open_session(ZenohEndpoints(listen=(ep,)))
    try:
        pub = sitl.declare_publisher(truth_key("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
        with BridgeProcess(["--source", "sitl", "--name", "r1", "--preset", "gaussian",
                            "--stats-interval", "0"], listen=False, endpoint=ep) as b:
            obs = client_session(ep)
            col = Collector(obs, ["r1"])
            assert wait_matched(pub)
            k = 0
            deadline = time.monotonic() + 15
            while col.count() < 50 and time.monotonic() < deadline:  # gossip takes a moment
                pub.put(truth_payload(k, k / RATE_HZ, 1.0, 2.0, 0.0))
                k += 1
                time.sleep(0.005)
            assert col.count() >= 50
            obs.close()
    finally:
        sitl.close()
    assert b.returncode == 0
