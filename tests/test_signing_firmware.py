"""The same security checks against the real ArduPilot Rover 4.7 firmware (shared/ardupilot,
skipped if absent) and against rover-sitl: MAV_OPTIONS bit 0 makes a foreign system id's
commands, PARAM_SETs and parameter reads go unanswered; after SETUP_SIGNING unsigned commands
go unanswered and signed ones are obeyed, and the vehicle signs its heartbeats. The one
documented difference: the firmware exempts its channel 0 (USB) from signing, the SITL none."""
from __future__ import annotations

import hashlib
import socket
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from test_sitl_support import ROOT, SitlProc

pytestmark = [pytest.mark.integration, pytest.mark.heavy]
M = mavutil.mavlink
FIRMWARE = ROOT.parent / "shared" / "ardupilot" / "ardurover"
DEFAULTS = ROOT.parent / "shared" / "ardupilot" / "rover.parm"


def _free_base() -> int:
    for _ in range(50):
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            base = a.getsockname()[1]
        if base > 60000:
            continue
        ok = True
        for off in (0, 2, 3):
            with socket.socket() as b:
                try:
                    b.bind(("127.0.0.1", base + off))
                except OSError:
                    ok = False
        if ok:
            return base
    raise RuntimeError("no free port range")


class Firmware:
    def __init__(self, tmp_path: Path):
        self.base = _free_base()
        self.proc = subprocess.Popen(
            [str(FIRMWARE), "--model", "rover", "--base-port", str(self.base), "-I0", "-w",
             "--defaults", str(DEFAULTS), "--speedup", "1"], cwd=str(tmp_path),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.ports = (self.base, self.base + 2, self.base + 3)  # SERIAL0..2, one client each

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()  # it can ignore SIGTERM (shared/ardupilot/README.md)
            self.proc.wait()


def _connect(port: int, sysid: int, timeout: float = 60.0):
    end = time.time() + timeout
    while True:
        try:
            c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=sysid,
                                           autoreconnect=False, retries=0)
            break
        except Exception:
            if time.time() > end:
                raise
            time.sleep(0.2)
    assert c.wait_heartbeat(timeout=timeout) is not None
    return c


def _ack(c, timeout=3.0):
    c.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    end = time.time() + timeout
    while time.time() < end:
        a = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if a is not None and a.command == M.MAV_CMD_DO_SET_MODE:
            return a.result
    return None


def _signed_heartbeat(c, timeout=10.0) -> bool:
    """Wait for a signed HEARTBEAT from the vehicle: it has taken the key (this end has none, so
    the signature is seen in the header's flags, not checked)."""
    end = time.time() + timeout
    while time.time() < end:
        h = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if h is not None and h.get_srcSystem() == 1 and h.get_header().incompat_flags & M.MAVLINK_IFLAG_SIGNED:
            return True
    return False


def _param(c, name, timeout=4.0):
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    end = time.time() + timeout
    while time.time() < end:
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None and m.param_id == name:
            return m.param_value
    return None


@pytest.fixture(params=["firmware", "sitl"])
def vehicle(request, tmp_path):
    if request.param == "firmware":
        if not FIRMWARE.exists():
            pytest.skip("no ArduPilot firmware in shared/ardupilot")
        fw = Firmware(tmp_path)
        yield "firmware", fw.ports
        fw.stop()
    else:
        s = SitlProc(["--no-zenoh"], tmp_path)
        yield "sitl", (s.tcp, s.tcp, s.tcp)
        s.stop()


def test_sysid_enforce_and_signing_match_the_firmware(vehicle):
    kind, (p0, p1, p2) = vehicle
    gcs0 = _connect(p0, 255)  # the firmware starts once SERIAL0 has a client
    gcs1 = _connect(p1, 255)
    evil = _connect(p2, 7)
    assert _ack(evil) == 0  # no enforcement: anyone may command
    gcs1.mav.param_set_send(1, 1, b"MAV_OPTIONS", 1, M.MAV_PARAM_TYPE_INT16)
    assert _param(gcs1, "MAV_OPTIONS") == 1
    evil.mav.param_set_send(1, 1, b"FS_TIMEOUT", 9, M.MAV_PARAM_TYPE_REAL32)
    assert _ack(evil) is None and _param(evil, "FS_TIMEOUT", 2.0) is None
    assert _param(gcs1, "FS_TIMEOUT") == pytest.approx(1.5)
    gcs1.mav.param_set_send(1, 1, b"MAV_OPTIONS", 0, M.MAV_PARAM_TYPE_INT16)
    assert _param(gcs1, "MAV_OPTIONS") == 0
    evil.close()
    # signing
    key = hashlib.sha256(b"lab-secret-7").digest()
    gcs1.mav.setup_signing_send(1, 1, list(key), int((time.time() - 1420070400) * 1e5))
    assert _signed_heartbeat(gcs1), "the vehicle never signed after SETUP_SIGNING"
    assert _ack(gcs1) is None  # unsigned now goes unanswered
    if kind == "firmware":
        assert _ack(gcs0) == 0  # ArduPilot exempts channel 0 (USB)
    else:
        assert _ack(gcs0) is None  # every SITL channel is a network socket
    gcs1.setup_signing(key, sign_outgoing=True)
    assert _ack(gcs1) == 0
    good0 = gcs1.mav.signing.goodsig_count
    assert gcs1.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
    assert gcs1.mav.signing.goodsig_count > good0  # the vehicle signs what it sends
    gcs1.mav.setup_signing_send(1, 1, [0] * 32, 0)  # signed: removes the key
    time.sleep(1.0)
    gcs1.close()
    gcs0.close()
