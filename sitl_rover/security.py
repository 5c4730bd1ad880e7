"""Who may command the SITL: ArduPilot's SYSID enforcement and MAVLink2 signing.

System-id enforcement (`GCS_MAVLINK::accept_packet`, Rover 4.x `SYSID_ENFORCE` = 4.7
`MAV_OPTIONS` bit 0): with it set, a message is handled only if it comes from this vehicle's
own system id, from the GCS system id (`SYSID_MYGCS` = `MAV_GCS_SYSID`), or is RADIO/RADIO_STATUS;
everything else is dropped before any handler (mode, arming, PARAM_SET, RC override, commands,
parameter downloads), silently as ArduPilot drops it, and counted (`rx_sysid_rejected`).

Signing (`GCS_Signing.cpp`): once a key is set, every outgoing packet is signed and every
incoming packet must carry a valid signature with a fresh timestamp (per link/system/component
stream, at most a minute behind the vehicle's signing clock); unsigned or badly signed packets
are dropped in the parser and counted (`rx_unsigned_rejected`), except RADIO_STATUS and RADIO,
which ArduPilot accepts unsigned. ArduPilot also exempts its channel 0 (the USB port); here
every channel is a network socket, so none is exempt. A SETUP_SIGNING addressed to this vehicle
sets the key (an all-zero key disables signing) and persists it with mode 0600 in the key file
next to the parameter file (`<params>.key`, see `rover_common.signing_key` for the format);
with a key set, only a correctly signed SETUP_SIGNING can change or remove it. A key file that
cannot be used (unreadable, malformed, readable by others) stops the SITL at start (exit 2): it
never falls back to accepting unsigned commands.
"""
from __future__ import annotations

import threading
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.signing_key import SigningKeyError, load_key, save_key, signing_timestamp

UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})
"""Message ids accepted without a signature (ArduPilot's accept list)."""
SYSID_ANY_OK = UNSIGNED_OK
"""Message ids accepted from any system id under enforcement (ArduPilot's accept_packet)."""


def _allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in UNSIGNED_OK


def key_path_for(params_path: str | Path | None) -> Path | None:
    return None if params_path is None else Path(params_path).with_suffix(".key")


class StrictSigningMAVLink(mavlink.MAVLink):
    """pymavlink's codec with the signature checked before the stream timestamp is recorded.

    pymavlink records a packet's timestamp for its stream before it compares the signature, so
    one forged packet stamped far in the future would make every genuine packet of that stream
    "old" and lock the GCS out. The reference C implementation checks the signature first;
    so does this one.
    """

    def check_signature(self, msgbuf, srcSystem, srcComponent):
        import hashlib
        h = hashlib.new("sha256")
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


def configure_codec(mav, key: bytes | None, link_id: int, timestamp: int) -> None:
    """Set (or, with key None, clear) signing on one pymavlink codec."""
    s = mav.signing
    if key is None:
        s.secret_key = None
        s.sign_outgoing = False
        s.allow_unsigned_callback = None
        return
    s.secret_key = bytes(key)
    s.link_id = link_id & 0xFF
    s.timestamp = max(int(s.timestamp or 0), int(timestamp))
    s.sign_outgoing = True
    s.allow_unsigned_callback = _allow_unsigned


class LinkSecurity:
    """The SITL's signing key and system-id enforcement (see the module docstring)."""

    def __init__(self, params, params_path: str | Path | None, log, count):
        self.params = params
        self.log = log
        self.count = count
        self.key_path = key_path_for(params_path)
        self.key: bytes | None = None
        if self.key_path is not None and self.key_path.exists():
            key = load_key(self.key_path)  # SigningKeyError: fatal, never fail open
            self.key = None if key == bytes(32) else key
        self.key_writes = 0
        self.key_changes = 0
        self._saved = self.key
        self._want_save = threading.Event()
        self._stop = False
        self._writer = None
        if self.key_path is not None:
            # the key file is written off the loop (as ArduPilot's storage thread writes it),
            # coalescing a SETUP_SIGNING flood into one write of the latest key
            self._writer = threading.Thread(target=self._write_loop, name="key-writer",
                                            daemon=True)
            self._writer.start()

    def _write_once(self) -> None:
        self._want_save.clear()
        key = self.key
        if key == self._saved:
            return
        try:
            if key is None:
                if self.key_path.exists():
                    self.key_path.unlink()
            else:
                save_key(self.key_path, key)
            self._saved = key
            self.key_writes += 1
        except OSError as e:
            self.count("setup_signing_save_errors")
            self.log(f"rover-sitl: cannot save signing key {self.key_path}: {e}")

    def _write_loop(self) -> None:
        while not self._stop:
            self._want_save.wait()
            if self._stop:
                break
            threading.Event().wait(0.1)
            self._write_once()

    def close(self) -> None:
        """Write a pending key change and stop the writer thread."""
        if self._writer is None:
            return
        self._stop = True
        self._want_save.set()
        self._writer.join(timeout=5.0)
        self._writer = None
        self._write_once()

    # -- system ids ---------------------------------------------------------------------------
    def accept_packet(self, msg, own_sysid: int) -> bool:
        """ArduPilot's accept_packet: False drops the message before any handler."""
        if not self.params.sysid_enforce:
            return True
        src = msg.get_srcSystem()
        if src == own_sysid or src == int(self.params["SYSID_MYGCS"]):
            return True
        try:
            mid = msg.get_msgId()
        except Exception:
            return False
        return mid in SYSID_ANY_OK

    # -- signing ------------------------------------------------------------------------------
    def apply(self, hub) -> None:
        """Give every channel of `hub` (and its future channels) the current key."""
        if hub is not None:
            hub.set_signing(self.key, signing_timestamp())

    def setup_signing(self, msg, hub) -> bool:
        """SETUP_SIGNING: set (or with all zeros clear) the key, persist it, apply it."""
        key = bytes(bytearray(int(b) & 0xFF for b in msg.secret_key))
        if len(key) != 32:
            self.count("setup_signing_rejected")
            return False
        new = None if key == bytes(32) else key
        self.count("setup_signing")
        if new == self.key:
            return True  # the same key again: nothing to change or write
        self.key = new
        self._want_save.set()
        self.key_changes += 1
        if self.key_changes <= 10:  # a flood of keys is counted, not logged line by line
            self.log(f"rover-sitl: MAVLink signing {'enabled' if new else 'disabled'} by sysid "
                     f"{msg.get_srcSystem()}")
        if hub is not None:
            ts = max(int(msg.initial_timestamp), signing_timestamp())
            hub.set_signing(self.key, ts)
        return True


__all__ = ["LinkSecurity", "SigningKeyError", "StrictSigningMAVLink", "configure_codec",
           "key_path_for", "UNSIGNED_OK"]
