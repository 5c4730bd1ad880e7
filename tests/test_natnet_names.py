"""NatNet rigid bodies by Motive name: the model description codec (NAT_MODELDEF) and the real
bridge process mapping `--name ROVER=@BODY` against a fake Motive that numbers its assets."""
from __future__ import annotations

import math
import struct

import pytest

from mocap_bridge.harness import BridgeProcess, Collector, client_session
from mocap_bridge.natnet import NAT_MODELDEF, NatNetError, encode_modeldef, parse_modeldef, split_packet
from mocap_bridge.natnet_fake import FakeNatNetServer

VERSIONS = [(2, 9), (3, 0), (3, 1), (4, 0), (4, 1)]


@pytest.mark.parametrize("ver", VERSIONS)
def test_modeldef_roundtrip(ver):
    msg_id, payload = split_packet(encode_modeldef({3: "RoverA", 12: "rover b"}, ver, marker_sets=("all", "x")))
    assert msg_id == NAT_MODELDEF
    assert parse_modeldef(payload, ver) == {"RoverA": 3, "rover b": 12}


def test_modeldef_41_skips_descriptions_by_size_and_rejects_truncation():
    _, payload = split_packet(encode_modeldef({7: "R7"}, (4, 1)))
    n = struct.unpack_from("<i", payload)[0]
    plate = struct.pack("<ii", 3, 5) + b"abcde"       # a force plate this parser does not read
    payload2 = struct.pack("<i", n + 1) + plate + payload[4:]
    assert parse_modeldef(payload2, (4, 1)) == {"R7": 7}
    with pytest.raises(NatNetError):
        parse_modeldef(payload[:-6], (4, 1))
    with pytest.raises(NatNetError):
        parse_modeldef(struct.pack("<i", 10 ** 9), (4, 1))


@pytest.mark.integration
@pytest.mark.parametrize("ver", [(3, 1), (4, 1)])
def test_bridge_maps_a_rover_by_rigid_body_name(ver):
    srv = FakeNatNetServer(bodies=(5, 9), rate_hz=100.0, version=ver, names={5: "Other", 9: "RoverA"})
    srv.start()
    host, port = srv.addr
    args = ["--source", "natnet", "--natnet-server", f"{host}:{port}", "--name", "alpha=@RoverA",
            "--name", "beta=5", "--metadata", "full", "--stats-interval", "0"]
    try:
        with BridgeProcess(args) as b:
            s = client_session(b.endpoint)
            col = Collector(s, ["alpha", "beta"])
            assert col.wait_for(lambda: col.count("alpha") >= 100 and col.count("beta") >= 100, 20)
            s.close()
    finally:
        srv.stop.set()
        srv.join(2)
    assert srv.modeldef_requests >= 1
    sent = {fr: truth for fr, _, truth, _ in srv.sent}
    for name, bid in (("alpha", 9), ("beta", 5)):
        for _, x in col.msgs[name]:
            tx, ty, tz, tyaw = sent[x["seq"]][bid]
            assert (x["x"], x["y"]) == pytest.approx((tx, ty), abs=1e-5)
            assert math.cos(x["yaw"] - tyaw) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.integration
def test_cli_rejects_an_empty_body_name():
    import subprocess

    from rover_common.procs import command

    r = subprocess.run(command("mocap-bridge", "--source", "natnet", "--name", "alpha=@"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "empty rigid body name" in r.stderr
