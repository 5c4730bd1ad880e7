"""A fake OptiTrack Motive NatNet server on loopback (tests, bench, trying the bridge).

Answers NAT_CONNECT with NAT_SERVERINFO and streams real-format NAT_FRAMEOFDATA packets (unicast)
to every client that connected, at `rate_hz`, with rigid bodies moving on known ENU circles
converted to Motive's Y-up axes. Records what it sent so a test can compare.

    python -m mocap_bridge.natnet_fake --port 1510 --bodies 1,2 --rate 120
"""
from __future__ import annotations

import argparse
import math
import socket
import sys
import threading
import time
from typing import Callable, Optional

from mocap_bridge.frames import AxisMap, enu_to_motive
from mocap_bridge.natnet import (NAT_CONNECT, NAT_KEEPALIVE, NAT_REQUEST_MODELDEF, NatNetError, RigidBody,
                                 encode_frame, encode_modeldef, encode_server_info, split_packet)
from rover_common.cli import finite_float, int_range


def circle(body_id: int, t: float) -> tuple[float, float, float, float]:
    """ENU pose (x, y, z, yaw) of body `body_id` at Motive time `t`."""
    r = 1.0 + 0.5 * body_id
    w = 0.3 + 0.05 * body_id
    a = w * t + body_id
    return r * math.cos(a), r * math.sin(a), 0.1, math.atan2(math.cos(a), -math.sin(a))


class FakeNatNetServer(threading.Thread):
    """UDP command port on `host:port`; frames at `rate_hz` to clients that sent NAT_CONNECT."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, bodies=(1,), rate_hz: float = 120.0,
                 version=(4, 1), axes: AxisMap = AxisMap(), pose: Callable = circle,
                 untracked: Optional[Callable[[int, int], bool]] = None,
                 garbage_every: int = 0, max_frames: Optional[int] = None,
                 names: Optional[dict] = None):
        super().__init__(daemon=True, name="fake-natnet")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(0.01)
        self.addr = self.sock.getsockname()
        self.bodies = tuple(bodies)
        self.rate_hz = rate_hz
        self.version = tuple(version)
        self.axes = axes
        self.pose = pose
        self.untracked = untracked
        self.garbage_every = garbage_every
        self.max_frames = max_frames
        self.names = dict(names or {})   # rigid body id -> Motive name (answers NAT_REQUEST_MODELDEF)
        self.modeldef_requests = 0
        self.clients: set = set()
        self.connects = 0
        self.keepalives = 0
        self.sent: list = []  # (frame_number, timestamp, {id: (x, y, z, yaw)}, tracked ids)
        self.stop = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        frame = 0
        info = encode_server_info(natnet_version=self.version + (0,) * (4 - len(self.version)))
        import select
        while not self.stop.is_set():
            wait = min(0.05, max(0.0, nxt - time.monotonic())) if self.clients else 0.05
            try:
                if not select.select([self.sock], [], [], wait)[0]:
                    raise BlockingIOError
                data, addr = self.sock.recvfrom(2048)
                try:
                    msg_id, _ = split_packet(data)
                except NatNetError:
                    msg_id = -1
                if msg_id == NAT_CONNECT:
                    self.connects += 1
                    self.clients.add(addr)
                    self.sock.sendto(info, addr)
                elif msg_id == NAT_REQUEST_MODELDEF:
                    self.modeldef_requests += 1
                    self.sock.sendto(encode_modeldef(self.names, self.version), addr)
                elif msg_id == NAT_KEEPALIVE:
                    self.keepalives += 1
            except (socket.timeout, BlockingIOError, ConnectionRefusedError):
                pass
            now = time.monotonic()
            if now < nxt or not self.clients:
                continue
            nxt = max(nxt + period, now - period)
            if self.max_frames is not None and frame >= self.max_frames:
                continue
            ts = frame * period
            bodies, truth, tracked = [], {}, set()
            for bid in self.bodies:
                x, y, z, yaw = self.pose(bid, ts)
                pos, quat = enu_to_motive(x, y, z, yaw, self.axes)
                ok = not (self.untracked and self.untracked(bid, frame))
                bodies.append(RigidBody(bid, pos, quat, ok, 0.0003))
                truth[bid] = (x, y, z, yaw)
                if ok:
                    tracked.add(bid)
            pkt = encode_frame(frame, bodies, ts, self.version)
            self.sent.append((frame, ts, truth, tracked))
            for c in list(self.clients):
                try:
                    self.sock.sendto(pkt, c)
                    if self.garbage_every and frame % self.garbage_every == 0:
                        self.sock.sendto(pkt[: len(pkt) // 3], c)  # truncated frame
                        self.sock.sendto(b"\x07", c)               # no header
                except OSError:
                    pass
            frame += 1
        self.sock.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mocap_bridge.natnet_fake",
                                description="fake OptiTrack Motive NatNet server on loopback")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int_range(0, 65535), default=1510)
    p.add_argument("--bodies", default="1",
                   help="comma-separated rigid body ids, each optionally ID:NAME (the Motive asset name)")
    p.add_argument("--rate", type=finite_float(0.1, 1e4), default=120.0)
    p.add_argument("--version", default="4.1", help="NatNet version to speak (e.g. 3.1, 4.1)")
    a = p.parse_args(argv)
    ver = tuple(int(v) for v in a.version.split("."))
    specs = [b.partition(":") for b in a.bodies.split(",")]
    srv = FakeNatNetServer(a.host, a.port, [int(i) for i, _, _ in specs], a.rate, ver,
                           names={int(i): n for i, _, n in specs if n})
    print(f"fake natnet on {srv.addr[0]}:{srv.addr[1]} bodies={srv.bodies} rate={a.rate} "
          f"version={a.version}", flush=True)
    srv.start()
    try:
        while srv.is_alive():
            srv.join(0.5)
    except KeyboardInterrupt:
        srv.stop.set()
    return 0


if __name__ == "__main__":
    sys.exit(main())
