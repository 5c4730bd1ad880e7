"""The GCS loop against a real zenoh publisher (no vehicle: `--vehicle none --dry-run`): broken
payloads, NaN poses, invalid frames and stamps going backwards are counted, never fatal; the
estimate is published as rover.estimate/1."""
import json
import math
import subprocess
import threading
import time

import pytest

from gcs.live.procs import Child, command
from gcs.paths import make_path
from rover_common.zenoh_session import (ESTIMATE_SCHEMA, POSE_SCHEMA, ZenohEndpoints, decode, encode,
                                        estimate_key, free_tcp_port, open_session, pose_key)

pytestmark = pytest.mark.integration


def test_bad_mocap_input_is_counted_and_estimates_published(tmp_path):
    port = free_tcp_port()
    zs = open_session(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",)))
    pub = zs.declare_publisher(pose_key("r9"))
    got = []
    sub = zs.declare_subscriber(estimate_key("r9"), lambda s: got.append(bytes(s.payload.to_bytes())))
    out = tmp_path / "res.json"
    gcs = Child("gcs", command("rover-gcs", "run", "--master", "none", "--dry-run", "--name", "r9",
                               "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--duration", "6",
                               "--run-dir", str(tmp_path / "run"), "--json", str(out), "--no-plots",
                               "--filter", "ekf_b_adp"))
    try:
        path = make_path("sine")
        x0, y0, yaw0 = path.start_pose()
        time.sleep(1.0)
        seq, t = 0, 0.0
        bad = 0
        deadline = time.monotonic() + 30
        while gcs.alive() and time.monotonic() < deadline:
            seq += 1
            t += 0.1
            frame = {"schema": POSE_SCHEMA, "seq": seq, "t": t, "t_capture": None, "x": x0 + 0.04 * t,
                     "y": y0 + 0.03 * t, "z": 0.0, "yaw": yaw0, "valid": True}
            if seq % 10 == 3:
                pub.put(b"{not json")
                bad += 1
            if seq % 10 == 5:
                frame["x"] = math.nan            # NaN pose: a predict-only step, not a crash
            if seq % 10 == 7:
                frame["valid"] = False
            if seq % 10 == 9:
                pub.put(encode({**frame, "t": t - 5.0}))     # stamp going backwards
                bad += 1
            if seq % 25 == 0:
                pub.put(encode({"schema": "rover.pose/0", "t": t}))
                bad += 1
            pub.put(encode(frame))
            time.sleep(0.02)
        gcs.p.wait(20)
    finally:
        gcs.stop()
        sub.undeclare()
        zs.close()
    assert gcs.p.returncode == 0, gcs.tail()
    s = json.loads(out.read_text())
    assert s["exit_reason"] == "duration reached"
    assert 5 <= s["mocap_rejected"] <= bad   # frames sent before the subscription are lost
    assert s["mocap_valid"] < s["mocap_frames"]
    est = [decode(p, ESTIMATE_SCHEMA, ("t", "x", "y", "yaw")) for p in got]
    assert len(est) > 30
    e = est[-1]
    assert len(e["cov_diag"]) == 3 and 0 <= e["inlier_prob"] <= 1 and e["q_norm"] > 0
