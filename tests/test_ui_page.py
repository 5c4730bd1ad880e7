"""The live page of a fleet in a real browser, without vehicles: three dry-run `VehicleLoop`s fed
mocap frames on a loop thread that services the hub, as `run_loops` does."""
from __future__ import annotations

import json
import math
import threading
import time
import urllib.request

import pytest

from gcs.live import supervisor as sup
from gcs.live.loop import LiveConfig, VehicleLoop
from gcs.ui.hub import OPERATOR_HOLD, UiHub
from gcs.ui.server import UiServer
from rover_common.zenoh_session import POSE_SCHEMA, encode, free_tcp_port

from ui_browser import browser_or_skip, keep_screenshot

pytestmark = pytest.mark.integration


class Fleet:
    """N dry-run loops driven along offset lines by a thread (the loop thread of this test)."""

    def __init__(self, tmp_path, n=3):
        cfg = LiveConfig(path="sine:amplitude=0.3,wavelength=8,length=10", progress_every_s=0.0)
        for i in range(n):
            (tmp_path / f"r{i}").mkdir()
        self.loops = [VehicleLoop(f"rover{i}", cfg, None, tmp_path / f"r{i}", None, dry_run=True,
                                  echo=False, plots=False) for i in range(n)]
        self.hub = UiHub()
        self.hub.attach(self.loops)
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        seq, t = 0, 0.0
        for lp in self.loops:
            lp.start_driving()
        while not self.stop.is_set():
            seq += 1
            t += 0.1
            for i, lp in enumerate(self.loops):
                x = 0.2 * max(t - 0.5, 0.0)
                lp.handle_pose(encode({"schema": POSE_SCHEMA, "seq": seq, "t": t, "x": x, "y": 0.6 * i,
                                       "z": 0.0, "yaw": 0.0, "valid": True}), time.monotonic())
            now = time.monotonic()
            for lp in self.loops:
                # no vehicle link in a dry run: this thread stands in for its heartbeats
                lp.sv = sup.on_heartbeat(lp.sv, now)
                lp.tick(now)
            self.hub.service(self.loops, now)
            time.sleep(0.02)

    def __enter__(self):
        self.th.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.th.join(5)
        for lp in self.loops:
            lp.finish()


def _wait(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_state_api_and_command_refusals(tmp_path):
    with Fleet(tmp_path, 2) as fl:
        srv = UiServer(fl.hub, free_tcp_port()).start()
        try:
            st = _wait(lambda: (lambda d: d if d["rovers"] and d["rovers"][0]["estimate"] else None)(
                json.load(urllib.request.urlopen(srv.url + "api/state", timeout=5))), 10, "an estimate")
            assert [r["name"] for r in st["rovers"]] == ["rover0", "rover1"]
            for body, code in (({"rover": "nope", "command": "hold"}, 409),
                               ({"rover": "rover0", "command": "explode"}, 409), ({"rover": "rover0"}, 400)):
                req = urllib.request.Request(srv.url + "api/command", json.dumps(body).encode(),
                                             {"Content-Type": "application/json"})
                with pytest.raises(urllib.error.HTTPError) as e:
                    urllib.request.urlopen(req, timeout=5)
                assert e.value.code == code
            assert all(lp.sv.action == "drive" for lp in fl.loops)
        finally:
            srv.stop()


@pytest.mark.heavy
def test_fleet_page_hold_one_then_all_resume(tmp_path):
    sync_playwright, launch = browser_or_skip()
    with Fleet(tmp_path, 3) as fl:
        srv = UiServer(fl.hub, free_tcp_port()).start()
        try:
            with sync_playwright() as p:
                b = p.chromium.launch(**launch)
                page = b.new_page(viewport={"width": 1400, "height": 820})
                page.goto(srv.url)
                page.wait_for_selector("#rover-rover2")
                page.wait_for_function("window.gcsView.state && window.gcsView.state.rovers[0].estimate !== null",
                                       polling=250, timeout=60000)
                x0 = page.evaluate("window.gcsView.state.rovers[0].estimate.x")
                # a page opened late still gets the trail from the start of the run
                first = page.evaluate("window.gcsView.trails.rover0[0]")
                assert x0 > 0.1 and first[0] < 0.25 * x0, (x0, first)  # the trail starts near the start, not at the page's opening
                page.wait_for_function(f"window.gcsView.state.rovers[0].estimate.x > {x0 + 0.2}", polling=250,
                                       timeout=60000)
                page.click("#rover-rover1 button[data-cmd=hold]")
                _wait(lambda: fl.loops[1].sv.action == "hold", 10, "rover1 in hold")
                assert fl.loops[1].sv.reason == OPERATOR_HOLD and fl.loops[1].sv.latched
                assert [lp.sv.action for lp in fl.loops] == ["drive", "hold", "drive"]
                page.wait_for_selector("#rover-rover1[data-action=hold]")
                page.click("#hold-all")
                _wait(lambda: all(lp.sv.action == "hold" for lp in fl.loops), 10, "all in hold")
                page.wait_for_selector("#rover-rover0[data-action=hold]")
                page.wait_for_timeout(300)
                keep_screenshot(page, tmp_path, "ui_fleet_hold_all.png")
                # held: the estimates stop moving forward (neutral throttle is the command)
                assert all(lp.cmd_delta_v[1] == 0.0 for lp in fl.loops)
                page.click("#rover-rover2 button[data-cmd=resume]")
                _wait(lambda: fl.loops[2].sv.action == "drive", 10, "rover2 resumed")
                assert fl.loops[0].sv.action == "hold"
                b.close()
        finally:
            srv.stop()
    assert fl.loops[0].hold_events >= 1 and math.isfinite(fl.loops[0].t_prev)


def test_run_with_the_ui_port_in_use_is_a_one_line_error(tmp_path):
    import socket
    import subprocess

    from rover_common.procs import command

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        r = subprocess.run(command("rover-gcs", "run", "--master", "none", "--dry-run", "--ui", str(port),
                                   "--run-dir", str(tmp_path / "run"), "--no-plots", "--quiet"),
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    assert "live page: cannot serve on 127.0.0.1:" in r.stderr and "Traceback" not in r.stderr
