"""The MCAP run log read back with the independent `mcap` reader and checked against the CSV
pose log of the same run."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from rover_common.pose_log import read_pose_log

pytestmark = pytest.mark.integration   # a dry-run live loop end to end (seconds, files)


def check_mcap_against_pose_log(run_dir: Path, rover: str, mavlink: bool = False) -> dict:
    """Every valid pose-log row is a `/<rover>/mocap` foxglove.PoseInFrame with the same stamp
    and pose, in order; estimates, commands and (with a vehicle) MAVLink are present."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    run_dir = Path(run_dir)
    log = read_pose_log(run_dir / "pose_log.csv")
    topics: dict[str, list] = {}
    schemas: dict[str, str] = {}
    with open(run_dir / "run.mcap", "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summ = r.get_summary()
        assert summ is not None and summ.statistics.message_count > 0, "no summary: file not finished"
        for sch, ch, msg, dec in r.iter_decoded_messages(
                topics=[c.topic for c in summ.channels.values() if c.message_encoding == "protobuf"]):
            assert sch.encoding == "protobuf"
            topics.setdefault(ch.topic, []).append(dec)
            schemas[ch.topic] = sch.name
        for sch, ch, msg in r.iter_messages():
            if ch.message_encoding == "json":
                assert sch.encoding == "jsonschema"
                topics.setdefault(ch.topic, []).append(json.loads(msg.data))
                schemas[ch.topic] = sch.name
    assert schemas[f"/{rover}/mocap"] == "foxglove.PoseInFrame"
    assert schemas[f"/{rover}/estimate"] == "foxglove.PoseInFrame"
    assert schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/path"] == "foxglove.PosesInFrame"
    valid = np.isfinite(log.x) & np.isfinite(log.y) & np.isfinite(log.yaw)
    mo = topics[f"/{rover}/mocap"]
    assert len(mo) == int(valid.sum()) > 10
    t = np.array([m.timestamp.seconds + 1e-9 * m.timestamp.nanos for m in mo])
    x = np.array([m.pose.position.x for m in mo])
    y = np.array([m.pose.position.y for m in mo])
    yaw = np.array([2.0 * math.atan2(m.pose.orientation.z, m.pose.orientation.w) for m in mo])
    np.testing.assert_allclose(t, log.t[valid], atol=1e-6)
    np.testing.assert_allclose(x, log.x[valid], atol=1e-6)
    np.testing.assert_allclose(y, log.y[valid], atol=1e-6)
    dyaw = np.angle(np.exp(1j * (yaw - log.yaw[valid])))
    assert np.abs(dyaw).max() < 1e-6
    assert len(topics[f"/{rover}/filter"]) == len(topics[f"/{rover}/estimate"]) > 0
    assert all(len(m["cov_diag"]) == 3 for m in topics[f"/{rover}/filter"])
    if mavlink:
        hb = topics[f"/{rover}/mavlink/HEARTBEAT"]
        assert hb and all("custom_mode" in m for m in hb)
        assert topics[f"/{rover}/rc_override"] and topics[f"/{rover}/command"]
    return topics


def test_dry_run_mcap_matches_pose_log(tmp_path):
    from gcs.live.loop import LiveConfig, VehicleLoop
    from gcs.live.mcap_log import attach_mcap
    from rover_common.zenoh_session import POSE_SCHEMA, encode

    cfg = LiveConfig(path="sine:amplitude=0.3,wavelength=8,length=10", progress_every_s=0.0)
    lp = VehicleLoop("r1", cfg, None, tmp_path, None, dry_run=True, echo=False, plots=False)
    attach_mcap(lp)
    lp.start_driving()
    rng = np.random.default_rng(3)
    for k in range(1, 80):
        valid = k % 13 != 0   # some invalid frames: in the CSV as NaN, not in the MCAP
        x, yaw = 0.05 * k + 1e-3 * rng.standard_normal(), 0.1 * math.sin(k / 7)
        lp.handle_pose(encode({"schema": POSE_SCHEMA, "seq": k, "t": 0.1 * k, "x": x if valid else None,
                               "y": 0.01 * k, "z": 0.0, "yaw": yaw, "valid": valid}), time.monotonic())
    lp.finish()
    topics = check_mcap_against_pose_log(tmp_path, "r1")
    assert topics["/r1/events"], "events missing"


def test_a_killed_runs_mcap_is_rebuilt_from_its_logs(tmp_path):
    """A run killed outright never reaches `finish`: its flushed CSV/tlog/events rebuild run.mcap."""
    from gcs.live.mcap_log import main

    test_dry_run_mcap_matches_pose_log(tmp_path)
    first = (tmp_path / "run.mcap").read_bytes()
    (tmp_path / "run.mcap").unlink()
    assert main([str(tmp_path)]) == 0
    topics = check_mcap_against_pose_log(tmp_path, "r1")
    assert topics["/path"] and len((tmp_path / "run.mcap").read_bytes()) > 0.5 * len(first)
