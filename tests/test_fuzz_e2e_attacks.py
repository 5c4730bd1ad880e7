"""Attacks on a driving rover with the three real processes on loopback (SITL at 5x):

- a flood of 1 MiB payloads on the GCS's pose key, and the bridge killed in the middle of it:
  the GCS still commands neutral throttle and HOLD within the mocap limit, counts the hold, and
  its memory stays small;
- a second publisher steering the rover with poses 0.6 m off the path: the GCS holds the rover
  and ends the run (exit 4) instead of following them.
Times are on the vehicle clock (the SITL's sim clock, also the mocap stamps' clock)."""
import os
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from gcs.live.harness import Stack  # noqa: E402
from gcs.live.runlog import read_run_log  # noqa: E402
from mocap_bridge.harness import wait_matched  # noqa: E402
from rover_common.zenoh_session import POSE_SCHEMA, ZenohEndpoints, encode, open_session, pose_key  # noqa: E402
from test_e2e_failsafe import SPEEDUP, Observer  # noqa: E402
from test_fuzz_zenoh_gcs import _rss_peak_mb  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.integration]


def test_flood_and_mocap_loss_the_rover_still_stops(tmp_path):
    stop = threading.Event()
    sent = [0]
    peak = [0.0]
    with Stack(tmp_path, speedup=SPEEDUP, transport="tcp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60, extra=("--mocap-timeout-s", "1.0"))
        st.start_bridge("clean")
        obs = Observer(st.tcp_port)
        assert obs.wait_moving(20), "rover never drove"

        def flood():
            z = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{st.gcs_zport}",)))
            p = z.declare_publisher(pose_key(st.name))
            big = b"{" + b" " * (1 << 20) + b"}"
            try:
                while not stop.is_set():
                    p.put(big)
                    sent[0] += 1
            finally:
                z.close()

        th = threading.Thread(target=flood, daemon=True)
        th.start()
        try:
            obs.pump(1.0)
            st.bridge.kill()
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                obs.pump(0.2)
                peak[0] = max(peak[0], _rss_peak_mb(st.gcs.p.pid))
        finally:
            stop.set()
            th.join(10)
        obs.pump(1.0)
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    d = read_run_log(s["run_log"])
    t_last = float(d["t"][-1])
    neutral = [t for t, pwm in obs.servo3 if t > t_last and abs(pwm - 1500) <= 2]
    holds = [t for t, mode in obs.modes if t > t_last and mode == 4]
    print(f"flood of {sent[0]} x 1 MiB; neutral {neutral[0] - t_last if neutral else float('nan'):.2f} s and "
          f"HOLD {holds[0] - t_last if holds else float('nan'):.2f} s (vehicle) after the last frame; "
          f"GCS peak RSS {peak[0]:.0f} MB; holds {s['hold_events']}; watchdog {s['watchdog']['trips']} trips; "
          f"rejected {s['mocap_rejected_by_reason']}")
    assert neutral and neutral[0] - t_last <= 1.0 + 0.5
    assert holds and holds[0] - t_last <= 1.0 + 1.5
    assert s["hold_events"] >= 1 and code == 4 and s["ok"] is False
    assert s["mocap_rejected_by_reason"].get("too_large", 0) >= 1
    assert peak[0] < 600


def test_second_publisher_cannot_steer_the_rover(tmp_path):
    with Stack(tmp_path, speedup=SPEEDUP, transport="tcp") as st:
        st.start_sitl()
        st.start_gcs(duration_s=60)
        st.start_bridge("clean")
        obs = Observer(st.tcp_port)
        assert obs.wait_moving(20), "rover never drove"
        z = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{st.gcs_zport}",)))
        try:
            p = z.declare_publisher(pose_key(st.name))
            # the clock starts once the GCS's subscription has reached this session: frames put
            # before that are dropped by Zenoh, not ignored by the GCS
            assert wait_matched(p, 10.0), "attacker's publisher never matched the GCS's subscriber"
            obs.pump(0.05)
            t_attack = obs.t_boot
            for k in range(60):
                p.put(encode({"schema": POSE_SCHEMA, "seq": k, "t": obs.t_boot, "x": 0.0, "y": 0.6, "yaw": 0.0,
                              "valid": True}))
                obs.pump(0.02)
        finally:
            z.close()
        obs.pump(1.0)
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    neutral = [t for t, pwm in obs.servo3 if t > t_attack and abs(pwm - 1500) <= 2]
    print(f"second publisher: neutral {neutral[0] - t_attack if neutral else float('nan'):.2f} s (vehicle) "
          f"after the attack began; {s['exit_reason']}")
    assert code == 4 and s["ok"] is False and s["mocap_conflict"]
    # the first foreign frame latches the hold; the rest is delivery and one loop pass, measured
    # on the vehicle clock at 5x (a loaded machine's scheduling counts five times)
    assert neutral and neutral[0] - t_attack <= 2.0
