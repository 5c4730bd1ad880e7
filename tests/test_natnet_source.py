"""NatNet: frame codec, Motive Y-up -> ENU, and the real bridge process against a fake Motive."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mocap_bridge.frames import AxisMap, MotiveToEnu, enu_to_motive, quat_to_matrix
from mocap_bridge.harness import BridgeProcess, Collector, client_session
from mocap_bridge.natnet import (NAT_FRAMEOFDATA, NatNetError, RigidBody, encode_frame,
                                 encode_server_info, parse_frame, parse_server_info, split_packet)
from mocap_bridge.natnet_fake import FakeNatNetServer

VERSIONS = [(2, 9), (3, 0), (3, 1), (4, 0), (4, 1)]


@pytest.mark.parametrize("ver", VERSIONS)
def test_frame_roundtrip_all_versions(ver):
    bodies = [RigidBody(3, (1.0, 0.25, -2.0), (0.0, 0.38268343, 0.0, 0.92387953), True, 0.001),
              RigidBody(9, (0.5, 0.5, 0.5), (0.0, 0.0, 0.0, 1.0), False, 0.0)]
    msg_id, payload = split_packet(encode_frame(1234, bodies, 56.789, ver))
    assert msg_id == NAT_FRAMEOFDATA
    f = parse_frame(payload, ver)
    assert f.frame_number == 1234 and f.timestamp == pytest.approx(56.789, abs=1e-5)
    assert [b.id for b in f.rigid_bodies] == [3, 9]
    assert [b.tracking_valid for b in f.rigid_bodies] == [True, ver < (2, 6) or False]
    assert f.rigid_bodies[0].pos == pytest.approx((1.0, 0.25, -2.0))


def test_truncated_and_garbage_frames_raise_or_lose_only_the_tail():
    pkt = encode_frame(5, [RigidBody(1, (1, 2, 3), (0, 0, 0, 1), True, 0.0)], 1.0, (4, 1))
    payload = split_packet(pkt)[1]
    with pytest.raises(NatNetError):
        split_packet(pkt[:-3])                      # size mismatch with the header
    with pytest.raises(NatNetError):
        parse_frame(payload[:30], (4, 1))            # inside the rigid bodies
    f = parse_frame(payload[:-60], (4, 1))           # bodies intact, suffix cut: no timestamp
    assert f.rigid_bodies[0].id == 1 and f.timestamp is None
    with pytest.raises(NatNetError):
        parse_frame(struct.pack("<iI", 1, 10 ** 9), (3, 1))
    with pytest.raises(NatNetError):
        split_packet(b"\x07")
    si = parse_server_info(split_packet(encode_server_info(natnet_version=(3, 1, 0, 0)))[1])
    assert si.app_name == "Motive" and si.natnet_version[:2] == (3, 1)


def test_motive_y_up_to_enu_default_mapping():
    conv = MotiveToEnu()
    # a body at Motive (x=1, y=0.2 up, z=-3) is ENU (1, 3, 0.2)
    x, y, z, yaw = conv((1.0, 0.2, -3.0), (0.0, 0.0, 0.0, 1.0))
    assert (x, y, z) == pytest.approx((1.0, 3.0, 0.2)) and yaw == pytest.approx(0.0)
    # rotating +90 deg about Motive's up axis (y) turns forward x into Motive -z = ENU +y
    s = math.sin(math.pi / 4)
    assert conv((0, 0, 0), (0.0, s, 0.0, s))[3] == pytest.approx(math.pi / 2)
    assert np.allclose(quat_to_matrix(0, s, 0, s) @ [1, 0, 0], [0, 0, -1])


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(-20, 20), z=st.floats(-1, 3),
       yaw=st.floats(-math.pi + 1e-6, math.pi), axes=st.sampled_from([
           AxisMap(), AxisMap(x="x", y="y", z="z"), AxisMap(x="z", y="x", z="y"),
           AxisMap(x="-x", y="z", z="y", body_forward="-z", yaw_offset_rad=0.3)]))
def test_enu_motive_roundtrip(x, y, z, yaw, axes):
    pos, q = enu_to_motive(x, y, z, yaw, axes)
    gx, gy, gz, gyaw = MotiveToEnu(axes)(pos, q)
    assert (gx, gy, gz) == pytest.approx((x, y, z), abs=1e-9)
    assert math.cos(gyaw - yaw) == pytest.approx(1.0, abs=1e-9)


def test_axis_map_rejects_degenerate():
    with pytest.raises(ValueError):
        AxisMap(x="x", y="x", z="y")
    with pytest.raises(ValueError):
        AxisMap(body_forward="w")


def test_independent_natnet_package_parses_our_frames():
    """Cross-check against the PyPI `natnet` client when it is installed (not a dependency)."""
    nn = pytest.importorskip("natnet.data_frame")
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version

    for ver in VERSIONS:
        pkt = encode_frame(42, [RigidBody(3, (1, 2, 3), (0, 0, 0, 1), True, 0.0)], 7.5, ver)
        buf = PacketBuffer(pkt)
        buf.read_uint16(), buf.read_uint16()
        df = nn.DataFrame.read_from_buffer(buf, Version(*ver))
        assert df.prefix.frame_number == 42 and df.suffix.timestamp == 7.5
        assert df.rigid_bodies[0].id_num == 3


@pytest.mark.integration
@pytest.mark.timeout(90)
@pytest.mark.parametrize("ver", [(3, 1), (4, 1)])
def test_bridge_against_fake_motive(tmp_path, ver):
    """Two rovers by rigid body id, an unmapped body, untracked frames and garbage packets."""
    srv = FakeNatNetServer(bodies=(1, 2, 7), rate_hz=120.0, version=ver,
                           untracked=lambda bid, fr: bid == 2 and fr % 10 == 3, garbage_every=25)
    srv.start()
    host, port = srv.addr
    args = ["--source", "natnet", "--natnet-server", f"{host}:{port}", "--name", "alpha=1",
            "--name", "beta=2", "--metadata", "full", "--stats-interval", "0"]
    try:
        with BridgeProcess(args, stats_json=str(tmp_path / "st.json")) as b:
            s = client_session(b.endpoint)
            col = Collector(s, ["alpha", "beta"])
            assert col.wait_for(lambda: col.count("alpha") >= 240 and col.count("beta") >= 200, 20)
            s.close()
    finally:
        srv.stop.set()
        srv.join(2)
    sent = {fr: (ts, truth, tracked) for fr, ts, truth, tracked in srv.sent}
    for name, bid in (("alpha", 1), ("beta", 2)):
        m = [x for _, x in col.msgs[name]]
        for x in m:
            ts, truth, tracked = sent[x["seq"]]     # full metadata: NatNet frame number
            assert bid in tracked
            assert x["t_capture"] == pytest.approx(ts, abs=1e-9)   # Motive timestamp
            tx, ty, tz, tyaw = truth[bid]
            assert (x["x"], x["y"], x["z"]) == pytest.approx((tx, ty, tz), abs=1e-5)
            assert math.cos(x["yaw"] - tyaw) == pytest.approx(1.0, abs=1e-9)
        t = np.array([x["t"] for x in m])
        assert np.all(np.diff(t) >= 0)             # bridge's monotonic clock
    beta_frames = {x["seq"] for _, x in col.msgs["beta"]}
    assert not any(fr % 10 == 3 for fr in beta_frames)
    st_ = b.stats()
    rej = st_["totals"]["rejected"]
    assert rej.get("untracked", 0) >= 20 and rej.get("natnet_malformed", 0) >= 2
    assert rej.get("unknown_body", 0) >= 200
    assert b.returncode == 0


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_bridge_natnet_z_up_axes_from_config(tmp_path):
    axes = AxisMap(x="x", y="y", z="z", yaw_offset_rad=0.5)
    srv = FakeNatNetServer(bodies=(4,), rate_hz=100.0, version=(4, 1), axes=axes)
    srv.start()
    host, port = srv.addr
    cfg = tmp_path / "b.yaml"
    cfg.write_text(f"""bridge:
  source: natnet
  rovers: [{{name: r4, rigid_body_id: 4}}]
  disturbance: gaussian
  natnet:
    server: "{host}:{port}"
    axes: {{x: x, y: y, z: z, yaw_offset_rad: 0.5}}
""")
    try:
        with BridgeProcess(["--config", str(cfg), "--stats-interval", "0", "--debug-fields"]) as b:
            s = client_session(b.endpoint)
            col = Collector(s, ["r4"])
            assert col.wait_for(lambda: col.count("r4") >= 150, 20)
            s.close()
    finally:
        srv.stop.set()
        srv.join(2)
    m = [x for _, x in col.msgs["r4"]]
    assert all(x["t_capture"] is None for x in m)   # receive_only
    # seq counts published messages: the first ones may precede our subscription, and while
    # zenoh sets up the new subscriber's route a sample or two right after its first can be
    # lost (seen once: 0, 3, 4, ...); from then on every frame arrives
    seq = np.array([x["seq"] for x in m])
    assert np.all(np.diff(seq[10:]) == 1), seq[:20]
    # gaussian noise around the circle of body 4 (its radius 3 m)
    r = np.hypot([x["x"] for x in m], [x["y"] for x in m])
    assert abs(np.mean(r) - 3.0) < 0.02 and 0.02 < np.std(r) < 0.045
