"""MAVLink transport: a TCP server with several clients and a UDP link to a GCS address.

One pymavlink codec (`MAVLink` object, robust parsing) per channel, non-blocking sockets, one
`selectors` loop; nothing here ever blocks or raises on bad input. Outgoing MAVLink2; MAVLink1
input accepted. A slow TCP client gets a bounded send queue (whole packets beyond it are
dropped and counted) so it can never stall the simulation.

Input is bounded too, as ArduPilot's scheduler gives each link a time slice: parsed messages wait
in a per-channel queue, the SITL handles a time-budgeted share of them per loop pass
(`take_pending`), and a channel with `READ_WATERMARK` messages waiting is not read (parsing costs
as much as handling), so a flood backs up in the peer's TCP window (or the kernel drops UDP)
instead of starving the physics loop.

Signing (see `security`): with a key every codec signs its output and the receive codec drops
unsigned or badly signed packets (counted per channel in `rx_unsigned_rejected`).
"""
from __future__ import annotations

import errno
import selectors
import socket
from collections import deque

from .security import StrictSigningMAVLink, configure_codec

MAX_TCP_BACKLOG = 1 << 20
"""Bytes queued for one TCP client before new packets are dropped."""
SOFT_TCP_BACKLOG = 1 << 16
"""Beyond this many queued bytes a TCP client gets only the messages that keep a GCS in control
(`ESSENTIAL_IDS`); the rest are dropped and counted, as ArduPilot drops a message when the
link has no payload space, so replies to a flood never queue up ahead of the heartbeat."""
ESSENTIAL_IDS = frozenset({0, 77, 253})  # HEARTBEAT, COMMAND_ACK, STATUSTEXT
MAX_PENDING = 512
"""Parsed messages queued per channel at most (beyond it they are dropped and counted)."""
READ_WATERMARK = 64
"""A channel with this many parsed messages waiting is not read: parsing costs as much as
handling, so only what the loop can handle soon is parsed."""
TCP_READ_BYTES = 2048
"""Bytes read from one TCP client per loop pass (a few dozen messages)."""
UDP_READS = 64
"""Datagrams read per loop pass."""
MAX_TCP_CLIENTS = 32
"""Further connections are closed at once (and counted), so a runaway client cannot exhaust
file descriptors."""


class Channel:
    """One MAVLink peer: its codec, send path and per-channel state (set by the shell)."""

    def __init__(self, kind: str, label: str, src_system: int, src_component: int = 1):
        self.kind = kind
        self.label = label
        self.link_id = 0
        self.signing: tuple[bytes | None, int] = (None, 0)
        self.mav = StrictSigningMAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.mav.robust_parsing = True
        self.rx_mav = self._new_rx()
        self.pending: deque = deque()
        self.rx_unsigned_rejected = 0
        self.rx_dropped = 0
        self.sched = None
        self.param_queue: list[int] = []
        self.closed = False
        self.tx_packets = 0
        self.tx_dropped = 0
        self.rx_packets = 0
        self.rx_bad = 0

    def _new_rx(self):
        rx = StrictSigningMAVLink(None, srcSystem=self.mav.srcSystem,
                                  srcComponent=self.mav.srcComponent)
        rx.robust_parsing = True
        key, ts = getattr(self, "signing", (None, 0))
        configure_codec(rx, key, self.link_id, ts)
        return rx

    def set_signing(self, key: bytes | None, timestamp: int) -> None:
        self.signing = (key, timestamp)
        configure_codec(self.mav, key, self.link_id, timestamp)
        configure_codec(self.rx_mav, key, self.link_id, timestamp)

    def send(self, msg) -> None:
        if self.backlog() > SOFT_TCP_BACKLOG and msg.get_msgId() not in ESSENTIAL_IDS:
            self.tx_dropped += 1
            return
        try:
            data = msg.pack(self.mav)
        except Exception:  # a value that does not fit its field: count, never crash
            self.tx_dropped += 1
            return
        self.write(data)

    def backlog(self) -> int:
        """Bytes queued for this peer and not yet sent."""
        return 0

    def write(self, data: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def parse(self, data: bytes) -> list:
        try:
            msgs = self.rx_mav.parse_buffer(data) or []
        except Exception:
            self.rx_bad += 1
            self.rx_mav = self._new_rx()
            return []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")):  # unsigned or forged
                    self.rx_unsigned_rejected += 1
                else:
                    self.rx_bad += 1
            else:
                good.append(m)
        self.rx_packets += len(good)
        return good

    def queue(self, msgs: list) -> None:
        """Queue parsed messages for the loop; beyond MAX_PENDING they are dropped (counted)."""
        room = MAX_PENDING - len(self.pending)
        if len(msgs) > room:
            self.rx_dropped += len(msgs) - max(room, 0)
            msgs = msgs[:max(room, 0)]
        self.pending.extend(msgs)


class TcpChannel(Channel):
    def __init__(self, sock: socket.socket, hub: "LinkHub", src_system: int):
        peer = sock.getpeername()
        super().__init__("tcp", f"tcp:{peer[0]}:{peer[1]}", src_system)
        self.sock = sock
        self.hub = hub
        self.out = bytearray()

    def backlog(self) -> int:
        return len(self.out)

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        if self.out:
            if len(self.out) + len(data) > MAX_TCP_BACKLOG:
                self.tx_dropped += 1
                return
            self.out += data
            return
        try:
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self.hub.close_channel(self)
            return
        self.tx_packets += 1
        if n < len(data):
            self.out += data[n:]
            self.hub.want_write(self, True)

    def flush(self) -> None:
        if not self.out or self.closed:
            return
        try:
            n = self.sock.send(self.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.hub.close_channel(self)
            return
        del self.out[:n]
        if not self.out:
            self.hub.want_write(self, False)


class UdpChannel(Channel):
    def __init__(self, sock: socket.socket, peer: tuple[str, int], src_system: int):
        super().__init__("udp", f"udp:{peer[0]}:{peer[1]}", src_system)
        self.sock = sock
        self.peer = peer
        self.rejected_sources = 0

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
            self.tx_packets += 1
        except OSError:  # nobody listening yet (ICMP refused), buffer full, ...
            self.tx_dropped += 1


class LinkHub:
    """Owns the sockets; `poll(timeout)` returns [(channel, [messages])]."""

    def __init__(self, tcp_port: int | None, udp_out: tuple[str, int] | None, src_system: int,
                 tcp_host: str = "127.0.0.1", udp_bind: tuple[str, int] = ("127.0.0.1", 0)):
        self.sel = selectors.DefaultSelector()
        self.src_system = src_system
        self.channels: list[Channel] = []
        self.new_channels: list[Channel] = []
        self.closed_rx_bad = 0
        self.closed_unsigned = 0
        self.refused_clients = 0
        self.signing: tuple[bytes | None, int] = (None, 0)
        self._next_link_id = 0
        self.listener = None
        self.udp = None
        self.tcp_port = None
        if tcp_port is not None:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((tcp_host, tcp_port))
            ls.listen(8)
            ls.setblocking(False)
            self.listener = ls
            self.tcp_port = ls.getsockname()[1]
            self.sel.register(ls, selectors.EVENT_READ, ("listen", None))
        if udp_out is not None:
            us = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            us.bind(udp_bind)
            us.setblocking(False)
            try:
                us.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            except OSError:
                pass
            self.udp = us
            ch = UdpChannel(us, udp_out, src_system)
            self._setup_channel(ch)
            self.udp_channel = ch
            self.channels.append(ch)
            self.new_channels.append(ch)
            self.sel.register(us, selectors.EVENT_READ, ("udp", ch))

    def _setup_channel(self, ch: Channel) -> None:
        ch.link_id = self._next_link_id & 0xFF
        self._next_link_id += 1
        ch.set_signing(*self.signing)

    def set_signing(self, key: bytes | None, timestamp: int) -> None:
        """Sign on every channel (present and future) with `key`; None switches it off."""
        self.signing = (key, timestamp)
        for ch in self.channels:
            ch.set_signing(key, timestamp)

    def has_pending(self) -> bool:
        return any(ch.pending for ch in self.channels)

    def take_pending(self, budget: int) -> list:
        """Up to `budget` queued (channel, message) pairs, round-robin over the channels."""
        out = []
        chans = [c for c in self.channels if c.pending]
        while chans and len(out) < budget:
            nxt = []
            for ch in chans:
                if ch.closed or not ch.pending:
                    continue
                out.append((ch, ch.pending.popleft()))
                if ch.pending:
                    nxt.append(ch)
                if len(out) >= budget:
                    break
            chans = nxt
        return out

    def want_write(self, ch: TcpChannel, on: bool) -> None:
        if ch.closed:
            return
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self.sel.modify(ch.sock, ev, ("tcp", ch))
        except (KeyError, ValueError, OSError):
            pass

    def close_channel(self, ch: Channel) -> None:
        if ch.closed:
            return
        ch.closed = True
        self.closed_rx_bad += ch.rx_bad
        self.closed_unsigned += ch.rx_unsigned_rejected
        ch.pending.clear()
        if isinstance(ch, TcpChannel):
            try:
                self.sel.unregister(ch.sock)
            except (KeyError, ValueError, OSError):
                pass
            try:
                ch.sock.close()
            except OSError:
                pass
        if ch in self.channels:
            self.channels.remove(ch)

    def poll(self, timeout: float) -> list:
        """Accept, flush and read whatever is ready (waiting at most `timeout` s); parsed
        messages go to the channels' queues (`take_pending`). Returns []."""
        out: list = []
        if self.has_pending():
            timeout = 0.0
        try:
            events = self.sel.select(max(timeout, 0.0))
        except InterruptedError:
            return out
        for key, mask in events:
            kind, ch = key.data
            if kind == "listen":
                self._accept()
            elif kind == "udp":
                self._read_udp(ch, out)
            else:
                if mask & selectors.EVENT_WRITE:
                    ch.flush()
                if mask & selectors.EVENT_READ and not ch.closed:
                    self._read_tcp(ch, out)
        return out

    def _accept(self) -> None:
        for _ in range(8):
            try:
                s, _addr = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if sum(1 for c in self.channels if c.kind == "tcp") >= MAX_TCP_CLIENTS:
                self.refused_clients += 1
                s.close()
                continue
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                ch = TcpChannel(s, self, self.src_system)
            except OSError:
                s.close()
                continue
            self._setup_channel(ch)
            self.channels.append(ch)
            self.new_channels.append(ch)
            self.sel.register(s, selectors.EVENT_READ, ("tcp", ch))

    def _read_tcp(self, ch: TcpChannel, out: list) -> None:
        if len(ch.pending) >= READ_WATERMARK:
            return  # leave it in the socket: the peer's window fills, the loop keeps its pace
        try:
            data = ch.sock.recv(TCP_READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.close_channel(ch)
            return
        if not data:
            self.close_channel(ch)
            return
        msgs = ch.parse(data)
        if msgs:
            ch.queue(msgs)

    def _read_udp(self, ch: UdpChannel, out: list) -> None:
        for _ in range(UDP_READS):
            if len(ch.pending) >= READ_WATERMARK:
                return
            try:
                data, addr = self.udp.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # ECONNREFUSED from an earlier send: ignore
                if e.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    continue
                return
            if (addr[0], addr[1]) != ch.peer:
                ch.rejected_sources += 1
                continue
            msgs = ch.parse(data)
            if msgs:
                ch.queue(msgs)

    def take_new_channels(self) -> list:
        new, self.new_channels = self.new_channels, []
        return new

    def set_src_system(self, sysid: int) -> None:
        self.src_system = sysid
        for ch in self.channels:
            ch.mav.srcSystem = sysid

    def close(self) -> None:
        for ch in list(self.channels):
            self.close_channel(ch)
        for s in (self.listener, self.udp):
            if s is not None:
                try:
                    self.sel.unregister(s)
                except (KeyError, ValueError, OSError):
                    pass
                s.close()
        self.sel.close()
