"""The lab's Zenoh router (`python -m rover_common.zenoh_router`) as a real process on loopback:
sessions that know only the router reach each other through it, and it stops cleanly."""
from __future__ import annotations

import signal
import sys
import time

import pytest

from rover_common.procs import Child
from rover_common.zenoh_session import ZenohEndpoints, free_tcp_port, open_session

pytestmark = pytest.mark.integration


def _router(tmp_path, port):
    c = Child("router", [sys.executable, "-m", "rover_common.zenoh_router", "--listen",
                         f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    assert c.wait_ready("zenoh router ready", 20), c.tail()
    return c


def _session(mode, router_port):
    # a peer listens on its own port (as the project's processes do): the router's gossip tells
    # the other peers where; a client only ever talks to the router
    listen = (f"tcp/127.0.0.1:{free_tcp_port()}",) if mode == "peer" else ()
    return open_session(ZenohEndpoints(listen=listen, connect=(f"tcp/127.0.0.1:{router_port}",), mode=mode))


@pytest.mark.parametrize("modes", [("client", "client"), ("peer", "peer"), ("client", "peer")])
def test_sessions_connected_only_to_the_router_exchange_samples(tmp_path, modes):
    port = free_tcp_port()
    router = _router(tmp_path, port)
    a, b = _session(modes[0], port), _session(modes[1], port)
    got = []
    try:
        sub = b.declare_subscriber("rover/r1/mocap/pose", lambda s: got.append(bytes(s.payload.to_bytes())))
        pub = a.declare_publisher("rover/r1/mocap/pose")
        deadline = time.monotonic() + 10
        k = 0
        while time.monotonic() < deadline and len(got) < 5:
            k += 1
            pub.put(f"frame {k}".encode())
            time.sleep(0.05)
        assert len(got) >= 5 and got[-1].startswith(b"frame ")
        sub.undeclare()
    finally:
        a.close()
        b.close()
        router.signal(signal.SIGTERM)   # once: a second one could land after the handler is gone
        code = router.p.wait(20)
    assert code == 0
    # the process has ended, its reader thread may still hold the last lines: wait for them
    assert router.wait_line("zenoh router stopped", 10) is not None, router.tail()


def test_port_in_use_is_an_error_not_a_traceback(tmp_path):
    port = free_tcp_port()
    r1 = _router(tmp_path, port)
    try:
        c = Child("router2", [sys.executable, "-m", "rover_common.zenoh_router", "--listen",
                              f"tcp/127.0.0.1:{port}"], tmp_path / "router2.log")
        deadline = time.monotonic() + 20
        while c.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.p.returncode == 1
        assert c.wait_line("cannot open the router session", 10) is not None, c.tail()
        assert "Traceback" not in c.tail()
    finally:
        r1.signal(signal.SIGTERM)
        r1.stop(10)


@pytest.mark.e2e
def test_three_processes_through_the_router_only(tmp_path):
    """SITL, bridge and GCS each connected only to the router, in client mode: a trial runs."""
    import json

    from rover_common.procs import Children, command
    from gcs.paths import make_path
    from rover_common.zenoh_session import free_udp_port

    rport, udp = free_tcp_port(), free_udp_port()
    R = f"tcp/127.0.0.1:{rport}"
    x0, y0, yaw0 = make_path("sine").start_pose()
    with Children() as kids:
        r = kids.add(Child("router", [sys.executable, "-m", "rover_common.zenoh_router", "--listen", R],
                           tmp_path / "router.log"))
        assert r.wait_ready("zenoh router ready", 20), r.tail()
        s = kids.add(Child("sitl", command(
            "rover-sitl", "--name", "rover0", "--udp-out", f"127.0.0.1:{udp}", "--no-tcp", "--speedup", "5",
            "--zenoh-mode", "client", "--zenoh-connect", R, "--wipe", "--params", str(tmp_path / "p.parm"),
            "--start", f"{x0},{y0},{yaw0}"), tmp_path / "sitl.log"))
        assert s.wait_ready("ready", 30), s.tail()
        b = kids.add(Child("bridge", command(
            "mocap-bridge", "--source", "sitl", "--name", "rover0", "--preset", "clean", "--zenoh-mode", "client",
            "--zenoh-connect", R, "--rate-hz", "10"), tmp_path / "bridge.log"))
        assert b.wait_ready("ready", 30), b.tail()
        g = kids.add(Child("gcs", command(
            "rover-gcs", "run", "--master", f"udpin:127.0.0.1:{udp}", "--zenoh-mode", "client", "--zenoh-connect", R,
            "--name", "rover0", "--duration-s", "10", "--speedup", "5", "--profile", "sitl", "--run-dir",
            str(tmp_path / "gcs"), "--json", str(tmp_path / "g.json"), "--no-plots", "--no-mcap"),
            tmp_path / "gcs.log"))
        deadline = time.monotonic() + 90
        while g.alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        code = g.stop(10)
    res = json.loads((tmp_path / "g.json").read_text())
    assert code == 0, g.tail()
    assert res["exit_reason"] == "duration reached"
    assert res["mocap_frames"] >= 50 and res["progress_m"] > 1.0
