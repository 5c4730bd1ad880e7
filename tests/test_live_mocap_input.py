"""The mocap intake (gcs.live.mocap_input) and the GCS loop against a real zenoh publisher (no
vehicle: `--master none --dry-run`): broken, huge, hostile and badly stamped payloads are counted
by reason, never fatal; a future stamp neither ends the run nor locks genuine frames out; a
second publisher holds the rover; a flood neither stops the checks nor grows memory; the
estimate is published as rover.estimate/1."""
import json
import math
import time

import pytest

from rover_common.procs import Child, command
from gcs.paths import make_path
from rover_common.zenoh_session import (ESTIMATE_SCHEMA, POSE_SCHEMA, ZenohEndpoints, decode, encode,
                                        estimate_key, free_tcp_port, open_session, pose_key)

from gcs.live.mocap_input import FrameQueue, PoseIntake


def pose(t, x=0.0, y=0.0, yaw=0.0, seq=None, src=None, **kw):
    d = {"schema": POSE_SCHEMA, "t": t, "x": x, "y": y, "yaw": yaw, "valid": True, **kw}
    if seq is not None:
        d["seq"] = seq
    if src is not None:
        d["src"] = src
    return json.dumps(d).encode()


def test_intake_rejects_hostile_payloads_by_reason():
    it = PoseIntake()
    cases = {b'{"schema":"rover.pose/1","t":1e400}': "nonfinite",
             b"[" * 100_000: "too_large",
             b"[" * 1000: "too_deep",
             b'{"schema":"rover.pose/1","t":' + b"9" * 5000 + b"}": "number_too_long",
             pose(1.0, seq="abc"): "bad_field",
             b'{"schema":"rover.pose/1","t":NaN}': "nonfinite",
             b"{not json": "bad_json",
             b"\xff\xfe": "bad_json",
             b"[1,2]": "not_object",
             pose(1.0, x=1e155): "out_of_range",
             pose(1.0, valid="yes"): "bad_field",
             b'{"schema":"rover.pose/0","t":1}': "wrong_schema"}
    for payload, reason in cases.items():
        fr, why = it.accept(payload, 0.0)
        assert fr is None and why.startswith(reason), (payload[:40], why)
    assert it.n_rejected == len(cases)
    fr, _ = it.accept(pose(1.0, x=None), 0.0)     # the bridge writes a NaN coordinate as null
    assert fr is not None and not fr.valid          # an invalid frame, not a crash


def test_future_stamp_rejected_and_genuine_frames_go_on():
    it = PoseIntake(speedup=1.0)
    w = 100.0
    for k in range(10):
        assert it.accept(pose(0.1 * k), w + 0.1 * k)[0] is not None
    fr, why = it.accept(pose(1e6), w + 1.0)
    assert fr is None and why.startswith("future")
    for k in range(10, 20):
        assert it.accept(pose(0.1 * k), w + 0.1 * k)[0] is not None   # not locked out
    assert it.rejected == {"future": 1} and not it.conflict


def test_speedup_scales_the_allowed_lead():
    it = PoseIntake(speedup=10.0)
    it.accept(pose(0.0), 0.0)
    assert it.accept(pose(4.0), 0.2)[0] is not None       # 0.2 s wall at 10x: 2 s (+ slack)
    assert it.accept(pose(40.0), 0.3)[0] is None


def test_initialisation_restarts_on_an_odd_first_frame():
    it = PoseIntake()
    assert it.accept(pose(1e9), 0.0, initialising=True)[0] is not None   # hostile first frame
    fr, _ = it.accept(pose(0.1), 0.01, initialising=True)
    assert fr is not None and fr.restarted and it.restarts == 1
    assert it.accept(pose(0.2), 0.11, initialising=True)[0] is not None


def test_second_publisher_by_source_id_and_by_interleaving():
    it = PoseIntake()
    it.accept(pose(0.0, src="bridge"), 0.0)
    fr, why = it.accept(pose(0.05, src="evil"), 0.05)
    assert fr is None and why.startswith("foreign_source") and "second publisher" in it.conflict
    it2 = PoseIntake()                     # no source ids: interleaved stamps give it away
    for k in range(40):
        it2.accept(pose(0.05 * k), 0.05 * k)
        it2.accept(pose(0.05 * k - 0.5), 0.05 * k + 0.001)
    assert "conflicting pose streams" in it2.conflict


def test_frame_queue_is_bounded_and_drops_the_oldest():
    q = FrameQueue(maxsize=4)
    for i in range(10):
        q.put((0, "pose", i, 0.0))
    assert q.qsize() == 4 and q.dropped == 6
    assert [q.get_nowait()[2] for _ in range(4)] == [6, 7, 8, 9]


@pytest.mark.integration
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
    by = s["mocap_rejected_by_reason"]
    assert by.get("bad_json", 0) >= 1 and by.get("wrong_schema", 0) >= 1 and by.get("backwards", 0) >= 1
    assert s["ok"] is True and s["mocap_conflict"] is None
    assert s["mocap_valid"] < s["mocap_frames"]
    est = [decode(p, ESTIMATE_SCHEMA, ("t", "x", "y", "yaw")) for p in got]
    assert len(est) > 30
    e = [m for m in est if m["inlier_prob"] is not None][-1]   # a NaN frame's step is predict-only
    assert len(e["cov_diag"]) == 3 and 0 <= e["inlier_prob"] <= 1 and e["q_norm"] > 0
