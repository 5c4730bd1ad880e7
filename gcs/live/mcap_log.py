"""MCAP log of a live run (`run.mcap` beside the CSVs), for Foxglove and Rerun.

Written with the Foxglove SDK (`foxglove-sdk`): poses, the path and the estimate's frame use the
Foxglove well-known schemas in their protobuf encoding (`foxglove.PoseInFrame` for mocap,
estimate and truth, `foxglove.PosesInFrame` for the path, `foxglove.FrameTransform` from
`world` to `<rover>/estimate`), which both Foxglove and Rerun decode into 3D entities; the rest
is JSON with JSON-schema schemas: `rover.*` (filter state with covariance, commands, RC
overrides, events) and every MAVLink message as `mavlink` (its pymavlink fields), received ones
under `/<rover>/mavlink/<TYPE>`, the GCS's own under `/<rover>/mavlink_out/<TYPE>`. Log times
are wall-clock (ns since the epoch) so MAVLink and mocap share one timeline; a pose's
`timestamp` is its mocap stamp (the CSV's `t`).

The file is written when the run finishes (`VehicleLoop.finish`, on every exit the GCS handles:
end, safety stop, Ctrl-C, SIGTERM) from the logs the loop flushes as it goes (`run.csv`, every
frame; `mavlink.tlog`, every message both ways; `events.log`), so encoding it costs the control
loop nothing while driving and loses nothing those logs hold. A run that was killed outright
gets its MCAP from the same logs afterwards: `python -m gcs.live.mcap_log RUN_DIR`.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

MCAP_NAME = "run.mcap"
CHUNK_BYTES = 256 * 1024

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
        self.n_messages += 1

    def _pose_msg(self, topic: str, t: float, x: float, y: float, yaw: float, wall_ns: int) -> None:
        from foxglove.messages import PoseInFrame

        self._sdk_channel(topic, "PoseInFrameChannel").log(
            PoseInFrame(timestamp=_stamp(t), frame_id="world", pose=_pose(x, y, yaw)), log_time=wall_ns)
        self.n_messages += 1

    # --- what the loop records ------------------------------------------------------------
    def path_msg(self, xy, wall_ns: int) -> None:
        from foxglove.messages import PosesInFrame

        self._sdk_channel("/path", "PosesInFrameChannel").log(
            PosesInFrame(timestamp=_stamp(0.0), frame_id="world", poses=[_pose(x, y, 0.0) for x, y in xy]),
            log_time=wall_ns)
        self.n_messages += 1

    def frame(self, row: dict, wall_ns: int) -> None:
        """One mocap frame's row of the run log (keys absent where the CSV cell is empty)."""
        from foxglove.messages import FrameTransform

        r = self.rover
        t = row["t"]
        if row.get("mocap_valid"):
            self._pose_msg(f"/{r}/mocap", t, row["mocap_x"], row["mocap_y"], row["mocap_yaw"], wall_ns)
        if "est_x" in row:
            self._pose_msg(f"/{r}/estimate", t, row["est_x"], row["est_y"], row["est_yaw"], wall_ns)
            from foxglove.messages import Quaternion, Vector3

            yaw = row["est_yaw"]
            self._sdk_channel("/tf", "FrameTransformChannel").log(
                FrameTransform(timestamp=_stamp(t), parent_frame_id="world", child_frame_id=f"{r}/estimate",
                               translation=Vector3(x=float(row["est_x"]), y=float(row["est_y"]), z=0.0),
                               rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))),
                log_time=wall_ns)
            self.n_messages += 1
            self.write(f"/{r}/filter", "rover.FilterState",
                       {"t": t, "x_m": row["est_x"], "y_m": row["est_y"], "yaw_rad": row["est_yaw"],
                        "cov_diag": [row["var_x"], row["var_y"], row["var_yaw"]],
                        "inlier_prob": row.get("inlier_prob"), "q_norm": row.get("q_norm"),
                        "filter": self.filter}, wall_ns)
        if "truth_x" in row:
            self._pose_msg(f"/{r}/truth", row["truth_t"], row["truth_x"], row["truth_y"], row["truth_yaw"], wall_ns)
        if row.get("ctrl"):
            self.write(f"/{r}/command", "rover.Command",
                       {"t": t, "steer_pwm": row["steer_pwm"], "throttle_pwm": row["throttle_pwm"],
                        "delta_rad": row["delta_rad"], "v_mps": row["v_mps"], "rc1": int(row["rc1"]),
                        "rc3": int(row["rc3"]), "action": row["action"]}, wall_ns)

    def mavlink(self, m, outgoing: bool, wall_ns: int) -> None:
        """One tlog message; an RC_CHANNELS_OVERRIDE the GCS sent also goes to `rc_override`."""
        t = m.get_type()
        try:
            d = m.to_dict()
        except Exception:
            return
        self.write(f"/{self.rover}/{'mavlink_out' if outgoing else 'mavlink'}/{t}", "mavlink", d, wall_ns)
        if outgoing and t == "RC_CHANNELS_OVERRIDE":
            self.write(f"/{self.rover}/rc_override", "rover.RcOverride",
                       {"ch1": int(m.chan1_raw), "ch3": int(m.chan3_raw)}, wall_ns)

    def event(self, text: str, wall_ns: int) -> None:
        self.write(f"/{self.rover}/events", "rover.Event", {"text": text}, wall_ns)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._w.close()


_ROW_GROUPS = (("mocap_x", "mocap_y", "mocap_yaw"), ("est_x", "est_y", "est_yaw", "var_x", "var_y", "var_yaw"),
               ("truth_t", "truth_x", "truth_y", "truth_yaw"))


def write_run_mcap(run_dir: str | Path, rover: str, path=None, filter_name: str = "",
                   events_t0_mono: float | None = None, gcs_sysid: int = 255) -> Path:
    """`run_dir/run.mcap` from the run's `run.csv`, `events.log` and `mavlink.tlog`."""
    import re

    import numpy as np

    from .mavlink_client import read_tlog
    from .runlog import EVENTS_NAME, RUN_LOG_NAME, TLOG_NAME, read_run_log

    run_dir = Path(run_dir)
    # one offset for the whole file: taken afresh per call it jitters by microseconds, and rows
    # that close together would swap places in the file's log-time order
    # (tests/test_mcap_log.py::test_dry_run_mcap_matches_pose_log)
    mono_offset_s = time.time() - time.monotonic()
    mono_to_unix_ns = lambda t: int((t + mono_offset_s) * 1e9)   # noqa: E731
    log = McapLog(run_dir / MCAP_NAME, rover)
    log.filter = filter_name
    try:
        d = read_run_log(run_dir / RUN_LOG_NAME) if (run_dir / RUN_LOG_NAME).exists() else {"t": np.zeros(0)}
        n = len(d["t"])
        t_first = float(d["wall_s"][0]) if n else time.monotonic()
        if path is not None:
            log.path_msg(np.asarray(path.xy, float), mono_to_unix_ns(t_first))
        num = {k: v for k, v in d.items() if v.dtype != object}
        for i in range(n):
            row: dict = {"t": float(d["t"][i]), "action": str(d["action"][i]) if "action" in d else "",
                         "mocap_valid": num.get("mocap_valid", np.ones(n))[i] > 0,
                         "ctrl": num.get("ctrl", np.zeros(n))[i] > 0}
            for group in _ROW_GROUPS:
                vals = [float(num[k][i]) for k in group if k in num]
                if len(vals) == len(group) and all(math.isfinite(v) for v in vals):
                    row.update(zip(group, vals))
            for k in ("inlier_prob", "q_norm", "steer_pwm", "throttle_pwm", "delta_rad", "v_mps", "rc1", "rc3"):
                if k in num:
                    row[k] = float(num[k][i])
            log.frame(row, mono_to_unix_ns(float(d["wall_s"][i])))
        ev = run_dir / EVENTS_NAME
        if ev.exists():
            t0 = events_t0_mono if events_t0_mono is not None else t_first
            for line in ev.read_text(encoding="utf-8", errors="replace").splitlines():
                m = re.match(r"\[\s*([0-9.]+)\]\s?(.*)", line)
                if m:
                    log.event(m.group(2), mono_to_unix_ns(t0 + float(m.group(1))))
        tl = run_dir / TLOG_NAME
        if tl.exists() and tl.stat().st_size:
            for m in read_tlog(tl):
                log.mavlink(m, m.get_srcSystem() == gcs_sysid, int(getattr(m, "_timestamp", time.time()) * 1e9))
    finally:
        log.close()
    return log.path


class RunMcap:
    """`VehicleLoop.mcap`: writes the run's MCAP when the loop closes its logs."""

    def __init__(self, lp):
        self.lp = lp
        self.path: Path | None = None

    def close(self) -> None:
        lp = self.lp
        if self.path is not None:
            return
        try:
            self.path = write_run_mcap(lp.run_dir, lp.name, lp.path, lp.cfg.filter, lp.log.t0, lp.cfg.source_system)
        except Exception as e:   # shutting down: report, never lose the other logs over it
            lp.log(f"WARNING: MCAP log failed: {e}")


def attach_mcap(lp) -> RunMcap:
    """Have `lp` write `<run dir>/run.mcap` from its logs when it finishes."""
    lp.mcap = RunMcap(lp)
    return lp.mcap


def main(argv=None) -> int:
    """`python -m gcs.live.mcap_log RUN_DIR [--rover NAME]`: (re)build run.mcap from a run's logs."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m gcs.live.mcap_log")
    p.add_argument("run_dir")
    p.add_argument("--rover", help="rover name (default: the run summary's)")
    a = p.parse_args(argv)
    d = Path(a.run_dir)
    try:
        s = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        s = {}
    path = None
    if s.get("path"):
        from gcs.paths import make_path

        path = make_path(s["path"])
    out = write_run_mcap(d, a.rover or s.get("name", "rover"), path, s.get("filter", ""))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
