"""Zenoh session set-up shared by every process (contracts section 6).

Peer mode, multicast scouting off, explicit `tcp/127.0.0.1:<port>` endpoints; `--zenoh-config FILE`
loads a full zenoh JSON5 configuration first (TLS, authentication, access control: see
docs/SAFETY.md and config/zenoh/), and the explicit flags then override its endpoints and mode.

Payloads are UTF-8 JSON objects with a `schema` field. `decode` never raises anything but
`PayloadError`, whose `reason` names the rejection for the counters: the size is checked before
parsing (`MAX_PAYLOAD_BYTES`), the fields used must be finite (`1e400`, `NaN`), integers short,
nesting is bounded, and required fields have their type.
"""
from __future__ import annotations

import collections
import json
import math
import queue
import socket
import threading
from dataclasses import dataclass, field
from typing import Any

TRUTH_SCHEMA = "rover.truth/1"
POSE_SCHEMA = "rover.pose/1"
ESTIMATE_SCHEMA = "rover.estimate/1"


def truth_key(name: str) -> str:
    return f"rover/{name}/truth"


def pose_key(name: str) -> str:
    return f"rover/{name}/mocap/pose"


def estimate_key(name: str) -> str:
    return f"rover/{name}/gcs/estimate"


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests and `demo`)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def normalize_endpoint(ep: str) -> str:
    """`7447` or `127.0.0.1:7447` -> `tcp/127.0.0.1:7447`; full locators pass unchanged."""
    if "/" in ep:
        return ep
    if ep.isdigit():
        return f"tcp/127.0.0.1:{ep}"
    return f"tcp/{ep}"


@dataclass(frozen=True)
class ZenohEndpoints:
    """Where a process listens and what it connects to; `mode` is peer or client (None: the
    config file's); `config_file` a zenoh JSON5 configuration loaded first."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str | None = "peer"
    config_file: str | None = None


class ZenohConfigError(ValueError):
    """A `--zenoh-config` file that zenoh cannot load, or a session that cannot open."""


def make_config(ep: ZenohEndpoints):
    """The zenoh.Config of `ep`: the file (if any), then scouting off and the explicit flags."""
    import zenoh

    if ep.config_file:
        import os

        if not os.path.isfile(ep.config_file):
            raise ZenohConfigError(f"--zenoh-config {ep.config_file}: no such file")
        try:
            conf = zenoh.Config.from_file(ep.config_file)
        except Exception as e:   # zenoh.ZError: one line naming the file
            raise ZenohConfigError(f"--zenoh-config {ep.config_file}: {_one_line(e)}") from None
    else:
        conf = zenoh.Config()
    mode = ep.mode or (None if ep.config_file else "peer")
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    # never multicast on a shared lab network: every peer is named explicitly
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not ep.config_file:
        conf.insert_json5("scouting/gossip/enabled", "true")
    if ep.listen or not ep.config_file:
        conf.insert_json5("listen/endpoints", json.dumps([normalize_endpoint(e) for e in ep.listen]))
    if ep.connect or not ep.config_file:
        conf.insert_json5("connect/endpoints", json.dumps([normalize_endpoint(e) for e in ep.connect]))
    return conf


def open_session(ep: ZenohEndpoints):
    """Open a zenoh session with multicast scouting disabled and only explicit endpoints."""
    import zenoh

    conf = make_config(ep)
    try:
        return zenoh.open(conf)
    except Exception as e:
        where = f" (--zenoh-config {ep.config_file})" if ep.config_file else ""
        raise ZenohConfigError(f"cannot open the zenoh session{where}: {_one_line(e)}") from None


def _one_line(e: BaseException, limit: int = 240) -> str:
    """A zenoh error (multi-line, with a Rust source location) as one line."""
    import re

    text = " ".join(part.strip(" |") for part in str(e).splitlines() if part.strip(" |"))
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)
    text = re.sub(r"\s+", " ", text).strip()
    return (text or repr(e))[:limit]


def add_zenoh_args(parser) -> None:
    """The `--zenoh-listen EP | --zenoh-connect EP` flags of contracts section 7, and
    `--zenoh-config FILE` (TLS, authentication, access control: docs/SAFETY.md)."""
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="EP",
                        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                        help="zenoh session mode (default peer, or the --zenoh-config file's; "
                             "client to use a router)")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="zenoh JSON5 configuration loaded first (TLS, user/password, access "
                             "control; config/zenoh/lab-*.json5); the flags above override its "
                             "endpoints and mode")


def endpoints_from_args(args) -> ZenohEndpoints:
    cfg = getattr(args, "zenoh_config", None)
    mode = getattr(args, "zenoh_mode", None) or (None if cfg else "peer")
    return ZenohEndpoints(tuple(args.zenoh_listen), tuple(args.zenoh_connect), mode, cfg)


def encode(obj: dict[str, Any]) -> bytes:
    """JSON-encode a payload; non-finite floats become null (JSON has no NaN)."""
    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return v
    return json.dumps({k: fix(v) for k, v in obj.items()}, separators=(",", ":")).encode()


MAX_PAYLOAD_BYTES = 16384
"""Largest payload decoded (a pose or truth message is about 200 bytes); larger ones are
rejected before any parsing, so a flood of big payloads costs a length check each."""

MAX_INT_DIGITS = 20
"""Longest integer literal accepted (a 64-bit counter has 20 digits); a 5000-digit integer is a
rejection, not seconds of big-number arithmetic."""

MAX_DEPTH = 8
"""Deepest nesting of arrays/objects accepted (payloads are flat objects with short lists)."""


class PayloadError(ValueError):
    """A zenoh payload that is not the expected JSON object; counted by `reason`, never fatal."""

    def __init__(self, message: str, reason: str = "bad_payload"):
        super().__init__(message)
        self.reason = reason


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise PayloadError(f"integer of {len(text)} digits", "number_too_long")
    return int(text)


def _parse_constant(text: str):
    raise PayloadError(f"{text} is not JSON", "nonfinite")


def _max_depth(b: bytes) -> int:
    """Nesting depth of brackets outside strings; a cheap pre-check before `json.loads`."""
    if b.count(b"[") + b.count(b"{") <= MAX_DEPTH:
        return 0
    depth = top = 0
    in_str = esc = False
    for c in b:
        if in_str:
            if esc:
                esc = False
            elif c == 0x5C:
                esc = True
            elif c == 0x22:
                in_str = False
        elif c == 0x22:
            in_str = True
        elif c in (0x5B, 0x7B):
            depth += 1
            if depth > top:
                top = depth
                if top > MAX_DEPTH:
                    return top
        elif c in (0x5D, 0x7D):
            depth -= 1
    return top


def loads(payload, max_bytes: int = MAX_PAYLOAD_BYTES) -> Any:
    """`json.loads` of untrusted bytes; raises only `PayloadError` (with a `reason`)."""
    try:
        n = len(payload)
    except TypeError:
        raise PayloadError("payload has no length", "bad_payload") from None
    if n > max_bytes:
        raise PayloadError(f"payload of {n} bytes > {max_bytes}", "too_large")
    try:
        b = bytes(payload)
    except Exception as e:
        raise PayloadError(f"unreadable payload: {e!r}", "bad_payload") from None
    if _max_depth(b) > MAX_DEPTH:
        raise PayloadError(f"nesting deeper than {MAX_DEPTH}", "too_deep")
    try:
        text = b.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PayloadError(f"not UTF-8: {e}", "bad_json") from None
    try:
        # floats parse natively (a hook per float costs more than the rest of the decode): an
        # overflow such as 1e400 becomes inf, which every field check below rejects
        return json.loads(text, parse_int=_parse_int, parse_constant=_parse_constant)
    except PayloadError:
        raise
    except (ValueError, RecursionError, MemoryError) as e:   # JSONDecodeError is a ValueError
        raise PayloadError(f"not JSON: {str(e)[:80]}", "bad_json") from None


def finite_number(v: Any) -> bool:
    """A JSON number that is finite (bool is not a number here)."""
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def decode(payload: bytes, schema: str, required: tuple[str, ...] = (),
           max_bytes: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Parse a JSON payload and check its schema and the finite numeric `required` fields;
    an optional `seq` must be a non-negative integer. Raises only `PayloadError`."""
    obj = loads(payload, max_bytes)
    if not isinstance(obj, dict):
        raise PayloadError("payload is not a JSON object", "not_object")
    if obj.get("schema") != schema:
        s = obj.get("schema")
        raise PayloadError(f"schema {str(s)[:40]!r} != {schema!r}", "wrong_schema")
    for k in required:
        v = obj.get(k)
        if not finite_number(v):
            reason = ("missing_field" if k not in obj else
                      "nonfinite" if isinstance(v, float) else "bad_field")
            raise PayloadError(f"field {k!r} is not a finite number: {str(v)[:40]!r}", reason)
    seq = obj.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int) or seq < 0):
        raise PayloadError(f"field 'seq' is not a non-negative integer: {str(seq)[:40]!r}", "bad_field")
    return obj


@dataclass
class Counter:
    """Named counters for counted rejections and statistics."""

    counts: dict[str, int] = field(default_factory=dict)

    def inc(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n


class BoundedQueue:
    """A bounded multi-producer queue with `queue.SimpleQueue`'s `put`/`get`/`get_nowait`.

    Full: the oldest item is dropped and counted (`dropped`); a producer never blocks (a Zenoh
    callback thread must not stall) and memory never grows past `maxsize` items."""

    def __init__(self, maxsize: int = 256):
        self.maxsize = int(maxsize)
        self._dq: collections.deque = collections.deque()
        self._cv = threading.Condition(threading.Lock())
        self.dropped = 0
        self.dropped_by_vehicle: dict[int, int] = {}

    def put(self, item) -> None:
        with self._cv:
            if len(self._dq) >= self.maxsize:
                old = self._dq.popleft()
                self.dropped += 1
                i = old[0] if isinstance(old, tuple) and old else -1
                self.dropped_by_vehicle[i] = self.dropped_by_vehicle.get(i, 0) + 1
            self._dq.append(item)
            self._cv.notify()

    def get(self, block: bool = True, timeout: "float | None" = None):
        with self._cv:
            if not self._dq:
                if not block:
                    raise queue.Empty
                self._cv.wait(timeout)
                if not self._dq:
                    raise queue.Empty
            return self._dq.popleft()

    def get_nowait(self):
        return self.get(block=False)

    def qsize(self) -> int:
        return len(self._dq)

    def empty(self) -> bool:
        return not self._dq
