"""Zenoh session set-up shared by every process (contracts section 6).

Peer mode, multicast scouting off, explicit `tcp/127.0.0.1:<port>` endpoints. Payloads are UTF-8
JSON objects with a `schema` field; `decode` turns a broken payload into a counted rejection
instead of an exception.
"""
from __future__ import annotations

import json
import math
import socket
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
    """Where a process listens and what it connects to; `mode` is peer or client."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"


def open_session(ep: ZenohEndpoints):
    """Open a zenoh session with multicast scouting disabled and only explicit endpoints."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(ep.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    conf.insert_json5("listen/endpoints", json.dumps([normalize_endpoint(e) for e in ep.listen]))
    conf.insert_json5("connect/endpoints", json.dumps([normalize_endpoint(e) for e in ep.connect]))
    return zenoh.open(conf)


def add_zenoh_args(parser) -> None:
    """The `--zenoh-listen EP | --zenoh-connect EP` flags of contracts section 7."""
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="EP",
                        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                        help="zenoh session mode (default peer; client to use a router)")


def endpoints_from_args(args) -> ZenohEndpoints:
    return ZenohEndpoints(tuple(args.zenoh_listen), tuple(args.zenoh_connect), args.zenoh_mode)


def encode(obj: dict[str, Any]) -> bytes:
    """JSON-encode a payload; non-finite floats become null (JSON has no NaN)."""
    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return v
    return json.dumps({k: fix(v) for k, v in obj.items()}, separators=(",", ":")).encode()


class PayloadError(ValueError):
    """A zenoh payload that is not the expected JSON object; counted, never fatal."""


def decode(payload: bytes, schema: str, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Parse a JSON payload and check its schema and the finite numeric `required` fields."""
    try:
        obj = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PayloadError(f"not UTF-8 JSON: {e}") from None
    if not isinstance(obj, dict):
        raise PayloadError("payload is not a JSON object")
    if obj.get("schema") != schema:
        raise PayloadError(f"schema {obj.get('schema')!r} != {schema!r}")
    for k in required:
        v = obj.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise PayloadError(f"field {k!r} is not a finite number: {v!r}")
    return obj


@dataclass
class Counter:
    """Named counters for counted rejections and statistics."""

    counts: dict[str, int] = field(default_factory=dict)

    def inc(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n
