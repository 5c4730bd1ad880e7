"""Failure drills with the three real processes on loopback.

- the bridge is killed mid-run (MAVLink over TCP): the GCS commands neutral throttle and HOLD
  within the mocap limit (1.0 s vehicle time);
- the GCS is killed mid-run (MAVLink over UDP): the SITL's own radio failsafe zeroes the input
  after 0.5 s and enters HOLD after 0.5 + 1.5 s of vehicle time.
Times are measured on the vehicle clock (SERVO_OUTPUT_RAW.time_usec, time_boot_ms), which is
the SITL's sim clock, also the mocap stamps' clock."""
import os
import signal
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.live.harness import Stack  # noqa: E402
from gcs.live.mavlink_client import read_tlog  # noqa: E402
from gcs.live.runlog import read_run_log  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.integration]
m = mavutil.mavlink
SPEEDUP = 5.0


class Observer:
    """A passive second MAVLink client on the SITL's TCP port (sysid 254: not SYSID_MYGCS, so it
    refreshes no failsafe timer; it never sends overrides)."""

    def __init__(self, port):
        self.c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254, source_component=1)
        self.c.wait_heartbeat(timeout=10)
        for msg_id in (m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, m.MAVLINK_MSG_ID_ATTITUDE):
            self.c.mav.command_long_send(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 50000, 0, 0, 0, 0, 0)
        self.t_boot = 0.0
        self.servo3 = []      # (t_s, pwm)
        self.modes = []       # (t_s, custom_mode)
        self.texts = []       # (t_s, text)

    def pump(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.c.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "ATTITUDE":
                self.t_boot = msg.time_boot_ms / 1e3
            elif t == "SERVO_OUTPUT_RAW":
                self.t_boot = max(self.t_boot, msg.time_usec / 1e6)
                self.servo3.append((msg.time_usec / 1e6, msg.servo3_raw))
            elif t == "HEARTBEAT" and msg.get_srcSystem() == 1:
                self.modes.append((self.t_boot, msg.custom_mode))
            elif t == "STATUSTEXT":
                self.texts.append((self.t_boot, msg.text))

    def wait_moving(self, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.1)
            if self.servo3 and self.servo3[-1][1] > 1560:
                return True
        return False


def test_bridge_killed_gcs_holds_within_mocap_limit_tcp(tmp_path):
    with Stack(tmp_path, speedup=SPEEDUP, transport="tcp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60, extra=("--mocap-timeout", "1.0"))
        st.start_bridge("clean")
        obs = Observer(st.tcp_port)
        assert obs.wait_moving(20), "rover never drove"
        obs.pump(3.0 / SPEEDUP * 2)           # ~3 s of vehicle time driving
        st.bridge.kill()
        obs.pump(4.0)                          # 20 s vehicle time: hold, then max_hold ends the run
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    d = read_run_log(s["run_log"])
    t_last = float(d["t"][-1])                 # last mocap frame the GCS got (vehicle clock)
    neutral = [t for t, pwm in obs.servo3 if t > t_last and abs(pwm - 1500) <= 2]
    assert neutral, "throttle never went neutral"
    dt_neutral = neutral[0] - t_last
    holds = [t for t, mode in obs.modes if t > t_last and mode == 4]
    print(f"last frame {t_last:.2f} s; neutral throttle after {dt_neutral:.2f} s; HOLD seen after "
          f"{(holds[0] - t_last) if holds else float('nan'):.2f} s; GCS: {s['exit_reason']}")
    assert 0.9 <= dt_neutral <= 1.0 + 0.5      # the mocap limit, plus one servo sample and scheduling
    assert holds and holds[0] - t_last <= 1.0 + 1.5   # HOLD (heartbeat at 1 Hz vehicle time)
    assert any("mocap" in e[2] for e in s["safety_events"])
    assert code == 4 and "safety hold" in s["exit_reason"]
    # the GCS still released its overrides and the tlog holds the HOLD request
    msgs = read_tlog(s["tlog"])
    assert any(x.get_type() == "COMMAND_LONG" and x.command == m.MAV_CMD_DO_SET_MODE and int(x.param2) == 4
               for x in msgs)
    ov = [x for x in msgs if x.get_type() == "RC_CHANNELS_OVERRIDE"]
    assert ov[-1].chan1_raw == 0 and ov[-1].chan3_raw == 0


def test_gcs_killed_sitl_failsafe_hold_udp(tmp_path):
    with Stack(tmp_path, speedup=SPEEDUP, transport="udp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60)
        st.start_bridge("clean")
        obs = Observer(st.tcp_port)
        assert obs.wait_moving(20), "rover never drove"
        obs.pump(3.0 / SPEEDUP * 2)
        st.gcs.signal(signal.SIGKILL)           # no chance to release anything
        t_kill = obs.t_boot
        obs.pump(4.0)
    fs = [t for t, txt in obs.texts if t >= t_kill - 0.2 and "Radio Failsafe" in txt and "Cleared" not in txt]
    neutral = [t for t, pwm in obs.servo3 if t > t_kill and abs(pwm - 1500) <= 2]
    holds = [t for t, mode in obs.modes if t > t_kill and mode == 4]
    print(f"kill at {t_kill:.2f} s; neutral after {neutral[0] - t_kill:.2f} s; failsafe text after "
          f"{(fs[0] - t_kill) if fs else float('nan'):.2f} s; HOLD heartbeat after "
          f"{(holds[0] - t_kill) if holds else float('nan'):.2f} s")
    assert neutral and neutral[0] - t_kill <= 0.5 + 0.3      # radio failsafe zeroes pilot input
    assert fs and fs[0] - t_kill <= 0.5 + 1.5 + 0.3          # FS_TIMEOUT -> FS_ACTION Hold
    assert holds and holds[0] - t_kill <= 0.5 + 1.5 + 1.1    # confirmed by a 1 Hz heartbeat


def test_vehicle_lost_gcs_stops_and_says_so(tmp_path):
    with Stack(tmp_path, speedup=SPEEDUP, transport="udp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60)
        st.start_bridge("clean")
        assert st.wait_gcs_line("armed: driving", 30)
        time.sleep(1.0)
        st.sitl.kill()
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    assert code == 3
    assert "heartbeat lost" in s["exit_reason"]
    assert any("link lost" in ln or "heartbeat lost" in ln for ln in st.gcs.lines)
