"""Per-rover disturbance pipeline of `mocap-bridge`: poses in, pose messages out, no I/O.

Wraps the streaming disturbances (`mocap_bridge.disturbances.stream_step`) with what the bridge
adds around them: the hold queue for latency (deliveries are released when the source clock
reaches their due time), the message metadata of contracts section 6 (`receive_only` or `full`),
and the counters the statistics report. Time is the source clock throughout (SITL sim seconds,
log seconds in a replay, the bridge's monotonic clock with a real mocap).
"""
from __future__ import annotations

import math
import zlib
from collections import deque
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from mocap_bridge.disturbances import DisturbanceConfig, stream_init, stream_step
from rover_common.zenoh_session import POSE_SCHEMA

Metadata = Literal["receive_only", "full"]
METADATA_MODES = ("receive_only", "full")


def rover_rng(seed: int, name: str) -> np.random.Generator:
    """Independent, reproducible stream per rover: depends on the seed and the name only."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


@dataclass
class RoverStats:
    """Counters of one rover's stream (see `as_dict`)."""

    received: int = 0
    accepted: int = 0
    published: int = 0
    decimated: int = 0
    dropped: int = 0
    lost: int = 0
    outliers: int = 0
    loss_periods: int = 0
    stale: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def as_dict(self) -> dict:
        return {"received": self.received, "accepted": self.accepted, "published": self.published,
                "decimated": self.decimated, "dropped": self.dropped, "lost": self.lost,
                "outliers": self.outliers, "loss_periods": self.loss_periods, "stale": self.stale,
                "rejected": dict(self.rejected)}


class RoverPipeline:
    """One rover: `feed` true poses, `release` the messages whose due time has come.

    `feed(t_s, x, y, yaw, z, frame, t_capture, recv_wall)`: `t_s` is the sample's time on the
    source clock (its receipt time with a real mocap), `frame`/`t_capture` the source's frame
    number and capture time (passed through in `full` mode), `recv_wall` the wall time it was
    received (kept only to measure the bridge's own latency).
    """

    __slots__ = ("name", "cfg", "rng", "metadata", "debug_fields", "state", "pending", "seq_out",
                 "stats", "last_t", "_stored_meta", "_schema", "_passthrough")

    def __init__(self, name: str, cfg: DisturbanceConfig, rng: np.random.Generator,
                 metadata: Metadata = "receive_only", debug_fields: bool = False):
        if metadata not in METADATA_MODES:
            raise ValueError(f"metadata must be one of {METADATA_MODES}, got {metadata!r}")
        self.name = name
        self.cfg = cfg
        self.rng = rng
        self.metadata = metadata
        self.debug_fields = debug_fields
        self.state = stream_init()
        self.pending: deque = deque()
        self.seq_out = 0
        self.stats = RoverStats()
        self.last_t: Optional[float] = None
        self._stored_meta = None
        self._schema = POSE_SCHEMA
        # No noise configured: publish the source pose bit for bit (the disturbance step's
        # angle wrap would otherwise perturb the last bits of yaw).
        self._passthrough = (not any(cfg.noise_var)
                             and (cfg.outlier_prob == 0 or not any(cfg.outlier_var)))

    def reset(self) -> None:
        """Forget the stream state (source clock restarted); counters are kept."""
        self.state = stream_init()
        self.pending.clear()
        self.last_t = None
        self._stored_meta = None

    def feed(self, t_s: float, x: float, y: float, yaw: float, z: float = 0.0,
             frame: Optional[int] = None, t_capture: Optional[float] = None,
             recv_wall: float = 0.0) -> None:
        """Run one finite, time-ordered sample through the disturbances (caller validates)."""
        st = self.stats
        st.accepted += 1
        self.last_t = t_s
        before = self.state
        new, out = stream_step(before, t_s, (x, y, yaw), self.cfg, self.rng)
        self.state = new
        meta = (frame, t_capture, z, (x, y, yaw))
        if not out:
            if new is before:
                st.decimated += 1
            elif new.in_loss:
                st.lost += 1
                if not before.in_loss:
                    self._stored_meta = meta
                    st.loss_periods += 1
            else:
                st.dropped += 1
            return
        for d in out:
            m = meta
            if d.stale:
                st.stale += 1
                if self._stored_meta is not None:
                    m = self._stored_meta
                self._stored_meta = None
            self.pending.append((d, m, recv_wall))

    def next_due(self) -> Optional[float]:
        return self.pending[0][0].due_t if self.pending else None

    def release(self, now_t: float) -> list[tuple[bytes, float]]:
        """Payloads due at or before `now_t` (source clock), with their receipt wall times."""
        out = []
        pend = self.pending
        while pend and pend[0][0].due_t <= now_t + 1e-9:
            d, meta, recv_wall = pend.popleft()
            out.append((self._message(d, meta), recv_wall))
        return out

    def flush(self) -> list[tuple[bytes, float]]:
        """Every held message regardless of due time (end of a replay)."""
        return self.release(math.inf)

    def _message(self, d, meta) -> bytes:
        frame, t_capture, z, src_pose = meta
        st = self.stats
        st.published += 1
        if d.outlier:
            st.outliers += 1
        if self.metadata == "full":
            seq = frame if frame is not None else self.seq_out
            tc = t_capture if t_capture is not None else d.src_t
        else:
            seq, tc = self.seq_out, None
        self.seq_out += 1
        x, y, yaw = src_pose if self._passthrough else d.pose
        return encode_pose(seq, d.stamp, tc, x, y, z, yaw, self.debug_fields and d)


def encode_pose(seq, t, t_capture, x, y, z, yaw, debug=None) -> bytes:
    """The `rover.pose/1` JSON payload, formatted directly (the bridge's hot path).

    Finite floats are written with `repr` (shortest round-trip form, valid JSON); anything
    non-finite falls back to `rover_common.zenoh_session.encode` (which writes null).
    """
    fin = math.isfinite
    if not (fin(t) and fin(x) and fin(y) and fin(z) and fin(yaw)
            and (t_capture is None or fin(t_capture))):
        from rover_common.zenoh_session import encode
        obj = {"schema": POSE_SCHEMA, "seq": seq, "t": t, "t_capture": t_capture, "x": x, "y": y,
               "z": z, "yaw": yaw, "valid": True}
        if debug:
            obj.update(outlier=debug.outlier, stale=debug.stale, t_source=debug.src_t)
        return encode(obj)
    tc = "null" if t_capture is None else repr(float(t_capture))
    s = (f'{{"schema":"{POSE_SCHEMA}","seq":{int(seq)},"t":{float(t)!r},"t_capture":{tc},'
         f'"x":{float(x)!r},"y":{float(y)!r},"z":{float(z)!r},"yaw":{float(yaw)!r},"valid":true')
    if debug:
        s += (f',"outlier":{"true" if debug.outlier else "false"},'
              f'"stale":{"true" if debug.stale else "false"},"t_source":{float(debug.src_t)!r}')
    return (s + "}").encode()
