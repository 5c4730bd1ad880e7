"""UDP telemetry link: the SITL sends to a GCS listening with `udpin:` and obeys its replies;
datagrams from any other address/port are not obeyed. Several TCP clients at once."""
from __future__ import annotations

import socket

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.zenoh_session import free_udp_port
from test_sitl_support import SitlProc, command, recv, wait_boot_time

pytestmark = pytest.mark.integration
M = mavutil.mavlink


def test_udp_out_to_gcs_and_replies_accepted(tmp_path):
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                     source_component=190)
    s = SitlProc(["--no-zenoh", "--no-tcp", "--udp-out", f"127.0.0.1:{port}", "--speedup", "2"],
                 tmp_path)
    try:
        hb = gcs.wait_heartbeat(timeout=10)
        assert hb is not None and hb.type == 10 and hb.get_srcSystem() == 1
        local = int(s.fields["udp_local"])
        assert gcs.port.getsockname()[1] == port
        gcs.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        p = recv(gcs, "PARAM_VALUE", 5, lambda x: x.param_id == "SYSID_MYGCS")
        assert p is not None and p.param_value == 255
        # a datagram from another port is ignored (a spoofed COMMAND_LONG gets no ACK)
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rogue.bind(("127.0.0.1", 0))
        rmav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        rogue.sendto(rmav.command_long_encode(1, 1, 31998, 0, 0, 0, 0, 0, 0, 0, 0).pack(rmav),
                     ("127.0.0.1", local))
        rogue.close()
        assert recv(gcs, "COMMAND_ACK", 1.0, lambda a: a.command == 31998) is None
        gcs.set_mode("MANUAL")
        assert recv(gcs, "COMMAND_ACK", 5, lambda a: a.command == 176).result == 0
        ack = command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == 0
        assert recv(gcs, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1 and h.base_mode & 128)
    finally:
        code, out, err = s.stop()
        gcs.close()
    assert code == 0, err


def test_several_tcp_clients_at_once(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    try:
        clients = [s.connect(sysid=250 + i) for i in range(3)]
        for c in clients:
            assert recv(c, "ATTITUDE", 5) is not None
        ack = command(clients[1], M.MAV_CMD_DO_SET_MODE, 1, 4)
        assert ack.result == 0
        for c in clients:  # every client sees the new mode
            assert recv(c, "HEARTBEAT", 5, lambda h: h.get_srcSystem() == 1
                        and h.custom_mode == 4) is not None
        clients[0].close()
        # a TIMESYNC answered on another client after the close: the SITL's loop has also seen the
        # closed connection (its end-of-file was there first); the HEARTBEAT comes after that
        wait_boot_time(clients[2])
        assert recv(clients[2], "HEARTBEAT", 5) is not None
    finally:
        code, out, err = s.stop()
    assert code == 0, err
