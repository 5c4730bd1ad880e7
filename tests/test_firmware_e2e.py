"""Failure drills on the real ArduPilot Rover firmware (`rover-sitl --firmware`) with the three
real processes on loopback: `rover-gcs run --profile ardupilot_sitl` drives it (MANUAL, RC
override, mocap forwarded as VISION_POSITION_ESTIMATE), then

- the GCS is killed: the firmware's own radio failsafe zeroes the throttle after 0.5 s (slewed
  back to trim at MOT_SLEWRATE) and enters HOLD after FS_TIMEOUT (1.5 s) more;
- the bridge is killed: the GCS's mocap timeout (1.0 s) sends neutral throttle and HOLD.

Times are on the firmware's clock (SERVO_OUTPUT_RAW.time_usec, time_boot_ms), watched by a
passive client on SERIAL1 (the GCS holds SERIAL0). Skipped without the firmware binary.
"""
from __future__ import annotations

import os
import signal
import time

import pytest

from gcs.live.harness import Stack
from rover_common.procs import Child, command
from tests.conftest import SHARED

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

FIRMWARE = SHARED / "ardupilot" / "ardurover"
pytestmark = [pytest.mark.e2e, pytest.mark.integration,
              pytest.mark.skipif(not FIRMWARE.exists(),
                                 reason=f"ArduPilot Rover SITL firmware not found at {FIRMWARE}")]
m = mavutil.mavlink
SPEEDUP = 2.0


class FirmwareStack(Stack):
    """`Stack` with the firmware behind `rover-sitl --firmware` on a free instance (TCP)."""

    def start_sitl(self, extra: tuple[str, ...] = (), truth_hz: float = 20.0) -> Child:
        from gcs.paths import make_path
        from sitl_rover.firmware import free_instance

        self.instance = free_instance()
        self.tcp_port = 5760 + 10 * self.instance
        x0, y0, yaw0 = make_path(self.path).start_pose()
        argv = command("rover-sitl", "--firmware", str(FIRMWARE), "-I", str(self.instance),
                       "--name", self.name, "--speedup", f"{self.speedup:g}", "--zenoh-listen",
                       self.zep, "--start", f"{x0:.6f},{y0:.6f},{yaw0:.6f}", "--truth-hz",
                       f"{truth_hz:g}", *extra)
        self.sitl = self.kids.add(Child("sitl", argv, self.dir / "sitl.log", echo=self.echo))
        if not self.sitl.wait_ready("rover-sitl ready", 90):
            raise RuntimeError(f"rover-sitl --firmware not ready:\n{self.sitl.tail()}")
        return self.sitl

    def start_gcs(self, filter: str = "ekf_aqr", controller: str = "stanley", duration_s: float = 20.0,
                  extra: tuple[str, ...] = ()) -> Child:
        argv = command("rover-gcs", "run", "--master", f"tcp:127.0.0.1:{self.tcp_port}",
                       "--zenoh-connect", self.zep, "--zenoh-listen", f"tcp/127.0.0.1:{self.gcs_zport}",
                       "--name", self.name, "--path", self.path, "--filter", filter, "--controller",
                       controller, "--duration-s", f"{duration_s:g}", "--speedup", f"{self.speedup:g}",
                       "--run-dir", str(self.gcs_dir), "--json", str(self.gcs_json), "--profile",
                       "ardupilot_sitl", "--no-plots", *extra)
        self.gcs = self.kids.add(Child("gcs", argv, self.dir / "gcs.log", echo=self.echo))
        return self.gcs


class Observer:
    """A passive MAVLink client on the firmware's SERIAL1 (sysid 254: refreshes no failsafe
    timer, sends no overrides)."""

    def __init__(self, port: int):
        self.c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254,
                                            source_component=1)
        self.c.wait_heartbeat(timeout=20)
        self.c.mav.command_long_send(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                     m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 50000, 0, 0, 0, 0, 0)
        self.t_boot = 0.0
        self.servo3: list = []
        self.modes: list = []
        self.texts: list = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.c.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "SERVO_OUTPUT_RAW":
                self.t_boot = max(self.t_boot, msg.time_usec / 1e6)
                self.servo3.append((msg.time_usec / 1e6, msg.servo3_raw))
            elif hasattr(msg, "time_boot_ms"):
                self.t_boot = max(self.t_boot, msg.time_boot_ms / 1e3)
            if t == "HEARTBEAT" and msg.get_srcSystem() == 1:
                self.modes.append((self.t_boot, msg.custom_mode, msg.base_mode))
            elif t == "STATUSTEXT":
                self.texts.append((self.t_boot, msg.text))

    def wait_driving(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.pump(0.1)
            if self.servo3 and self.servo3[-1][1] > 1560 and self.modes and self.modes[-1][2] & 128:
                return True
        return False


def test_gcs_killed_firmware_radio_failsafe_holds(tmp_path):
    with FirmwareStack(tmp_path, speedup=SPEEDUP, transport="tcp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60)
        st.start_bridge("clean")
        obs = Observer(5762 + 10 * st.instance)
        assert obs.wait_driving(60), f"rover never drove:\n{st.gcs.tail()}"
        obs.pump(2.0 / SPEEDUP)
        st.gcs.signal(signal.SIGKILL)            # no chance to release anything
        t_kill = obs.t_boot
        obs.pump(4.0 / SPEEDUP + 1.0)
    neutral = [t for t, pwm in obs.servo3 if t > t_kill and abs(pwm - 1500) <= 2]
    fs = [t for t, txt in obs.texts if t >= t_kill and txt == "Radio Failsafe"]
    holds = [t for t, mode, _ in obs.modes if t > t_kill and mode == 4]
    print(f"GCS killed at {t_kill:.2f} s (firmware clock); throttle at trim after "
          f"{neutral[0] - t_kill:.2f} s; 'Radio Failsafe' after "
          f"{(fs[0] - t_kill) if fs else float('nan'):.2f} s; HOLD heartbeat after "
          f"{(holds[0] - t_kill) if holds else float('nan'):.2f} s")
    # 0.5 s radio timeout, the MOT_SLEWRATE ramp to trim, one 20 Hz servo sample, the kill's
    # timing uncertainty (one observer poll)
    assert neutral and neutral[0] - t_kill <= 0.5 + 0.5 + 0.3
    assert fs and fs[0] - t_kill <= 0.5 + 1.5 + 0.3
    assert holds and holds[0] - t_kill <= 0.5 + 1.5 + 1.2


def test_bridge_killed_gcs_holds_the_firmware(tmp_path):
    from gcs.live.runlog import read_run_log

    with FirmwareStack(tmp_path, speedup=SPEEDUP, transport="tcp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60, extra=("--mocap-timeout", "1.0"))
        st.start_bridge("clean")
        obs = Observer(5762 + 10 * st.instance)
        assert obs.wait_driving(60), f"rover never drove:\n{st.gcs.tail()}"
        obs.pump(2.0 / SPEEDUP)
        st.bridge.kill()
        t_kill = obs.t_boot
        obs.pump(4.0 / SPEEDUP + 1.0)
        st.gcs.signal(signal.SIGINT)
        st.wait_gcs(20)
        s = st.gcs_summary()
    neutral = [t for t, pwm in obs.servo3 if t > t_kill and abs(pwm - 1500) <= 2]
    holds = [t for t, mode, _ in obs.modes if t > t_kill and mode == 4]
    print(f"bridge killed at {t_kill:.2f} s (firmware clock); throttle at trim after "
          f"{neutral[0] - t_kill:.2f} s; HOLD heartbeat after "
          f"{(holds[0] - t_kill) if holds else float('nan'):.2f} s; GCS: {s['exit_reason']}")
    # the mocap limit (1.0 s; the GCS's wall-clock view at the expected speedup), the slew to
    # trim, a servo sample and the kill's timing uncertainty
    assert neutral and neutral[0] - t_kill <= 1.0 + 0.5 + 0.5
    assert holds and holds[0] - t_kill <= 1.0 + 0.5 + 1.2
    assert any("mocap" in e[2] for e in s["safety_events"])
    assert len(read_run_log(s["run_log"])["t"]) > 10
