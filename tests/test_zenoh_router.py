"""The lab's Zenoh router (`python -m rover_common.zenoh_router`) as a real process on loopback:
sessions that know only the router reach each other through it, and it stops cleanly."""
from __future__ import annotations

import signal
import sys
import time

import pytest

from gcs.live.procs import Child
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
        router.signal(signal.SIGTERM)
        code = router.stop(10)
    assert code == 0
    assert "zenoh router stopped" in router.tail()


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
        assert "cannot open the router session" in c.tail() and "Traceback" not in c.tail()
    finally:
        r1.signal(signal.SIGTERM)
        r1.stop(10)
