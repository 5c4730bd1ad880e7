"""MCAP log of a live run (`run.mcap` beside the CSVs), readable by Foxglove and Rerun.

JSON messages with JSON-schema schemas: the Foxglove well-known schemas where one fits
(`foxglove.PoseInFrame` for mocap, estimate and truth, `foxglove.PosesInFrame` for the path,
`foxglove.FrameTransform` for the estimate's frame), small `rover.*` schemas for the rest
(filter state with covariance, commands, safety events), and every received MAVLink message as
`mavlink.<TYPE>` (its pymavlink fields). Topics are `/<rover>/...`. Log times are wall-clock
(ns since the epoch) so MAVLink and mocap share one timeline; the payload's `timestamp` is the
mocap stamp (the CSV's `t`).

The writer uses small zstd chunks: a chunk reaches the file when full and on `close`, which
`VehicleLoop.finish` calls on every exit path the GCS handles (end, safety stop, Ctrl-C,
SIGTERM), so those lose nothing; a SIGKILL loses at most the open chunk.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

MCAP_NAME = "run.mcap"
CHUNK_BYTES = 64 * 1024

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}

SCHEMAS = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a named frame",
        "type": "object", "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}},
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame", "description": "An array of timestamped poses in a named frame",
        "type": "object", "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                                         "poses": {"type": "array", "items": _POSE}}},
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "description": "A transform between two reference frames",
        "type": "object", "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                         "child_frame_id": {"type": "string"}, "translation": _VEC3,
                                         "rotation": _QUAT}},
    "rover.FilterState": {
        "title": "rover.FilterState", "type": "object",
        "properties": {"t": {"type": "number", "description": "mocap stamp (s)"},
                       "x_m": {"type": "number"}, "y_m": {"type": "number"}, "yaw_rad": {"type": "number"},
                       "cov_diag": {"type": "array", "items": {"type": "number"},
                                    "description": "var x (m^2), var y (m^2), var yaw (rad^2)"},
                       "inlier_prob": {"type": ["number", "null"]}, "q_norm": {"type": ["number", "null"]},
                       "filter": {"type": "string"}}},
    "rover.Command": {
        "title": "rover.Command", "type": "object",
        "properties": {"t": {"type": "number", "description": "mocap stamp (s)"},
                       "steer_pwm": {"type": "number"}, "throttle_pwm": {"type": "number"},
                       "delta_rad": {"type": "number"}, "v_mps": {"type": "number"},
                       "rc1": {"type": "integer"}, "rc3": {"type": "integer"},
                       "action": {"type": "string"}, "controller": {"type": "string"}}},
    "rover.RcOverride": {
        "title": "rover.RcOverride", "type": "object",
        "properties": {"ch1": {"type": "integer", "description": "RC1 (us, 0 = released)"},
                       "ch3": {"type": "integer", "description": "RC3 (us, 0 = released)"}}},
    "rover.Event": {
        "title": "rover.Event", "type": "object",
        "properties": {"text": {"type": "string"}}},
    "mavlink": {"title": "mavlink message (pymavlink fields)", "type": "object"},
}


def _stamp(t: float) -> dict:
    t = max(float(t), 0.0)
    sec = int(math.floor(t))
    return {"sec": sec, "nsec": min(int(round((t - sec) * 1e9)), 999_999_999)}


def _pose(x: float, y: float, yaw: float) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}}


def _clean(v):
    """JSON has no NaN: non-finite numbers become null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    return v


class McapLog:
    """One run's MCAP writer (loop thread only)."""

    def __init__(self, path: str | Path, rover: str):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.rover = rover
        self._fh = self.path.open("wb")
        self._w = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="rover-tracking gcs.live.mcap_log")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.n_messages = 0
        self.closed = False
        self.filter = ""

    def _channel(self, topic: str, schema: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._w.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
                self._schemas[schema] = sid
            ch = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, schema: str, msg: dict, wall_ns: int | None = None) -> None:
        if self.closed:
            return
        ch = self._channel(topic, schema)
        now = time.time_ns() if wall_ns is None else wall_ns
        seq = self._seq.get(ch, 0) + 1
        self._seq[ch] = seq
        self._w.add_message(ch, log_time=now, data=json.dumps(_clean(msg), allow_nan=False).encode(),
                            publish_time=now, sequence=seq)
        self.n_messages += 1

    # --- what the loop records ------------------------------------------------------------
    def path_msg(self, xy) -> None:
        poses = [_pose(x, y, 0.0) for x, y in xy]
        self.write("/path", "foxglove.PosesInFrame", {"timestamp": _stamp(0.0), "frame_id": "world", "poses": poses})

    def frame(self, row: dict) -> None:
        """One mocap frame's row of the run log (the same values the CSVs get)."""
        r = self.rover
        t = row["t"]
        if row.get("mocap_valid"):
            self.write(f"/{r}/mocap", "foxglove.PoseInFrame",
                       {"timestamp": _stamp(t), "frame_id": "world",
                        "pose": _pose(row["mocap_x"], row["mocap_y"], row["mocap_yaw"])})
        if "est_x" in row:
            self.write(f"/{r}/estimate", "foxglove.PoseInFrame",
                       {"timestamp": _stamp(t), "frame_id": "world",
                        "pose": _pose(row["est_x"], row["est_y"], row["est_yaw"])})
            p = _pose(row["est_x"], row["est_y"], row["est_yaw"])
            self.write("/tf", "foxglove.FrameTransform",
                       {"timestamp": _stamp(t), "parent_frame_id": "world", "child_frame_id": f"{r}/estimate",
                        "translation": p["position"], "rotation": p["orientation"]})
            self.write(f"/{r}/filter", "rover.FilterState",
                       {"t": t, "x_m": row["est_x"], "y_m": row["est_y"], "yaw_rad": row["est_yaw"],
                        "cov_diag": [row["var_x"], row["var_y"], row["var_yaw"]],
                        "inlier_prob": row.get("inlier_prob"), "q_norm": row.get("q_norm"),
                        "filter": self.filter})
        if "truth_x" in row:
            self.write(f"/{r}/truth", "foxglove.PoseInFrame",
                       {"timestamp": _stamp(row["truth_t"]), "frame_id": "world",
                        "pose": _pose(row["truth_x"], row["truth_y"], row["truth_yaw"])})
        if row.get("ctrl"):
            self.write(f"/{r}/command", "rover.Command",
                       {"t": t, "steer_pwm": row["steer_pwm"], "throttle_pwm": row["throttle_pwm"],
                        "delta_rad": row["delta_rad"], "v_mps": row["v_mps"], "rc1": int(row["rc1"]),
                        "rc3": int(row["rc3"]), "action": row["action"]})

    def override(self, ch1: int, ch3: int) -> None:
        """An RC_CHANNELS_OVERRIDE as sent (keep-alives and the neutral of a hold included)."""
        self.write(f"/{self.rover}/rc_override", "rover.RcOverride", {"ch1": int(ch1), "ch3": int(ch3)})

    def mavlink(self, m) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        try:
            d = m.to_dict()
        except Exception:
            return
        self.write(f"/{self.rover}/mavlink/{t}", "mavlink", d)

    def event(self, text: str) -> None:
        self.write(f"/{self.rover}/events", "rover.Event", {"text": text})

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._w.finish()
        self._fh.flush()
        self._fh.close()


def attach_mcap(lp) -> McapLog:
    """Record `lp`'s frames, commands, events and received MAVLink into `<run dir>/run.mcap`."""
    log = McapLog(lp.run_dir / MCAP_NAME, lp.name)
    log.path_msg(lp.path.xy)
    log.filter = lp.cfg.filter
    lp.mcap = log
    lp.log.sinks.append(log.event)
    c = lp.client
    if c is not None:
        prev = c.on_message

        def tap(m, _prev=prev):
            log.mavlink(m)
            if _prev is not None:
                _prev(m)
        c.on_message = tap
    return log
