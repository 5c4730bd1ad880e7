"""The real rover-sitl feeding the real mocap-bridge, watched by an independent subscriber that
connects only to the SITL (the topology of `rover-gcs demo`)."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocap_bridge.harness import BridgeProcess
from rover_common.procs import Child
from rover_common.zenoh_session import (ZenohEndpoints, free_tcp_port, open_session, pose_key,
                                        truth_key)

pytestmark = [pytest.mark.e2e, pytest.mark.integration, pytest.mark.timeout(120)]


def test_sitl_packet_loss_stream_seen_by_an_observer(tmp_path):
    exe = Path(sys.executable).with_name("rover-sitl")
    if not exe.exists():
        pytest.skip("rover-sitl not installed in this environment")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sitl = Child("rover-sitl", [str(exe), "--name", "e2e", "--tcp", "0", "--speedup", "8", "--wipe",
                                "--params", str(tmp_path / "p.parm"), "--zenoh-listen", ep])
    poses, truth = [], []
    try:
        assert sitl.wait_line("rover-sitl ready", 30.0, start=True), sitl.tail()
        with BridgeProcess(["--source", "sitl", "--name", "e2e", "--preset", "packet_loss",
                            "--seed", "4", "--stats-interval", "0"], listen=False, endpoint=ep,
                           stats_json=str(tmp_path / "st.json")) as b:
            obs = open_session(ZenohEndpoints(connect=(ep,)))
            obs.declare_subscriber(pose_key("e2e"),
                                   lambda s: poses.append(json.loads(s.payload.to_bytes())))
            obs.declare_subscriber(truth_key("e2e"),
                                   lambda s: truth.append(json.loads(s.payload.to_bytes())))
            # 94 s of sim time observed (under 12 s at speedup 8 when the SITL keeps its pace)
            deadline = time.monotonic() + 90
            while len(truth) < 2 or truth[-1]["t"] - truth[0]["t"] < 94.0:
                assert time.monotonic() < deadline, f"{len(truth)} truth messages in 90 s: {sitl.tail()}"
                time.sleep(0.1)
            obs.close()
    finally:
        sitl.stop(10.0)
    assert b.returncode == 0
    st = b.stats()["totals"]
    assert len(poses) > 5000
    t = np.array([m["t"] for m in poses])
    assert np.all(np.diff(t) > 0)
    by_t = {round(m["t"], 9): m for m in truth}
    res = np.array([[m["x"] - by_t[round(m["t"], 9)]["x"], m["y"] - by_t[round(m["t"], 9)]["y"]]
                    for m in poses if round(m["t"], 9) in by_t])
    assert len(res) > 0.9 * len(poses)
    assert np.all(np.abs(res.std(axis=0) / math.sqrt(1e-3) - 1) < 0.1)   # thesis R (rover at rest)
    dt = np.median(np.diff(t))
    gaps = np.flatnonzero(np.diff(t) > 10 * dt)
    assert len(gaps) >= 2 and len(gaps) <= st["stale"]
    for g in gaps:
        assert 1.5 <= t[g + 1] - t[g] <= 1.5 + 2 * dt + 1e-9     # ~1.5 s, then the stale frame
        if g + 2 < len(t):
            assert t[g + 2] - t[g + 1] == pytest.approx(dt, rel=0.05)  # stamped at reconnection
