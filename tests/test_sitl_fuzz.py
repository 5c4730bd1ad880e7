"""Garbage never crashes rover-sitl: random bytes and random well-formed MAVLink messages
(hypothesis) over TCP and UDP; afterwards the vehicle still answers and exits cleanly with no
handler errors."""
from __future__ import annotations

import re
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.zenoh_session import free_udp_port
from test_sitl_support import SitlProc, recv

pytestmark = pytest.mark.integration

HANDLED = ["COMMAND_LONG", "COMMAND_INT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
           "PARAM_SET", "RC_CHANNELS_OVERRIDE", "SET_MODE", "REQUEST_DATA_STREAM", "TIMESYNC",
           "SYSTEM_TIME", "MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_REQUEST_INT",
           "MISSION_CLEAR_ALL", "FILE_TRANSFER_PROTOCOL", "HEARTBEAT"]
CLASSES = {c.msgname: c for c in mavlink.mavlink_map.values()}
_INT = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
        "int16_t": (-32768, 32767), "uint32_t": (0, 2 ** 32 - 1),
        "int32_t": (-2 ** 31, 2 ** 31 - 1),
        "uint64_t": (0, 2 ** 64 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1)}


def _scalar(t):
    if t in _INT:
        lo, hi = _INT[t]
        return st.one_of(st.sampled_from([lo, hi, 0, 1]), st.integers(lo, hi))
    return st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def messages(draw):
    name = draw(st.one_of(st.sampled_from(HANDLED), st.sampled_from(sorted(CLASSES))))
    cls = CLASSES[name]
    args = []
    for f, t in zip(cls.fieldnames, cls.fieldtypes):
        n = cls.array_lengths[cls.ordered_fieldnames.index(f)]
        if f == "target_system":
            args.append(draw(st.sampled_from([0, 1, 1, 7])))
        elif t == "char":
            args.append(draw(st.binary(max_size=max(n, 1))))
        elif n:
            args.append(draw(st.lists(_scalar(t), min_size=n, max_size=n)))
        else:
            args.append(draw(_scalar(t)))
    return cls(*args), draw(st.sampled_from([255, 255, 1, 42])), draw(st.integers(0, 255))


def _packed(msg, sysid, compid):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return msg.pack(mav)


def _check_alive_and_stop(s):
    assert s.alive()
    if s.tcp is not None:
        m = s.connect()  # a fresh channel (fuzzing may legitimately change stream rates)
        m.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        assert recv(m, "PARAM_VALUE", 5, lambda p: p.param_id == "SYSID_MYGCS") is not None
        m.close()
    code, out, err = s.stop()
    assert code == 0, err
    assert "handler_errors=0" in out and "Traceback" not in err, out + err
    return out


def test_random_bytes_and_messages_over_tcp(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "5"], tmp_path)
    sock = socket.create_connection(("127.0.0.1", s.tcp), timeout=5)

    @settings(max_examples=250, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.one_of(st.binary(min_size=1, max_size=300), messages()))
    def feed(item):
        if isinstance(item, bytes):
            data = item
        else:
            try:
                data = _packed(*item)
            except Exception:  # the codec refuses some random values: skip those
                return
        sock.sendall(data)

    try:
        feed()
        # a MAVLink2 frame with a valid header but broken CRC, and a truncated one
        sock.sendall(bytes([0xFD, 9, 0, 0, 0, 255, 190, 0, 0, 0]) + b"\x00" * 11)
        sock.sendall(bytes([0xFE, 200, 0, 255, 190, 76]) + b"\x01" * 10)
        time.sleep(0.5)
    finally:
        sock.close()
    out = _check_alive_and_stop(s)
    assert "rx_bad=0" not in out  # the garbage was seen and rejected, not missed
    rx = int(re.search(r" rx=(\d+)", out).group(1))
    assert rx > 100, out  # and well-formed messages were decoded and handled


def test_random_messages_over_udp(tmp_path):
    port = free_udp_port()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", port))
    gcs.settimeout(5)
    s = SitlProc(["--no-zenoh", "--speedup", "5", "--udp-out", f"127.0.0.1:{port}"], tmp_path)
    _, sitl_addr = gcs.recvfrom(65536)  # telemetry arrives: learn the SITL's port

    @settings(max_examples=150, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.one_of(st.binary(min_size=1, max_size=280), messages()))
    def feed(item):
        try:
            data = item if isinstance(item, bytes) else _packed(*item)
        except Exception:
            return
        gcs.sendto(data, sitl_addr)

    try:
        feed()
        time.sleep(0.5)
        gcs.settimeout(2)
        assert gcs.recvfrom(65536)  # still sending
    finally:
        gcs.close()
    _check_alive_and_stop(s)
