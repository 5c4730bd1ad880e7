"""The real ArduPilot Rover firmware with our physics (`rover-sitl --firmware`): it starts, the
project's MAVLink client drives it by override in MANUAL, the model moves, the firmware's own
override timeout stops it, and `rover-gcs check` names the firmware and its version.

Skipped when `../shared/ardupilot/ardurover` is absent. Loopback only, on a free instance (-I).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO, SHARED

FIRMWARE = SHARED / "ardupilot" / "ardurover"
# one xdist worker runs the module (`make test`: --dist loadgroup), so its tests share one
# firmware boot (`firmware_vehicle`) instead of one per worker, each running beside the others
pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("firmware_vehicle"),
              pytest.mark.skipif(not FIRMWARE.exists(),
                                 reason=f"ArduPilot Rover SITL firmware not found at {FIRMWARE}")]


@pytest.fixture(scope="module")
def firmware_vehicle(tmp_path_factory):
    """`rover-sitl --firmware` at speedup 2 on a free instance, truth on zenoh; yields
    (tcp port, zenoh endpoint, log path). Stopped (SIGTERM, then SIGKILL) afterwards."""
    from rover_common.zenoh_session import free_tcp_port
    from sitl_rover.firmware import free_instance

    d = tmp_path_factory.mktemp("fw")
    n = free_instance()
    zep = f"tcp/127.0.0.1:{free_tcp_port()}"
    log = d / "fw.log"
    with open(log, "wb") as f:
        p = subprocess.Popen([sys.executable, "-m", "sitl_rover.main", "--firmware", str(FIRMWARE),
                              "-I", str(n), "--speedup", "2", "--zenoh-listen", zep,
                              "--truth-hz", "20"],
                             cwd=REPO, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while b" ready " not in log.read_bytes():
            assert p.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        yield 5760 + 10 * n, zep, log
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def test_check_names_the_firmware_and_its_version(firmware_vehicle, tmp_path):
    port, zep, _ = firmware_vehicle
    out = tmp_path / "check.json"
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "check", "--master", f"tcp:127.0.0.1:{port}",
                        "--json", str(out), "--zenoh-connect", zep, "--listen-s", "2"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.exists(), r.stdout + r.stderr
    fw = json.loads(out.read_text())["firmware"]
    assert fw["version"].startswith("4.7"), fw              # AUTOPILOT_VERSION
    assert fw["banner"].startswith("ArduRover V4.7"), fw     # MAV_CMD_DO_SEND_BANNER


def test_override_drives_the_model_and_the_firmware_failsafe_stops_it(firmware_vehicle):
    """MANUAL, arm (retrying while the pre-arm checks settle, the pose sent as ODOMETRY),
    override throttle: the truth moves; then the GCS goes silent: the firmware's radio failsafe
    (no RC frame for 0.5 s; this rover has no receiver) zeroes the throttle, and after
    FS_TIMEOUT (1.5 s) more it says "Radio Failsafe" and enters HOLD (FS_ACTION 2)."""
    from gcs.live.mavlink_client import MavlinkClient, MavlinkError
    from gcs.live.vision import VisionForwarder
    from rover_common import zenoh_session as zs

    port, zep, _ = firmware_vehicle
    truth: list = []
    sess = zs.open_session(zs.ZenohEndpoints(connect=(zep,)))
    sub = sess.declare_subscriber("rover/rover1/truth", lambda s: truth.append(
        json.loads(bytes(s.payload.to_bytes()))))
    c = MavlinkClient(f"tcp:127.0.0.1:{port}", source_system=255)
    try:
        c.wait_heartbeat(20)
        vis = VisionForwarder(c, mode="odometry", rate_hz=20)   # the demo sends VISION_POSITION_ESTIMATE

        def pump(seconds, rc=None, until=None):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if truth:
                    m = truth[-1]
                    vis.on_pose(time.monotonic(), m["x"], m["y"], m["yaw"], True)
                if rc is not None:
                    c.send_rc_override(*rc)
                c.poll()
                if until is not None and until():
                    return True
                time.sleep(0.05)
            return False

        pump(1.0, (1500, 1500))
        c.set_mode("MANUAL")
        deadline = time.monotonic() + 40
        while True:
            try:
                c.arm()
                break
            except MavlinkError:
                assert time.monotonic() < deadline, c.state.statustexts[-5:]
                pump(1.0, (1500, 1500))
        x0 = truth[-1]["x"], truth[-1]["y"]
        pump(3.0, (1500, 1750))
        moved = ((truth[-1]["x"] - x0[0]) ** 2 + (truth[-1]["y"] - x0[1]) ** 2) ** 0.5
        assert moved > 0.2 and truth[-1]["throttle_pwm"] > 1600, truth[-1]
        t_silent = truth[-1]["t"]
        assert pump(20, until=lambda: truth[-1]["throttle_pwm"] == 1500), truth[-1]
        t_trim = truth[-1]["t"] - t_silent
        assert pump(20, until=lambda: c.state.custom_mode == 4), c.state.statustexts[-5:]
        t_hold = truth[-1]["t"] - t_silent
        print(f"throttle at trim {t_trim:.2f} s, HOLD {t_hold:.2f} s after the GCS went silent")
        assert 0.4 < t_trim < 0.5 + 0.5 + 0.3      # radio timeout + MOT_SLEWRATE ramp
        assert 1.9 < t_hold < 0.5 + 1.5 + 1.2      # + FS_TIMEOUT, seen in a 1 Hz heartbeat
        assert any("Radio Failsafe" in t[2] for t in c.state.statustexts)
        c.disarm()
    finally:
        c.close()
        sub.undeclare()
        sess.close()


SERVO = re.compile(r"servo1_raw\s*:\s*(\d+).*servo3_raw\s*:\s*(\d+)")


def _mavproxy_servos(port: int, cwd, arm: str) -> tuple[int, int]:
    """MAVProxy (a third-party GCS, on stdin) on a vehicle: overrides at trim, MANUAL, `arm`,
    `rc 1 1700`, `rc 3 1650`; the servo outputs once both have left trim and two reports in a row
    agree (MAVProxy sends the two overrides one after the other, and `status` can show the same
    report from between them twice); then released and disarmed. This rover has no receiver, so
    its RC frames are MAVProxy's overrides: they flow from before arming, as a transmitter is on
    before a pilot arms, and when a late one still trips the radio failsafe (a loaded machine
    can stall MAVProxy past RC_OVERRIDE_TIME; its HOLD outlasts the frames' return) MANUAL is
    selected again, as a pilot would, and said."""
    from test_sitl_mavproxy import MavProxy

    mp = MavProxy(port, cwd, ("--streamrate=10",))
    try:
        mp.expect("Detected vehicle", timeout=60)
        mp.cmd("rc 1 1500")
        mp.cmd("rc 3 1500")
        mp.cmd("mode MANUAL")
        mp.expect("MANUAL", timeout=30)
        mp.cmd(arm)
        mp.expect("armed", timeout=30)
        mp.cmd("rc 1 1700")
        mp.cmd("rc 3 1650")
        last, deadline = None, time.monotonic() + 30
        held_from = mp.pos
        while time.monotonic() < deadline:
            hold = mp.child.find_line("Mode HOLD", 0.0, since=held_from)
            if hold is not None:
                print(f"MAVProxy: {hold[1].strip()} (radio failsafe); mode MANUAL again")
                held_from = hold[0] + 1
                mp.cmd("mode MANUAL")
            mp.cmd("status SERVO_OUTPUT_RAW")
            hit = mp.child.find_line("servo1_raw", 2.0, since=mp.pos)
            if hit is not None:
                mp.pos = hit[0] + 1
                m = SERVO.search(hit[1])
                if m:
                    now = (int(m.group(1)), int(m.group(2)))
                    if now == last and 1500 not in now:
                        return now
                    last = now
            time.sleep(0.5)
        raise AssertionError(f"servo outputs never settled (last {last}); output:\n{mp.child.out()}")
    finally:
        mp.cmd("rc 1 0")
        mp.cmd("rc 3 0")
        mp.cmd("disarm force")
        time.sleep(0.5)
        mp.close()


def test_mavproxy_drives_the_firmware_and_rover_sitl_the_same_way(firmware_vehicle, tmp_path):
    """The same MAVProxy session gives the same servo outputs on the firmware and on rover-sitl.
    The firmware needs `arm throttle force`: its indoor-lab settings refuse to arm without mocap
    (MAVProxy sends none), which `test_override_drives_...` covers with the pose forwarded."""
    from test_sitl_support import SitlProc

    port, _, _ = firmware_vehicle
    fw = _mavproxy_servos(port, tmp_path, "arm throttle force")
    s = SitlProc(["--no-zenoh", "--speedup", "2"], tmp_path)
    try:
        emu = _mavproxy_servos(s.tcp, tmp_path, "arm throttle")
    finally:
        s.stop()
    print(f"servo 1, 3 under rc 1700, 1650: firmware {fw}, rover-sitl {emu}")
    assert abs(fw[0] - emu[0]) <= 2 and abs(fw[1] - emu[1]) <= 2, (fw, emu)
