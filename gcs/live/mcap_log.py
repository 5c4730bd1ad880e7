"""MCAP log of a live run (`run.mcap` beside the CSVs), for Foxglove and Rerun.

Written with the Foxglove SDK (`foxglove-sdk`): poses, the path and the estimate's frame use the
Foxglove well-known schemas in their protobuf encoding (`foxglove.PoseInFrame` for mocap,
estimate and truth, `foxglove.PosesInFrame` for the path, `foxglove.FrameTransform` from
`world` to `<rover>/estimate`), which both Foxglove and Rerun decode into 3D entities; the rest
is JSON with JSON-schema schemas: `rover.*` (filter state with covariance, commands, RC
overrides, events) and every received MAVLink message as `mavlink` (its pymavlink fields).
Topics are `/<rover>/...`. Log times are wall-clock (ns since the epoch) so MAVLink and mocap
share one timeline; a pose's `timestamp` is its mocap stamp (the CSV's `t`).

Each log has its own SDK context (several rovers in one process write separate files). The
writer is flushed (the open chunk finished and written) at least every `FLUSH_EVERY_S` of wall
time and closed by `VehicleLoop.finish` on every exit the GCS handles (end, safety stop, Ctrl-C,
SIGTERM), so those lose nothing and a SIGKILL loses at most the last second.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

MCAP_NAME = "run.mcap"
CHUNK_BYTES = 64 * 1024
FLUSH_EVERY_S = 1.0

SCHEMAS = {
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


def _stamp(t: float):
    from foxglove.messages import Timestamp

    t = max(float(t), 0.0)
    sec = int(math.floor(t))
    return Timestamp(sec, min(int(round((t - sec) * 1e9)), 999_999_999))


def _pose(x: float, y: float, yaw: float):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=float(x), y=float(y), z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)))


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
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self.path = Path(path)
        self.rover = rover
        self._ctx = foxglove.Context()
        self._w = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._ctx,
                                     writer_options=MCAPWriteOptions(chunk_size=CHUNK_BYTES, compression_threads=0))
        self._channels: dict[str, object] = {}
        self._last_flush = time.monotonic()
        self.n_messages = 0
        self.closed = False
        self.filter = ""

    def _sdk_channel(self, topic: str, cls_name: str):
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove.channels as fc

            ch = getattr(fc, cls_name)(topic, context=self._ctx)
            self._channels[topic] = ch
        return ch

    def _json_channel(self, topic: str, schema: str):
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            ch = foxglove.Channel(topic, schema=foxglove.Schema(name=schema, encoding="jsonschema",
                                                                data=json.dumps(SCHEMAS[schema]).encode()),
                                  message_encoding="json", context=self._ctx)
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, schema: str, msg: dict, wall_ns: int | None = None) -> None:
        """A JSON message (non-finite numbers become null) on `topic` with a `rover.*` schema."""
        if self.closed:
            return
        self._json_channel(topic, schema).log(json.dumps(_clean(msg), allow_nan=False).encode(),
                                              log_time=time.time_ns() if wall_ns is None else wall_ns)
        self._count()

    def _pose_msg(self, topic: str, t: float, x: float, y: float, yaw: float) -> None:
        from foxglove.messages import PoseInFrame

        if self.closed:
            return
        self._sdk_channel(topic, "PoseInFrameChannel").log(
            PoseInFrame(timestamp=_stamp(t), frame_id="world", pose=_pose(x, y, yaw)), log_time=time.time_ns())
        self._count()

    def _count(self) -> None:
        self.n_messages += 1
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self._last_flush = now
            self._w.flush()

    # --- what the loop records ------------------------------------------------------------
    def path_msg(self, xy) -> None:
        from foxglove.messages import PosesInFrame

        self._sdk_channel("/path", "PosesInFrameChannel").log(
            PosesInFrame(timestamp=_stamp(0.0), frame_id="world", poses=[_pose(x, y, 0.0) for x, y in xy]),
            log_time=time.time_ns())
        self._count()

    def frame(self, row: dict) -> None:
        """One mocap frame's row of the run log (the same values the CSVs get)."""
        from foxglove.messages import FrameTransform

        r = self.rover
        t = row["t"]
        if self.closed:
            return
        if row.get("mocap_valid"):
            self._pose_msg(f"/{r}/mocap", t, row["mocap_x"], row["mocap_y"], row["mocap_yaw"])
        if "est_x" in row:
            self._pose_msg(f"/{r}/estimate", t, row["est_x"], row["est_y"], row["est_yaw"])
            from foxglove.messages import Quaternion, Vector3

            yaw = row["est_yaw"]
            self._sdk_channel("/tf", "FrameTransformChannel").log(
                FrameTransform(timestamp=_stamp(t), parent_frame_id="world", child_frame_id=f"{r}/estimate",
                               translation=Vector3(x=float(row["est_x"]), y=float(row["est_y"]), z=0.0),
                               rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))),
                log_time=time.time_ns())
            self._count()
            self.write(f"/{r}/filter", "rover.FilterState",
                       {"t": t, "x_m": row["est_x"], "y_m": row["est_y"], "yaw_rad": row["est_yaw"],
                        "cov_diag": [row["var_x"], row["var_y"], row["var_yaw"]],
                        "inlier_prob": row.get("inlier_prob"), "q_norm": row.get("q_norm"),
                        "filter": self.filter})
        if "truth_x" in row:
            self._pose_msg(f"/{r}/truth", row["truth_t"], row["truth_x"], row["truth_y"], row["truth_yaw"])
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
        self._w.close()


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
