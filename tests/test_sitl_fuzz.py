"""Garbage never crashes rover-sitl: random bytes and random well-formed MAVLink messages
(hypothesis) over TCP and UDP; afterwards the vehicle still answers and exits cleanly with no
handler errors."""
from __future__ import annotations

import random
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

RADIO_TIMEOUT_S = 0.5
"""ArduPilot Rover zeroes throttle after no RC frame for 500 ms (design/ardupilot_rover.md,
radio failsafe; PR #11201)."""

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


GCS_HANDLED = ["HEARTBEAT", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "PARAM_VALUE", "STATUSTEXT",
               "COMMAND_ACK", "AUTOPILOT_VERSION", "ATTITUDE", "LOCAL_POSITION_NED",
               "SYSTEM_TIME", "TIMESYNC"]


@st.composite
def messages(draw, handled=HANDLED):
    name = draw(st.one_of(st.sampled_from(handled), st.sampled_from(sorted(CLASSES))))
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


def _answered(send, receive, mav, timeout_s: float = 20.0) -> int:
    """Send TIMESYNC requests (packed by `mav`) through `send(bytes)` until `receive()` (bytes, or
    b"" when nothing is there yet) yields an answer to one of them; -> how many were sent.

    The SITL reads a link in order, so the answer shows that it has read and handled everything
    sent before. A request can be swallowed while the parser skips a broken frame: hence the
    repeats. Each request carries a fresh random ts1: pymavlink's robust parser skips a broken
    frame's whole claimed length, so a 0xFD or 0xFE inside a ts1 repeated in every request can
    restart it at the same false marker in each one and never decode another. Reading also
    empties the socket, so a close after this loses no unread input."""
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    rng = random.Random(time.monotonic_ns())
    asked: set[int] = set()
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        ts1 = rng.getrandbits(62) | 1
        asked.add(ts1)
        send(mavlink.MAVLink_timesync_message(0, ts1).pack(mav))
        t_next = time.monotonic() + 0.1
        while time.monotonic() < t_next:
            for m in rx.parse_buffer(receive()) or []:
                if m.get_type() == "TIMESYNC" and m.ts1 in asked and m.tc1 != 0:
                    return len(asked)
    raise AssertionError(f"no answer to {len(asked)} TIMESYNC requests in {timeout_s:g} s")


def _tcp_receiver(sock):
    sock.settimeout(0.02)

    def receive() -> bytes:
        try:
            data = sock.recv(65536)
        except socket.timeout:
            return b""
        assert data, "the SITL closed the connection"
        return data
    return receive


def _udp_receiver(sock):
    sock.settimeout(0.02)

    def receive() -> bytes:
        try:
            return sock.recvfrom(65536)[0]
        except socket.timeout:
            return b""
    return receive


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
        syncs = _answered(sock.sendall, _tcp_receiver(sock), mavlink.MAVLink(None, 255, 190))
    finally:
        sock.close()
    out = _check_alive_and_stop(s)
    assert "rx_bad=0" not in out  # the garbage was seen and rejected, not missed
    rx = int(re.search(r" rx=(\d+)", out).group(1))
    assert rx > 100 + syncs, out  # and well-formed messages were decoded and handled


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
        # still answering, after every datagram before the request was handled
        _answered(lambda b: gcs.sendto(b, sitl_addr), _udp_receiver(gcs), mavlink.MAVLink(None, 255, 190))
        gcs.settimeout(2)
        assert gcs.recvfrom(65536)  # still sending
    finally:
        gcs.close()
    _check_alive_and_stop(s)


def _servo3(m, timeout=3.0):
    msg = recv(m, "SERVO_OUTPUT_RAW", timeout, lambda x: x.get_srcSystem() == 1)
    return None if msg is None else msg.servo3_raw


def test_fuzz_while_driving_then_the_rover_stops(tmp_path):
    """Random messages from the GCS's own sysid and others interleaved with full-throttle
    overrides: no handler error, and once the overrides stop the throttle servo is back at
    neutral within the radio timeout (0.5 s) of the vehicle's clock.

    The bound is on the vehicle's clock, as ArduPilot's failsafe timers are: the time of the
    last override's receipt is a TIMESYNC answered right after it on the same link, the time
    of the neutral output is its SERVO_OUTPUT_RAW stamp. A starved machine (four test workers
    on two cores) delays both by wall-clock seconds, so the wall clock only bounds the wait."""
    s = SitlProc(["--no-zenoh"], tmp_path)
    gcs = s.connect()
    from test_sitl_support import command, set_interval
    set_interval(gcs, 36, 20)  # SERVO_OUTPUT_RAW
    gcs.mav.set_mode_send(1, 1, 0)
    assert command(gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989).result == 0
    raw = socket.create_connection(("127.0.0.1", s.tcp), timeout=5)
    drive = lambda: gcs.mav.rc_channels_override_send(  # noqa: E731
        1, 1, 1500, 65535, 1900, *[65535] * 5)

    @settings(max_examples=120, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(messages())
    def feed(item):
        msg, sysid, compid = item
        if msg.get_type() in ("PARAM_SET", "SET_MODE", "COMMAND_LONG", "COMMAND_INT",
                              "SETUP_SIGNING", "RC_CHANNELS_OVERRIDE") and sysid == 255:
            sysid = 42  # the GCS's own commands stay the GCS's; others may try anything
        try:
            raw.sendall(_packed(msg, sysid, compid))
        except Exception:
            return
        drive()

    try:
        feed()
        drive()
        end = time.time() + 20     # a wait for the condition, not a bound
        while time.time() < end and (_servo3(gcs) or 0) < 1600:
            drive()
        assert (_servo3(gcs) or 0) > 1600, "the fuzzed vehicle no longer drives"
        drive()
        gcs.mav.timesync_send(0, 424242)
        sync = recv(gcs, "TIMESYNC", 20, lambda x: x.ts1 == 424242 and x.tc1 > 0)
        assert sync is not None, "no TIMESYNC answer"
        t_last_s = sync.tc1 / 1e9
        neutral = recv(gcs, "SERVO_OUTPUT_RAW", 30, lambda x: x.get_srcSystem() == 1
                       and x.time_usec / 1e6 >= t_last_s and x.servo3_raw == 1500)
        assert neutral is not None, "throttle not at neutral after the overrides stopped"
        # one telemetry period (20 Hz) and one loop step of slack beyond the timeout
        assert neutral.time_usec / 1e6 - t_last_s <= RADIO_TIMEOUT_S + 0.1
    finally:
        raw.close()
        gcs.close()
    _check_alive_and_stop(s)


def test_fuzz_signed_vehicle_drops_unsigned_and_forged(tmp_path):
    """With a key set: random unsigned frames, frames signed with another key and random
    messages correctly signed are all survived; the unsigned and forged ones are counted and
    none of them changes a parameter."""
    from rover_common.signing_key import save_key, signing_timestamp
    key, bad = bytes(range(32)), bytes(range(1, 33))
    save_key(tmp_path / "sitl.key", key)
    s = SitlProc(["--no-zenoh", "--speedup", "5"], tmp_path, wipe=False)
    sock = socket.create_connection(("127.0.0.1", s.tcp), timeout=5)
    good = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    good.signing.secret_key, good.signing.sign_outgoing = key, True
    good.signing.timestamp, good.signing.link_id = signing_timestamp(), 3
    forger = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    forger.signing.secret_key, forger.signing.sign_outgoing = bad, True
    forger.signing.timestamp = 2 ** 47  # far future: must not lock out the genuine stream

    @settings(max_examples=150, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(messages(), st.sampled_from(["unsigned", "forged", "signed"]))
    def feed(item, how):
        msg, sysid, compid = item
        if how == "signed" and msg.get_type() in ("PARAM_SET", "SETUP_SIGNING"):
            how = "forged"  # keep the parameters and the key for the checks below
        try:
            if how == "unsigned":
                data = _packed(msg, sysid, compid)
            else:
                data = msg.pack(good if how == "signed" else forger)
        except Exception:
            return
        sock.sendall(data)

    try:
        feed()
        forger.srcSystem = 255
        sock.sendall(mavlink.MAVLink_param_set_message(1, 1, b"FS_TIMEOUT", 9.0, 9).pack(forger))
        _answered(sock.sendall, _tcp_receiver(sock), good)  # signed: every frame before it handled
    finally:
        sock.close()
    from gcs.live.mavlink_client import MavlinkClient
    gcs = MavlinkClient(f"tcp:127.0.0.1:{s.tcp}", signing_key=key)
    try:
        gcs.wait_heartbeat(10)
        assert gcs.read_params(["FS_TIMEOUT"], 3.0).get("FS_TIMEOUT") == pytest.approx(1.5)
    finally:
        gcs.close()
    code, out, err = s.stop()
    assert code == 0 and "handler_errors=0" in out and "Traceback" not in err, out + err
    assert int(re.search(r"unsigned_rejected=(\d+)", out).group(1)) > 50, out


def test_gcs_client_fed_by_a_hostile_vehicle_socket():
    """The GCS client on a real TCP socket whose far end sends random bytes, random messages and
    genuine heartbeats: poll() never raises, garbage is counted, the heartbeats are seen; with a
    signing key, unsigned heartbeats are counted and ignored."""
    from gcs.live.mavlink_client import MavlinkClient
    from rover_common.signing_key import signing_timestamp

    for signed in (False, True):
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        client = MavlinkClient(f"tcp:127.0.0.1:{port}",
                               signing_key=bytes(32 * [7]) if signed else None)
        conn, _ = srv.accept()
        vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hb = mavlink.MAVLink_heartbeat_message(10, 3, 193, 0, 4, 3)

        @settings(max_examples=80, deadline=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(st.one_of(st.binary(min_size=1, max_size=300), messages(GCS_HANDLED)))
        def feed(item):
            try:  # mostly from the vehicle's own sysid, so the client's handlers run
                data = item if isinstance(item, bytes) else _packed(
                    item[0], 1 if item[1] != 42 else 42, item[2])
            except Exception:
                return
            conn.sendall(data + hb.pack(vehicle))
            client.poll()

        try:
            feed()
            # a last STATUSTEXT, signed like the genuine stream: once the client has it, it has
            # read everything sent before it
            last = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            if signed:
                last.signing.secret_key, last.signing.sign_outgoing = bytes(32 * [7]), True
                last.signing.timestamp = signing_timestamp()
            conn.sendall(mavlink.MAVLink_statustext_message(6, b"end of the fuzz").pack(last))
            end = time.time() + 20
            while (time.time() < end
                   and not any(t == "end of the fuzz" for _, _, t in client.state.statustexts)):
                client.poll()
                time.sleep(0.01)
            assert any(t == "end of the fuzz" for _, _, t in client.state.statustexts)
            st_ = client.state
            if signed:
                assert st_.heartbeats == 0 and st_.unsigned_rejected > 60
            else:
                assert st_.heartbeats > 60 and st_.target_system == 1
                assert st_.bad_data > 0
        finally:
            client.close()
            conn.close()
            srv.close()
