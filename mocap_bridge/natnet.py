"""OptiTrack NatNet: a small client of our own (rigid bodies only) and the frame codec.

Wire format (little-endian; NatNet SDK 2.x-4.1, the layout of the SDK's `NatNetClient.py` and of
the `natnet` package on PyPI): every packet is ``uint16 message id, uint16 payload bytes,
payload``. NAT_CONNECT (0) from the client to Motive's command port (1510) is answered by
NAT_SERVERINFO (1: 256-byte application name, 4-byte application version, 4-byte NatNet
version, ...), after which Motive streams NAT_FRAMEOFDATA (7) packets -- in unicast mode to the
socket that sent the connect (kept alive with NAT_KEEPALIVE, 10), in multicast mode to
239.255.42.99:1511. A frame is: frame number, marker sets, unlabeled markers, rigid bodies
(id, position m, quaternion qx qy qz qw, per-version extras, `tracking valid` bit in the params
since 2.6), skeletons (2.1+), assets (4.1+), labeled markers (2.3+), force plates (2.9+),
devices (2.11+), then the suffix with timecode and the timestamp (s; double since 2.7). From 4.1
every section count is followed by the section's size in bytes.

Why our own: the PyPI `natnet` 0.3.0 client works, but reads uint64 with the platform-dependent
struct code "L", sends a keep-alive per received packet and prints warnings to stdout; parsing
only what the bridge needs is ~150 lines and has no dependency.
"""
from __future__ import annotations

import math
import socket
import struct
import threading
import time
from typing import NamedTuple, Optional

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100




class NatNetError(ValueError):
    """A malformed or truncated NatNet packet."""


class RigidBody(NamedTuple):
    id: int
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # qx, qy, qz, qw
    tracking_valid: bool
    mean_error: float


class Frame(NamedTuple):
    frame_number: int
    rigid_bodies: list
    timestamp: Optional[float]  # Motive's clock (s); None if the frame's tail was unreadable


class ServerInfo(NamedTuple):
    app_name: str
    app_version: tuple
    natnet_version: tuple


def parse_hostport(spec: str, default_port: int) -> tuple[str, int]:
    """`HOST[:PORT]` -> (host, port); raises ConfigError on a bad spec."""
    from rover_common.config import ConfigError

    host, sep, port = spec.rpartition(":")
    if not sep:
        host, port = spec, str(default_port)
    try:
        p = int(port)
        if not 0 < p < 65536:
            raise ValueError
    except ValueError:
        raise ConfigError(f"natnet server {spec!r}: expected HOST:PORT") from None
    if not host:
        raise ConfigError(f"natnet server {spec!r}: expected HOST:PORT")
    return host, p


# --- decoding ---------------------------------------------------------------------------------

class _Reader:
    __slots__ = ("b", "o")

    def __init__(self, b: bytes, o: int = 0):
        self.b = b
        self.o = o

    def take(self, fmt: str):
        s = struct.Struct("<" + fmt)
        try:
            v = s.unpack_from(self.b, self.o)
        except struct.error:
            raise NatNetError(f"truncated at byte {self.o} reading {fmt!r}") from None
        self.o += s.size
        return v

    def u32(self) -> int:
        return self.take("I")[0]

    def cstring(self) -> str:
        end = self.b.find(b"\0", self.o)
        if end < 0:
            raise NatNetError(f"unterminated string at byte {self.o}")
        s = self.b[self.o:end].decode("utf-8", "replace")
        self.o = end + 1
        return s

    def skip(self, n: int) -> None:
        if n < 0 or self.o + n > len(self.b):
            raise NatNetError(f"truncated at byte {self.o} skipping {n}")
        self.o += n

    def count(self, version, limit: int = 100_000) -> int:
        n = self.u32()
        if n > limit:
            raise NatNetError(f"implausible count {n} at byte {self.o - 4}")
        if version >= (4, 1):
            self.u32()  # section size in bytes
        return n


def parse_server_info(payload: bytes) -> ServerInfo:
    if len(payload) < 264:
        raise NatNetError(f"server info too short ({len(payload)} bytes)")
    name = payload[:256].split(b"\0", 1)[0].decode("utf-8", "replace")
    return ServerInfo(name, tuple(payload[256:260]), tuple(payload[260:264]))


def _rigid_body(r: _Reader, version) -> RigidBody:
    rid, px, py, pz, qx, qy, qz, qw = r.take("I3f4f")
    if version < (3, 0):
        nm = r.u32()
        if nm > 10_000:
            raise NatNetError(f"implausible rigid body marker count {nm}")
        r.skip(12 * nm)
        if version >= (2, 0):
            r.skip(8 * nm)  # ids, sizes
    err = r.take("f")[0] if version >= (2, 0) else math.nan
    valid = True
    if version >= (2, 6):
        valid = bool(r.take("H")[0] & 0x01)
    return RigidBody(rid, (px, py, pz), (qx, qy, qz, qw), valid, err)


def parse_frame(payload: bytes, version) -> Frame:
    """Decode a NAT_FRAMEOFDATA payload (without the 4-byte header) of NatNet `version`."""
    version = tuple(version[:2])
    r = _Reader(payload)
    frame_number = r.take("i")[0]
    for _ in range(r.count(version)):           # marker sets
        r.cstring()
        nm = r.u32()
        r.skip(12 * nm)
    r.skip(12 * r.count(version))                # unlabeled ("other") markers
    bodies = [_rigid_body(r, version) for _ in range(r.count(version))]
    try:
        ts = _frame_tail(r, version)
    except NatNetError:
        ts = None
    return Frame(frame_number, bodies, ts)


def _frame_tail(r: _Reader, version) -> float:
    if version >= (2, 1):                        # skeletons
        for _ in range(r.count(version)):
            r.u32()
            for _ in range(r.u32()):
                _rigid_body(r, version)
    if version >= (4, 1):                        # assets
        for _ in range(r.count(version)):
            r.u32()
            r.skip(38 * r.u32())                 # id, pos, rot, mean error, params
            r.skip(26 * r.u32())                 # id, pos, size, params, residual
    if version >= (2, 3):                        # labeled markers
        per = 20 + (2 if version >= (2, 6) else 0) + (4 if version >= (3, 0) else 0)
        r.skip(per * r.count(version))
    for since in ((2, 9), (2, 11)):              # force plates, devices
        if version >= since:
            for _ in range(r.count(version)):
                r.u32()
                for _ in range(r.u32()):
                    r.skip(4 * r.u32())
    r.take("II")                                 # timecode, sub
    return float(r.take("d" if version >= (2, 7) else "f")[0])


def split_packet(data: bytes) -> tuple[int, bytes]:
    if len(data) < 4:
        raise NatNetError(f"packet of {len(data)} bytes has no header")
    msg_id, size = struct.unpack_from("<HH", data, 0)
    payload = data[4:]
    if size != len(payload) and not (msg_id == NAT_FRAMEOFDATA and len(payload) > 0xFFFF):
        raise NatNetError(f"header says {size} payload bytes, packet has {len(payload)}")
    return msg_id, payload


def parse_modeldef(payload: bytes, version) -> dict[str, int]:
    """Rigid body names -> streaming ids from a NAT_MODELDEF payload (NatNet 2.0+).

    Layout (the SDK's `unpack_data_descriptions`): int32 count, then per description int32 type
    (0 marker set, 1 rigid body, 2 skeleton, others: force plate, device, camera, asset), from 4.1
    an int32 size in bytes, then the body. A rigid body is: name, int32 id, int32 parent id, 3
    float32 offset; from 3.0 int32 marker count, 3 float32 per marker, from 3.0 an int32 active
    label per marker, from 4.0 a name per marker. A skeleton holds rigid bodies. Descriptions
    this parser cannot size (other types before 4.1) end the parse: the names found so far are
    returned, since rigid bodies are what the bridge maps."""
    r = _Reader(payload)
    out: dict[str, int] = {}
    n = r.u32()
    if n > 100_000:
        raise NatNetError(f"implausible model description count {n}")
    for _ in range(n):
        kind = r.take("i")[0]
        size = r.u32() if version >= (4, 1) else None
        start = r.o
        if kind == 0:
            r.cstring()
            for _m in range(_count(r)):
                r.cstring()
        elif kind == 1:
            name, rid = _rb_description(r, version)
            out[name] = rid
        elif kind == 2:
            r.cstring()
            r.take("i")
            for _b in range(_count(r)):
                _rb_description(r, version)
        elif size is None:
            break
        if size is not None:
            r.o = start
            r.skip(size)
    return out


def _count(r: _Reader, limit: int = 100_000) -> int:
    n = r.take("i")[0]
    if not 0 <= n <= limit:
        raise NatNetError(f"implausible count {n} at byte {r.o - 4}")
    return n


def _rb_description(r: _Reader, version) -> tuple[str, int]:
    name = r.cstring() if version >= (2, 0) else ""
    rid, _parent = r.take("ii")
    r.take("3f")
    if version >= (3, 0):
        nm = _count(r)
        r.skip(12 * nm + 4 * nm)
        if version >= (4, 0):
            for _ in range(nm):
                r.cstring()
    return name, rid


# --- encoding (the fake server, tests, bench) -------------------------------------------------

def encode_modeldef(bodies: dict[int, str], version=(4, 1), marker_sets=("all",), n_markers: int = 3) -> bytes:
    """NAT_MODELDEF packet: marker sets (names only), then one rigid body per {id: name}."""
    descs: list[tuple[int, bytes]] = []
    for ms in marker_sets:
        body = ms.encode() + b"\0" + struct.pack("<i", 2) + b"m1\0m2\0"
        descs.append((0, body))
    for rid, name in bodies.items():
        body = name.encode() + b"\0" + struct.pack("<ii3f", rid, -1, 0.0, 0.0, 0.0)
        if version >= (3, 0):
            body += struct.pack("<i", n_markers) + struct.pack(f"<{3 * n_markers}f", *([0.01] * 3 * n_markers))
            body += struct.pack(f"<{n_markers}i", *range(1, n_markers + 1))
            if version >= (4, 0):
                body += b"".join(f"{name}_{k}".encode() + b"\0" for k in range(n_markers))
        descs.append((1, body))
    out = struct.pack("<i", len(descs))
    for kind, body in descs:
        out += struct.pack("<i", kind)
        if version >= (4, 1):
            out += struct.pack("<i", len(body))
        out += body
    return encode_packet(NAT_MODELDEF, out)


def encode_packet(msg_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", msg_id, len(payload) & 0xFFFF) + payload


def encode_request(msg_id: int, text: str = "") -> bytes:
    return encode_packet(msg_id, text.encode() + b"\0")


def encode_server_info(app: str = "Motive", app_version=(3, 1, 0, 0),
                       natnet_version=(4, 1, 0, 0)) -> bytes:
    name = app.encode()[:255].ljust(256, b"\0")
    body = name + bytes(app_version) + bytes(natnet_version)
    body += struct.pack("<QHB4s", 1_000_000_000, 1511, 0, bytes([239, 255, 42, 99]))
    return encode_packet(NAT_SERVERINFO, body)


def _section(version, items: list[bytes]) -> bytes:
    data = b"".join(items)
    head = struct.pack("<I", len(items))
    if version >= (4, 1):
        head += struct.pack("<I", len(data))
    return head + data


def _encode_rb(rb: RigidBody, version) -> bytes:
    out = struct.pack("<I3f4f", rb.id, *rb.pos, *rb.quat)
    if version < (3, 0):
        out += struct.pack("<I", 1) + struct.pack("<3f", *rb.pos)
        if version >= (2, 0):
            out += struct.pack("<If", 1, 0.014)
    if version >= (2, 0):
        out += struct.pack("<f", rb.mean_error)
    if version >= (2, 6):
        out += struct.pack("<H", 1 if rb.tracking_valid else 0)
    return out


def encode_frame(frame_number: int, bodies: list, timestamp: float, version=(4, 1),
                 n_markers: int = 4, with_extras: bool = True) -> bytes:
    """A full NAT_FRAMEOFDATA packet as Motive sends it (marker set, markers, bodies, ...)."""
    version = tuple(version[:2])
    mk = [struct.pack("<3f", 0.1 * i, 0.05, -0.1 * i) for i in range(n_markers)]
    msets = [b"all\0" + struct.pack("<I", n_markers) + b"".join(mk)] if with_extras else []
    out = struct.pack("<i", frame_number)
    out += _section(version, msets)
    out += _section(version, mk[:1] if with_extras else [])
    out += _section(version, [_encode_rb(rb, version) for rb in bodies])
    if version >= (2, 1):
        skel = [struct.pack("<II", 7, 1) + _encode_rb(RigidBody(65537, (0, 1, 0), (0, 0, 0, 1), True, 0.0), version)]
        out += _section(version, skel if with_extras else [])
    if version >= (4, 1):
        asset = struct.pack("<II", 3, 1) + struct.pack("<I3f4ffH", 1, 0, 0, 0, 0, 0, 0, 1, 0.0, 1)
        asset += struct.pack("<I", 1) + struct.pack("<I3ffHf", 2, 0, 0, 0, 0.01, 0, 0.0)
        out += _section(version, [asset] if with_extras else [])
    if version >= (2, 3):
        lm = struct.pack("<I3ff", 1 << 16 | 1, 0.1, 0.2, 0.3, 0.014)
        if version >= (2, 6):
            lm += struct.pack("<H", 0x04)
        if version >= (3, 0):
            lm += struct.pack("<f", 0.0002)
        out += _section(version, [lm] * n_markers if with_extras else [])
    for since in ((2, 9), (2, 11)):
        if version >= since:
            dev = struct.pack("<II", 1, 2) + struct.pack("<I2f", 2, 0.5, 0.6) + struct.pack("<I1f", 1, 9.0)
            out += _section(version, [dev] if with_extras else [])
    out += struct.pack("<II", 0, 0)
    out += struct.pack("<d" if version >= (2, 7) else "<f", timestamp)
    if version >= (3, 0):
        hi = int(timestamp * 1e9)
        out += struct.pack("<QQQ", hi, hi + 1000, hi + 2000)
    if version >= (4, 1):
        out += struct.pack("<II", int(timestamp), 0)
    out += struct.pack("<H", 0) + struct.pack("<i", 0)
    return encode_packet(NAT_FRAMEOFDATA, out)


# --- the client (imperative shell) ------------------------------------------------------------

class NatNetSource(threading.Thread):
    """Receives NatNet frames and puts one POSE item per mapped, tracked rigid body in `inbox`.

    Stamps: the bridge's monotonic clock on receipt (contracts section 6, real mocap); the frame
    number and Motive's timestamp go with it as frame/capture time for `full` metadata.
    Malformed packets, untracked and unknown bodies are counted rejections.
    """

    def __init__(self, cfg, bodies: dict[int, str], inbox, names: dict[str, str] | None = None):
        """`bodies`: streaming id -> rover; `names`: Motive rigid body name -> rover, resolved to
        ids from the model description (NAT_MODELDEF), requested after the server info and again
        while a name is unresolved or when frames show an id it does not know (assets changed)."""
        super().__init__(daemon=True, name="natnet")
        from mocap_bridge.frames import MotiveToEnu

        self.cfg = cfg
        self.bodies = dict(bodies)
        self.names = dict(names or {})
        self.resolved: dict[str, int] = {}
        self.model_defs = 0
        self.inbox = inbox
        self.to_enu = MotiveToEnu(cfg.axes)
        self.stop = threading.Event()
        self.server = parse_hostport(cfg.server, 1510)
        self.version = None
        self.server_info: Optional[ServerInfo] = None
        self.frames = 0

    def _sockets(self):
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        cmd.bind((self.cfg.local_ip, 0))
        cmd.settimeout(0.05)
        socks = [cmd]
        if self.cfg.multicast:
            d = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            d.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            d.bind(("", self.cfg.data_port))
            d.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                         socket.inet_aton(self.cfg.multicast_group) + socket.inet_aton(self.cfg.local_ip))
            d.settimeout(0.05)
            socks.append(d)
        return socks

    def run(self) -> None:
        from mocap_bridge.bridge import POSE, REJECT

        put = self.inbox.put
        mono = time.monotonic
        socks = self._sockets()
        cmd = socks[0]
        last_connect = last_keepalive = last_modeldef = -math.inf
        last_frame = mono()
        try:
            import select
            while not self.stop.is_set():
                now = mono()
                if (self.version is None or now - last_frame > self.cfg.reconnect_s) \
                        and now - last_connect > self.cfg.reconnect_s:
                    self._send(cmd, encode_request(NAT_CONNECT, "Ping"))
                    last_connect = now
                if not self.cfg.multicast and self.version is not None \
                        and now - last_keepalive > self.cfg.keepalive_s:
                    self._send(cmd, encode_request(NAT_KEEPALIVE))
                    last_keepalive = now
                if self.names and self.version is not None and now - last_modeldef > self.cfg.reconnect_s \
                        and (len(self.resolved) < len(self.names) or self._unknown_seen):
                    self._send(cmd, encode_request(NAT_REQUEST_MODELDEF))
                    last_modeldef = now
                    self._unknown_seen = False
                ready, _, _ = select.select(socks, [], [], 0.05)
                for s in ready:
                    try:
                        data, _addr = s.recvfrom(65536)
                    except (BlockingIOError, socket.timeout, ConnectionRefusedError):
                        continue
                    wall = mono()
                    try:
                        msg_id, payload = split_packet(data)
                        if msg_id == NAT_SERVERINFO:
                            self.server_info = parse_server_info(payload)
                            self.version = tuple(self.server_info.natnet_version[:2])
                            continue
                        if msg_id == NAT_MODELDEF:
                            if self.version is not None:
                                self._apply_modeldef(parse_modeldef(payload, self.version))
                            continue
                        if msg_id != NAT_FRAMEOFDATA:
                            continue
                        if self.version is None:
                            put((REJECT, None, "natnet_before_server_info", wall))
                            continue
                        frame = parse_frame(payload, self.version)
                    except NatNetError:
                        put((REJECT, None, "natnet_malformed", wall))
                        continue
                    last_frame = wall
                    self.frames += 1
                    for rb in frame.rigid_bodies:
                        name = self.bodies.get(rb.id)
                        if name is None:
                            self._unknown_seen = bool(self.names)
                            put((REJECT, None, "unknown_body", wall))
                            continue
                        if not rb.tracking_valid:
                            put((REJECT, name, "untracked", wall))
                            continue
                        try:
                            x, y, z, yaw = self.to_enu(rb.pos, rb.quat)
                        except ValueError:
                            put((REJECT, name, "nonfinite", wall))
                            continue
                        put((POSE, name, (wall, x, y, yaw, z, frame.frame_number, frame.timestamp),
                             wall))
        finally:
            for s in socks:
                s.close()

    _unknown_seen = False

    def _apply_modeldef(self, ids_by_name: dict[str, int]) -> None:
        self.model_defs += 1
        for body_name, rover in self.names.items():
            rid = ids_by_name.get(body_name)
            old = self.resolved.get(body_name)
            if old is not None and old != rid and self.bodies.get(old) == rover:
                del self.bodies[old]
            if rid is not None:
                self.bodies[rid] = rover
                self.resolved[body_name] = rid
            else:
                self.resolved.pop(body_name, None)

    def _send(self, sock, data: bytes) -> None:
        try:
            sock.sendto(data, self.server)
        except OSError:
            pass  # server not up yet: retried every reconnect_s
