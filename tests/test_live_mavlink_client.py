"""MavlinkClient over a real UDP loopback link: two-way tlog, override semantics, params, ACKs.

The vehicle side here is a plain pymavlink endpoint answering like ArduPilot (not a mock of the
client: both ends speak real MAVLink over sockets)."""
import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.live.mavlink_client import RC_IGNORE, MavlinkClient, read_tlog
from rover_common.zenoh_session import free_udp_port

m = mavutil.mavlink


class MiniVehicle(threading.Thread):
    """Heartbeats at 20 Hz, answers PARAM_REQUEST_READ, COMMAND_LONG (ACK), records overrides."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.params = {"SYSID_MYGCS": 255.0, "RC1_TRIM": 1500.0}
        self.overrides = []
        self.mode, self.armed = 0, False
        self.stop = threading.Event()

    def run(self):
        nxt = 0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= nxt:
                nxt = now + 0.05
                self.conn.mav.heartbeat_send(m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             1 | (128 if self.armed else 0), self.mode, 4)
            msg = self.conn.recv_msg()
            if msg is None:
                time.sleep(0.002)
                continue
            t = msg.get_type()
            if t == "RC_CHANNELS_OVERRIDE":
                self.overrides.append((msg.get_srcSystem(), msg.chan1_raw, msg.chan2_raw, msg.chan3_raw,
                                       msg.chan8_raw, getattr(msg, "chan9_raw", 0)))
            elif t == "PARAM_REQUEST_READ":
                name = msg.param_id
                if name in self.params:
                    self.conn.mav.param_value_send(name.encode(), self.params[name], m.MAV_PARAM_TYPE_REAL32,
                                                   len(self.params), 65535)
            elif t == "COMMAND_LONG":
                if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.armed = msg.param1 == 1
                elif msg.command == m.MAV_CMD_DO_SET_MODE:
                    self.mode = int(msg.param2)
                self.conn.mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED)


def test_client_round_trip_and_tlog(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "x.tlog"
    c = MavlinkClient(f"udpin:127.0.0.1:{port}", tlog=tlog)
    v = MiniVehicle(port)
    v.start()
    try:
        c.wait_heartbeat(5.0)
        assert c.state.target_system == 1
        got = c.read_params(["SYSID_MYGCS", "RC1_TRIM", "NOPE_PARAM"], timeout_s=1.0)
        assert got == {"SYSID_MYGCS": 255.0, "RC1_TRIM": 1500.0}
        c.set_mode("HOLD")
        assert c.state.custom_mode == 4
        c.arm()
        assert c.state.armed
        for _ in range(5):
            c.send_rc_override(1600, 1550)
            time.sleep(0.01)
        c.release_rc_override()
        assert c.disarm()
        time.sleep(0.1)
        c.poll()
    finally:
        v.stop.set()
        v.join(2)
        c.close()
        c.tlog.close()
    ov = v.overrides
    assert ov[0] == (255, 1600, RC_IGNORE, 1550, RC_IGNORE, 0)   # sysid 255, others ignored
    assert ov[-1][1] == 0 and ov[-1][3] == 0                       # released
    msgs = read_tlog(tlog)
    types_out = [x.get_type() for x in msgs if x.get_srcSystem() == 255]
    types_in = [x.get_type() for x in msgs if x.get_srcSystem() == 1]
    assert types_out.count("RC_CHANNELS_OVERRIDE") == 6
    assert "COMMAND_LONG" in types_out and "PARAM_REQUEST_READ" in types_out
    assert "HEARTBEAT" in types_in and "COMMAND_ACK" in types_in and "PARAM_VALUE" in types_in
    assert c.tlog.n_out == len(types_out) and c.tlog.n_in == len(types_in)


def test_concurrent_signed_sends_keep_signing_timestamps_increasing():
    """The loop, the watchdog and the UI send from their own threads; a signing timestamp
    repeated by interleaved sends is dropped by the vehicle as a replay."""
    key = bytes(range(32))
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    rx.setup_signing(key, sign_outgoing=False)
    client = MavlinkClient(f"udpout:127.0.0.1:{port}", signing_key=key)

    def burst(k):
        for i in range(300):
            if k % 2:
                client.send_heartbeat()
            else:
                client.send_rc_override(1500 + i % 10, 1500)

    got = 0
    try:
        threads = [threading.Thread(target=burst, args=(k,)) for k in range(4)]
        for th in threads:
            th.start()
        quiet_since = None
        while True:
            msg = rx.recv_msg()
            if msg is not None:
                quiet_since = None
                got += msg.get_type() in ("HEARTBEAT", "RC_CHANNELS_OVERRIDE")
                continue
            if any(th.is_alive() for th in threads):
                time.sleep(0.001)
                continue
            # every sender is done: stop once the socket has been empty for 0.3 s
            quiet_since = quiet_since or time.monotonic()
            if time.monotonic() - quiet_since > 0.3:
                break
            time.sleep(0.005)
    finally:
        client.close()
        rx.close()
    sig = rx.mav.signing
    assert got > 0
    assert sig.badsig_count == 0 and sig.reject_count == 0, (sig.badsig_count, sig.reject_count, got)
