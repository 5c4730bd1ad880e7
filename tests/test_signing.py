"""MAVLink2 signing end to end over real sockets: SETUP_SIGNING from the GCS client and from
MAVProxy's `signing` module (the outside check), the key file, the SITL dropping unsigned
commands once it has a key (RADIO_STATUS excepted, as ArduPilot), the key surviving a restart,
and `rover-gcs check --signing-key/--setup-signing`."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs.live.mavlink_client import MavlinkClient
from rover_common.signing_key import (SigningKeyError, load_key, parse_key_text,
                                      passphrase_to_key)
from test_sitl_mavproxy import MavProxy
from test_sitl_support import SitlProc, command

pytestmark = pytest.mark.integration
M = mavutil.mavlink
PASS = "lab-secret-7"


def _read(gcs: MavlinkClient, name: str) -> float | None:
    return gcs.read_params([name], timeout_s=3.0).get(name)


def _unsigned_param_set(sitl, name: bytes, value: float) -> None:
    m = sitl.connect()  # plain pymavlink, sysid 255 = the GCS sysid, no key
    for _ in range(3):
        m.mav.param_set_send(1, 1, name, value, M.MAV_PARAM_TYPE_REAL32)
    ack = command(m, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989, timeout=1.5)
    assert ack is None, "an unsigned command was answered"
    m.close()


def test_key_file_format_and_mode(tmp_path):
    assert parse_key_text("# c\n" + "ab" * 32 + "\n") == bytes.fromhex("ab" * 32)
    assert parse_key_text(PASS) == passphrase_to_key(PASS)
    f = tmp_path / "k"
    f.write_text(PASS + "\n")
    os.chmod(f, 0o644)
    with pytest.raises(SigningKeyError, match="readable by others.*chmod 600"):
        load_key(f)
    os.chmod(f, 0o600)
    assert load_key(f) == passphrase_to_key(PASS)
    with pytest.raises(SigningKeyError, match="no key"):
        parse_key_text("# only a comment\n")


def test_gcs_setup_signing_refuses_unsigned_and_persists(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    key = passphrase_to_key(PASS)
    try:
        gcs = MavlinkClient(f"tcp:127.0.0.1:{s.tcp}")
        gcs.wait_heartbeat(10)
        gcs.setup_signing(key)
        assert gcs.wait_signed_heartbeat(5), "no signed HEARTBEAT after SETUP_SIGNING"
        kf = Path(s.params).with_suffix(".key")
        end = time.time() + 5  # written by the SITL's key-writer thread
        while not kf.exists() and time.time() < end:
            time.sleep(0.05)
        assert load_key(kf) == key and stat.S_IMODE(kf.stat().st_mode) == 0o600
        # signed: parameters and commands work
        assert _read(gcs, "FS_TIMEOUT") == pytest.approx(1.5)
        gcs.set_mode("HOLD")
        # unsigned (same sysid): PARAM_SET, commands, and a zero-key SETUP_SIGNING are dropped
        _unsigned_param_set(s, b"FS_TIMEOUT", 9.0)
        m = s.connect()
        m.mav.setup_signing_send(1, 1, [0] * 32, 0)
        m.mav.set_mode_send(1, 1, 0)
        m.close()
        assert _read(gcs, "FS_TIMEOUT") == pytest.approx(1.5)
        assert load_key(kf) == key
        assert gcs.wait_signed_heartbeat(3) and gcs.state.custom_mode == 4
        gcs.close()
    finally:
        code, out, err = s.stop()
    assert code == 0 and "Traceback" not in err
    n = int(out.split("unsigned_rejected=")[1].split()[0])
    assert n >= 4, out
    # the key survives a restart: unsigned still refused, the signed GCS still obeyed
    s2 = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path, params=s.params, wipe=False)
    try:
        _unsigned_param_set(s2, b"FS_TIMEOUT", 8.0)
        gcs = MavlinkClient(f"tcp:127.0.0.1:{s2.tcp}", signing_key=key)
        gcs.wait_heartbeat(10)
        assert _read(gcs, "FS_TIMEOUT") == pytest.approx(1.5)
        gcs.close()
    finally:
        assert s2.stop()[0] == 0


def test_mavproxy_signing_setup_is_honoured(tmp_path):
    """MAVProxy's own `signing setup` keys the SITL; the GCS with the same passphrase in its
    key file is obeyed, an unsigned client is not."""
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    mp = MavProxy(s.tcp, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1")
        mp.expect("parameters", timeout=40)
        mp.cmd(f"signing setup {PASS}")
        mp.expect("Setup signing key")
        kf = Path(s.params).with_suffix(".key")
        end = time.time() + 5
        while not kf.exists() and time.time() < end:
            time.sleep(0.05)
        assert load_key(kf) == passphrase_to_key(PASS)
        mp.cmd("param set FS_TIMEOUT 2.5")  # signed by MAVProxy: obeyed
        keyfile = tmp_path / "gcs.key"
        keyfile.write_text(PASS + "\n")
        os.chmod(keyfile, 0o600)
        gcs = MavlinkClient(f"tcp:127.0.0.1:{s.tcp}", signing_key=load_key(keyfile))
        gcs.wait_heartbeat(10)
        end = time.time() + 10
        while _read(gcs, "FS_TIMEOUT") != pytest.approx(2.5) and time.time() < end:
            pass
        assert _read(gcs, "FS_TIMEOUT") == pytest.approx(2.5)
        _unsigned_param_set(s, b"FS_TIMEOUT", 7.0)
        assert _read(gcs, "FS_TIMEOUT") == pytest.approx(2.5)
        gcs.close()
    finally:
        mp.close()
        code, out, err = s.stop()
    assert code == 0 and "Traceback" not in err


def test_rover_gcs_check_setup_signing(tmp_path):
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    keyfile = tmp_path / "gcs.key"
    keyfile.write_text("cd" * 32 + "\n")
    os.chmod(keyfile, 0o600)
    gcs_bin = str(Path(sys.executable).parent / "rover-gcs")
    try:
        base = [gcs_bin, "check", "--master", f"tcp:127.0.0.1:{s.tcp}", "--listen-s", "0.5",
                "--signing-key", str(keyfile)]
        r = subprocess.run(base + ["--setup-signing", "--json", str(tmp_path / "c.json")],
                           capture_output=True, text=True, timeout=60)
        assert "Traceback" not in r.stderr, r.stderr
        out = json.loads((tmp_path / "c.json").read_text())
        assert out["signing"]["enabled"] and out.get("params", {}).get("FS_TIMEOUT") == 1.5
        kf = Path(s.params).with_suffix(".key")
        end = time.time() + 5
        while not kf.exists() and time.time() < end:
            time.sleep(0.05)
        assert load_key(kf) == bytes.fromhex("cd" * 32)
        r = subprocess.run(base, capture_output=True, text=True, timeout=60)  # signed, no setup
        assert "Traceback" not in r.stderr
        os.chmod(keyfile, 0o644)
        r = subprocess.run(base, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "readable by others" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    finally:
        assert s.stop()[0] == 0
