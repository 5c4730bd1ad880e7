"""The live page against the three real processes: the rover's marker moves as the SITL drives,
HOLD pressed in headless Chromium puts the SITL in HOLD (its own heartbeat's custom_mode, read by
a passive second MAVLink client), and the run's MCAP holds the same poses as its CSV pose log."""
from __future__ import annotations

import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.live.harness import Stack  # noqa: E402
from rover_common.zenoh_session import free_tcp_port  # noqa: E402

from test_mcap_log import check_mcap_against_pose_log  # noqa: E402
from ui_browser import browser_or_skip, keep_screenshot  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.integration]
HOLD, MANUAL = 4, 0
SPEEDUP = 2.0


class Heartbeats:
    """Passive observer on the SITL's TCP port (sysid 254: sends nothing that moves the rover)."""

    def __init__(self, port: int):
        self.c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=254, source_component=1)
        self.c.wait_heartbeat(timeout=10)
        self.mode = None
        self.armed = None

    def wait(self, cond, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1:
                self.mode = m.custom_mode
                self.armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if cond(self):
                    return True
        return False


def test_page_shows_the_rover_moving_and_hold_puts_the_sitl_in_hold(tmp_path):
    sync_playwright, launch = browser_or_skip()
    port = free_tcp_port()
    with Stack(tmp_path, speedup=SPEEDUP, transport="udp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=120, extra=("--ui", str(port)))   # ends by DISARM
        st.start_bridge("outliers")
        assert st.wait_gcs_line("live page: http://127.0.0.1", 30), st.gcs.tail()
        hb = Heartbeats(st.tcp_port)
        with sync_playwright() as p:
            b = p.chromium.launch(**launch)
            page = b.new_page(viewport={"width": 1400, "height": 760})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector("#rover-rover0")
            page.wait_for_function("window.gcsView.state && window.gcsView.state.rovers[0].armed === true"
                                   " && window.gcsView.state.rovers[0].estimate !== null", polling=250, timeout=60000)
            x0 = page.evaluate("window.gcsView.state.rovers[0].estimate.x")
            page.wait_for_function(f"window.gcsView.state.rovers[0].estimate.x > {x0 + 0.5}", polling=250,
                                   timeout=60000)
            # the marker is drawn where the estimate is: it moved on the canvas too
            cx = page.evaluate("window.gcsView.toCanvas(window.gcsView.state.rovers[0].estimate.x, 0)[0]")
            cx0 = page.evaluate(f"window.gcsView.toCanvas({x0}, 0)[0]")
            assert cx > cx0 + 5
            assert hb.wait(lambda h: h.mode == MANUAL and h.armed, 10), "SITL not driving in MANUAL"
            keep_screenshot(page, tmp_path, "ui_sitl_driving.png")
            page.click("#rover-rover0 button[data-cmd=hold]")
            assert hb.wait(lambda h: h.mode == HOLD, 10), f"SITL mode {hb.mode} after HOLD on the page"
            page.wait_for_selector(".pending[data-confirmed=true]", timeout=10000)
            keep_screenshot(page, tmp_path, "ui_sitl_hold.png")
            # the operator's hold is latched: the supervisor does not resume by itself
            assert not hb.wait(lambda h: h.mode != HOLD, 2.0), "left HOLD without RESUME"
            page.click("#rover-rover0 button[data-cmd=resume]")
            assert hb.wait(lambda h: h.mode == MANUAL, 10), "RESUME did not bring MANUAL back"
            page.on("dialog", lambda d: d.accept())
            page.click("#rover-rover0 button[data-cmd=disarm]")
            assert hb.wait(lambda h: h.armed is False, 15), "DISARM not confirmed by the heartbeat"
            b.close()
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    assert code == 0, s.get("exit_reason")
    assert s["exit_reason"].startswith("operator DISARM")
    assert s["hold_events"] >= 1
    check_mcap_against_pose_log(st.gcs_dir, "rover0", mavlink=True)
