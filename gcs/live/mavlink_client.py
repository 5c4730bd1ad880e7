"""MAVLink client side of the GCS (contracts section 7, ardupilot_rover.md sections 2-4).

One `MavlinkClient` per vehicle on a pymavlink connection string (``tcp:HOST:PORT``,
``udpin:HOST:PORT``, ``udpout:HOST:PORT``, a serial device ``/dev/ttyUSB0[,BAUD]``). Every
message, both directions, goes to a `TlogWriter` (the ``.tlog`` format MAVProxy and pymavlink
read: 8-byte big-endian microsecond timestamp, then the raw packet). pymavlink logs only what it
receives, and not at all on UDP, so both the parser's callback and the sender's callback are
hooked here.

Signing (`signing_key`, 32 bytes; `rover_common.signing_key` reads the key file): every
message sent is signed (MAVLink2), and incoming packets without a valid signature are dropped
and counted (`VehicleState.unsigned_rejected`), except RADIO_STATUS and RADIO, as MAVProxy's
signing module accepts them; `setup_signing()` hands the key to the vehicle (SETUP_SIGNING).

The client is single-threaded and non-blocking: the caller's loop calls `poll()` often; the
blocking helpers (`wait_heartbeat`, `read_params`, `set_mode`, `arm`) poll internally and are
meant for set-up and shut-down only.
"""
from __future__ import annotations

import math
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

os.environ.setdefault("MAVLINK20", "1")  # RC_CHANNELS_OVERRIDE extensions, PARAM names etc.
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

# RC_CHANNELS_OVERRIDE semantics (ardupilot_rover.md 3.1): ch1-8 UINT16_MAX = ignore, 0 = release;
# ch9-18 0 (or UINT16_MAX) = ignore, UINT16_MAX-1 = release.
RC_IGNORE = 65535
RC_RELEASE = 0
RC_EXT_IGNORE = 0
RC_EXT_RELEASE = 65534

ROVER_MODES = {"MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "AUTO": 10,
               "RTL": 11, "SMART_RTL": 12, "GUIDED": 15, "INITIALISING": 16}
ROVER_MODE_NAMES = {v: k for k, v in ROVER_MODES.items()}

GCS_SYSID = 255
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER; ArduPilot does not check the component


class MavlinkError(RuntimeError):
    """A MAVLink step failed (no heartbeat, command refused, parameter missing, link lost)."""


class TlogWriter:
    """Thread-safe ``.tlog`` writer: ``>Q`` microseconds since the epoch + packet bytes.

    The low two bits of the stamp carry the link number in pymavlink's reader; we keep them 0.
    Flushed after every message so a crash loses nothing.
    """

    def __init__(self, path: str | Path, flush_every: int = 1):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb")
        self._lock = threading.Lock()
        self._n = 0
        self._flush_every = max(1, flush_every)
        self.n_in = 0
        self.n_out = 0

    def write(self, packet: bytes, outgoing: bool, t_unix_s: float | None = None) -> None:
        usec = int((time.time() if t_unix_s is None else t_unix_s) * 1e6) & ~3
        with self._lock:
            if self._fh.closed:
                return
            self._fh.write(struct.pack(">Q", usec) + bytes(packet))
            self._n += 1
            if outgoing:
                self.n_out += 1
            else:
                self.n_in += 1
            if self._n % self._flush_every == 0:
                self._fh.flush()

    def flush(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.flush()
                self._fh.close()


@dataclass
class VehicleState:
    """What the client knows about the vehicle (wall times are `time.monotonic()`)."""

    target_system: int = 0
    target_component: int = 0
    last_heartbeat_wall: float = math.nan
    heartbeats: int = 0
    vehicle_type: int = -1
    autopilot: int = -1
    custom_mode: int = -1
    base_mode: int = 0
    system_status: int = -1
    armed: bool = False
    servo_pwm: dict[int, int] = field(default_factory=dict)   # SERVOn output (us), from SERVO_OUTPUT_RAW
    servo_time_usec: int = -1
    servo_wall: float = math.nan
    rc_channels: dict[int, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    param_types: dict[str, int] = field(default_factory=dict)
    param_count: int = -1
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)
    acks: list[tuple[int, int, int]] = field(default_factory=list)   # (n, command, result)
    n_acks: int = 0
    autopilot_version: object | None = None
    msg_counts: dict[str, int] = field(default_factory=dict)
    msg_first_wall: dict[str, float] = field(default_factory=dict)
    msg_last_wall: dict[str, float] = field(default_factory=dict)
    time_boot_ms: int = -1
    vehicle_time_s: float = -math.inf    # latest vehicle boot-clock time seen in telemetry (s)
    bad_data: int = 0
    unsigned_rejected: int = 0

    @property
    def mode_name(self) -> str:
        return ROVER_MODE_NAMES.get(self.custom_mode, str(self.custom_mode))

    def rate_hz(self, msg_type: str) -> float:
        """Mean wall-clock rate of a message type since it was first seen."""
        n = self.msg_counts.get(msg_type, 0)
        if n < 2:
            return 0.0
        span = self.msg_last_wall[msg_type] - self.msg_first_wall[msg_type]
        return (n - 1) / span if span > 0 else 0.0


def is_autopilot_heartbeat(m) -> bool:
    """A HEARTBEAT from a vehicle, not a GCS/companion (pymavlink `probably_vehicle_heartbeat`)."""
    return (m.get_type() == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            and m.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GIMBAL,
                               mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_ONBOARD_CONTROLLER))


class MavlinkClient:
    """A GCS-side MAVLink link with two-way tlog logging and vehicle state tracking."""

    def __init__(self, url: str, tlog: str | Path | TlogWriter | None = None,
                 source_system: int = GCS_SYSID, source_component: int = GCS_COMPID,
                 baud: int = 57600, connect_timeout_s: float = 10.0,
                 on_message: Callable | None = None, signing_key: bytes | None = None):
        self.url = url
        self.source_system = source_system
        self.tlog = tlog if isinstance(tlog, TlogWriter) or tlog is None else TlogWriter(tlog)
        self.state = VehicleState()
        self.on_message = on_message
        self.sent_counts: dict[str, int] = {}
        self._closed = False
        self.conn = self._open(url, source_system, source_component, baud, connect_timeout_s)
        # MAVLink2 dialect has ch9-18 (pymavlink picks the dialect at import from MAVLINK20)
        self._v2_override = "chan9_raw" in getattr(
            self.conn.mav, "rc_channels_override_encode")(0, 0, *[0] * 8).get_fieldnames()
        self.conn.mav.set_send_callback(self._on_send)
        self.conn.mav.set_callback(self._on_parsed)
        self._serialise_sends()
        self.signing_key = None
        if signing_key is not None:
            self.enable_signing(signing_key)

    def _serialise_sends(self) -> None:
        """One send at a time: pymavlink's `MAVLink.send` bumps the sequence number and the
        signing timestamp, then writes, with no lock of its own, and the loop, the watchdog and
        the UI send from different threads. Interleaved sends would repeat a signing timestamp,
        which the vehicle drops as a replay (tests/test_live_mavlink_client.py guards it)."""
        raw_send = self.conn.mav.send
        lock = threading.RLock()

        def send(*a, **kw):
            with lock:
                return raw_send(*a, **kw)

        self.conn.mav.send = send

    # --- signing ----------------------------------------------------------------------------
    def enable_signing(self, key: bytes) -> None:
        """Sign everything sent from now on; drop unsigned input (RADIO_STATUS/RADIO excepted)."""
        from rover_common.signing_key import harden_signature_check, signing_timestamp

        if len(key) != 32:
            raise MavlinkError("a MAVLink signing key is 32 bytes")
        self.signing_key = bytes(key)
        unsigned_ok = {mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO}
        self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                allow_unsigned_callback=lambda mav, mid: mid in unsigned_ok,
                                initial_timestamp=signing_timestamp())
        harden_signature_check(self.conn.mav)

    def setup_signing(self, key: bytes) -> None:
        """SETUP_SIGNING: give the vehicle `key` (sent signed with it), then sign with it.

        A vehicle that already has a different key drops this (it is not signed with its key);
        the caller confirms with `wait_signed_heartbeat`."""
        from rover_common.signing_key import signing_timestamp

        self.enable_signing(key)
        self.conn.mav.setup_signing_send(self.state.target_system, self.state.target_component,
                                         list(self.signing_key), signing_timestamp())

    def wait_signed_heartbeat(self, timeout_s: float = 5.0) -> bool:
        """True once a HEARTBEAT with a valid signature arrives (needs a key)."""
        if self.signing_key is None:
            return False
        n0 = self.state.heartbeats
        good0 = self.conn.mav.signing.goodsig_count
        return self._wait(lambda: self.state.heartbeats > n0
                          and self.conn.mav.signing.goodsig_count > good0, timeout_s,
                          self.send_heartbeat, 1.0)

    # --- connection -------------------------------------------------------------------------
    @staticmethod
    def _open(url, sysid, compid, baud, timeout_s):
        deadline = time.monotonic() + timeout_s
        last = None
        while True:
            try:
                if url.startswith("tcp:"):
                    return mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                                      retries=0, autoreconnect=False)
                return mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                                  baud=baud)
            except (OSError, ConnectionError) as e:  # TCP not listening yet: retry until timeout
                last = e
                if time.monotonic() > deadline:
                    raise MavlinkError(f"cannot connect to {url}: {e}") from None
                time.sleep(0.1)
            except Exception as e:  # pymavlink raises bare Exceptions for bad URLs
                if last is None and time.monotonic() <= deadline and "Connection refused" in str(e):
                    time.sleep(0.1)
                    continue
                raise MavlinkError(f"cannot open {url}: {e}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.conn.close()
        except Exception:
            pass
        if self.tlog is not None:
            self.tlog.flush()

    # --- logging hooks ----------------------------------------------------------------------
    def _on_send(self, msg) -> None:
        t = msg.get_type()
        self.sent_counts[t] = self.sent_counts.get(t, 0) + 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), outgoing=True)

    def _on_parsed(self, msg) -> None:
        if msg.get_type() == "BAD_DATA":
            if self.signing_key is not None and "signature" in str(getattr(msg, "reason", "")):
                self.state.unsigned_rejected += 1
            else:
                self.state.bad_data += 1
            return
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf(), outgoing=False)

    # --- receive ----------------------------------------------------------------------------
    def poll(self, max_msgs: int = 500) -> int:
        """Read and handle every message waiting (non-blocking); returns how many."""
        n = 0
        while n < max_msgs:
            try:
                m = self.conn.recv_msg()
            except (OSError, ConnectionError):
                break
            except Exception:  # malformed input must never kill the loop (counted)
                self.state.bad_data += 1
                continue
            if m is None:
                break
            n += 1
            self._handle(m)
        return n

    def _handle(self, m) -> None:
        st = self.state
        t = m.get_type()
        if t == "BAD_DATA":
            return
        now = time.monotonic()
        st.msg_counts[t] = st.msg_counts.get(t, 0) + 1
        st.msg_first_wall.setdefault(t, now)
        st.msg_last_wall[t] = now
        src = m.get_srcSystem()
        if t == "HEARTBEAT":
            if not is_autopilot_heartbeat(m):
                return
            if st.target_system == 0:
                st.target_system, st.target_component = src, m.get_srcComponent()
            if src != st.target_system:
                return
            st.last_heartbeat_wall = now
            st.heartbeats += 1
            st.vehicle_type, st.autopilot = m.type, m.autopilot
            st.custom_mode, st.base_mode, st.system_status = m.custom_mode, m.base_mode, m.system_status
            st.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif st.target_system and src != st.target_system:
            return
        elif t == "SERVO_OUTPUT_RAW":
            if getattr(m, "port", 0) == 0:
                st.servo_pwm = {i: getattr(m, f"servo{i}_raw") for i in range(1, 9)}
                st.servo_time_usec = m.time_usec
                st.servo_wall = now
        elif t == "RC_CHANNELS":
            st.rc_channels = {i: getattr(m, f"chan{i}_raw") for i in range(1, 9)}
        elif t == "PARAM_VALUE":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            st.params[name] = float(m.param_value)
            st.param_types[name] = m.param_type
            st.param_count = m.param_count
        elif t == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            st.statustexts.append((now, m.severity, text.rstrip("\x00")))
            del st.statustexts[:-200]
        elif t == "COMMAND_ACK":
            st.n_acks += 1
            st.acks.append((st.n_acks, m.command, m.result))
            del st.acks[:-50]
        elif t == "AUTOPILOT_VERSION":
            st.autopilot_version = m
        tb = getattr(m, "time_boot_ms", None)
        if isinstance(tb, int) and tb > 0:
            st.time_boot_ms = tb
            st.vehicle_time_s = max(st.vehicle_time_s, tb / 1e3)
        if t == "SERVO_OUTPUT_RAW" and m.time_usec > 0:
            st.vehicle_time_s = max(st.vehicle_time_s, m.time_usec / 1e6)
        if self.on_message is not None:
            self.on_message(m)

    def heartbeat_age_s(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        return now - self.state.last_heartbeat_wall if self.state.heartbeats else math.inf

    def _wait(self, cond: Callable[[], bool], timeout_s: float, tick: Callable[[], None] | None = None,
              every_s: float = 0.0) -> bool:
        """Poll until `cond()` or timeout; `tick()` runs every `every_s` (e.g. a re-send)."""
        deadline = time.monotonic() + timeout_s
        next_tick = 0.0
        while True:
            now = time.monotonic()
            if tick is not None and now >= next_tick:
                tick()
                next_tick = now + every_s if every_s > 0 else math.inf
            self.poll()
            if cond():
                return True
            if now > deadline:
                return False
            try:
                self.conn.select(0.005)
            except Exception:
                time.sleep(0.005)

    def wait_heartbeat(self, timeout_s: float = 10.0) -> VehicleState:
        """Wait for a vehicle HEARTBEAT (sending ours at 1 Hz so UDP/`udpout` peers learn us)."""
        ok = self._wait(lambda: self.state.heartbeats > 0, timeout_s, self.send_heartbeat, 1.0)
        if not ok:
            raise MavlinkError(f"no HEARTBEAT from a vehicle on {self.url} within {timeout_s:g} s")
        return self.state

    # --- send -------------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mavlink.MAV_STATE_ACTIVE)

    def send_rc_override(self, ch1: int, ch3: int) -> None:
        """Steering on ch1, throttle on ch3; every other channel "ignore" (UINT16_MAX on 1-8,
        0 on 9-18), so a driven mode channel can never change the mode (mavros#463)."""
        ch = [RC_IGNORE] * 8
        ch[0] = int(ch1)
        ch[2] = int(ch3)
        ext = [RC_EXT_IGNORE] * 10 if self._v2_override else []
        self.conn.mav.rc_channels_override_send(self.state.target_system, self.state.target_component,
                                                *ch, *ext)

    def release_rc_override(self) -> None:
        """Hand ch1/ch3 back (0 = release on ch1-8); other channels untouched (ignore)."""
        self.send_rc_override(RC_RELEASE, RC_RELEASE)

    def command_long(self, command: int, p: Iterable[float] = (), timeout_s: float = 2.0,
                     retries: int = 3) -> int | None:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; the result, or None without an ACK."""
        params = list(p) + [0.0] * (7 - len(list(p)))
        for attempt in range(retries):
            n_before = self.state.n_acks
            self.conn.mav.command_long_send(self.state.target_system, self.state.target_component,
                                            command, attempt, *params[:7])
            got: list[int] = []

            def acked() -> bool:
                for n, c, r in self.state.acks:
                    if n > n_before and c == command:
                        got.append(r)
                        return True
                return False
            if self._wait(acked, timeout_s / retries):
                return got[0]
        return None

    def set_mode(self, mode: str | int, timeout_s: float = 3.0) -> None:
        """Enter a Rover mode: COMMAND_LONG DO_SET_MODE, falling back to SET_MODE (Rover 3.x);
        confirmed by the HEARTBEAT's custom_mode."""
        num = ROVER_MODES[mode.upper()] if isinstance(mode, str) else int(mode)
        if self.state.custom_mode == num:
            return
        res = self.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, num], timeout_s / 2)
        if res not in (None, mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED):
            raise MavlinkError(f"mode change to {ROVER_MODE_NAMES.get(num, num)} refused "
                               f"(result {res}){self._last_text()}")

        def resend():
            self.conn.mav.set_mode_send(self.state.target_system,
                                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, num)
        ok = self._wait(lambda: self.state.custom_mode == num, timeout_s,
                        None if res == mavlink.MAV_RESULT_ACCEPTED else resend, 0.5)
        if not ok:
            raise MavlinkError(f"vehicle did not enter {ROVER_MODE_NAMES.get(num, num)} "
                               f"(still {self.state.mode_name}){self._last_text()}")

    def arm(self, timeout_s: float = 3.0, force: bool = False) -> None:
        if self.state.armed:
            return
        res = self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1, 2989 if force else 0],
                                timeout_s / 2)
        if res != mavlink.MAV_RESULT_ACCEPTED:
            raise MavlinkError(f"arming refused (result {res}){self._last_text()}")
        if not self._wait(lambda: self.state.armed, timeout_s):
            raise MavlinkError("vehicle acknowledged arming but its HEARTBEAT is not armed")

    def disarm(self, timeout_s: float = 2.0, force: bool = False) -> bool:
        res = self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196 if force else 0],
                                timeout_s / 2)
        if res != mavlink.MAV_RESULT_ACCEPTED:
            return False
        return self._wait(lambda: not self.state.armed, timeout_s)

    def _last_text(self) -> str:
        if not self.state.statustexts:
            return ""
        return f"; vehicle says: {self.state.statustexts[-1][2]!r}"

    def read_params(self, names: Iterable[str], timeout_s: float = 5.0,
                    resend_s: float = 0.5) -> dict[str, float]:
        """PARAM_REQUEST_READ by name; re-asks the missing ones every `resend_s`. A name the
        vehicle does not have gets no reply (ardupilot_rover.md 4.1): it is simply absent."""
        names = [n.upper() for n in names]
        before = {n: self.state.params.get(n) for n in names}
        for n in names:
            self.state.params.pop(n, None)

        def ask():
            for n in names:
                if n not in self.state.params:
                    self.conn.mav.param_request_read_send(self.state.target_system,
                                                          self.state.target_component,
                                                          n.encode(), -1)
        self._wait(lambda: all(n in self.state.params for n in names), timeout_s, ask, resend_s)
        for n, v in before.items():  # keep older knowledge of parameters not answered now
            if n not in self.state.params and v is not None:
                self.state.params[n] = v
        return {n: self.state.params[n] for n in names if n in self.state.params}

    def set_message_interval(self, msg_id: int, rate_hz: float) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (vehicle-clock microseconds)."""
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 [msg_id, 1e6 / rate_hz if rate_hz > 0 else -1], 1.0, 2)

    def request_data_stream(self, stream_id: int, rate_hz: int) -> None:
        self.conn.mav.request_data_stream_send(self.state.target_system, self.state.target_component,
                                               stream_id, int(rate_hz), 1)

    def request_autopilot_version(self, timeout_s: float = 2.0):
        self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE,
                          [mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION], timeout_s / 2, 2)
        self._wait(lambda: self.state.autopilot_version is not None, timeout_s / 2)
        return self.state.autopilot_version


def signing_key_from(path: str | None, profile=None) -> bytes | None:
    """The signing key of `--signing-key FILE`, else of the profile's `signing_key`, else None.

    Raises ValueError (one line, naming the file) for a missing, malformed or world-readable
    key file: a GCS told to sign never falls back to unsigned."""
    from rover_common.signing_key import SigningKeyError, load_key

    if not path and profile is not None and getattr(profile, "signing_key", ""):
        path = os.path.expanduser(profile.signing_key)
    if not path:
        return None
    try:
        return load_key(path)
    except SigningKeyError as e:
        raise ValueError(str(e)) from None


def firmware_version(av) -> str | None:
    """``"4.5.1"`` from AUTOPILOT_VERSION.flight_sw_version (major.minor.patch.type bytes)."""
    if av is None:
        return None
    v = int(av.flight_sw_version)
    return f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"


def read_tlog(path: str | Path) -> list:
    """All messages of a tlog via pymavlink's own reader (for tests and tools)."""
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = mlog.recv_msg()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            out.append(m)
    mlog.close()
    return out
