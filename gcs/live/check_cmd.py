"""`rover-gcs check`: what the vehicle and the mocap look like, without moving anything.

    rover-gcs check --master udpin:0.0.0.0:14550 [--zenoh-connect tcp/127.0.0.1:7447 --name rover1]

Reports the firmware (AUTOPILOT_VERSION, else the banner STATUSTEXT, else inferred from the
parameters), the heartbeat (type, mode, armed), the parameters the live loop relies on with
their checks, the telemetry stream rates, and the mocap pose rate/validity. Sends only
HEARTBEAT, PARAM_REQUEST_READ and REQUEST_MESSAGE: no mode change, no arming, no override.
Exit 0 when `rover-gcs run` would accept the vehicle, 1 otherwise.
"""
from __future__ import annotations

import argparse
import collections
import math
import re
import sys
import threading
import time

from rover_common.cli import SPEEDUP, add_flag, finite_float, int_range
from rover_common.zenoh_session import (MAX_PAYLOAD_BYTES, POSE_SCHEMA, PayloadError, add_zenoh_args, decode,
                                        endpoints_from_args, open_session, pose_key)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--master", required=True, metavar="CONN",
                   help="MAVLink connection (MAVProxy's name): tcp:HOST:PORT, udpin:0.0.0.0:14550, ...")
    add_zenoh_args(p)
    p.add_argument("--name", default="rover1", help="rover name for the mocap key")
    add_flag(p, "--listen-s", "--listen", dest="listen", type=finite_float(0.1, 600.0), default=5.0,
             metavar="S", help="seconds (wall) to measure stream and mocap rates")
    p.add_argument("--speedup", type=SPEEDUP, default=1.0, metavar="K",
                   help="vehicle clock speedup (SITL), to report rates in vehicle time too")
    p.add_argument("--source-system", type=int_range(1, 255), default=255, help="MAVLink sysid of this GCS")
    p.add_argument("--baud", type=int_range(1, 10_000_000), default=57600, help="serial baud rate")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink2 signing key file (64 hex digits or a MAVProxy passphrase, mode "
                        "600): sign every message, drop unsigned input")
    p.add_argument("--setup-signing", action="store_true",
                   help="first send the --signing-key to the vehicle (SETUP_SIGNING) and confirm "
                        "it signs its heartbeats")
    add_flag(p, "--timeout-s", "--timeout", dest="timeout", type=finite_float(0.1, 600.0), default=10.0,
             metavar="S", help="heartbeat timeout (s)")


def run(args) -> int:
    from rover_common.jsonout import write_json

    from .mavlink_client import MavlinkClient, MavlinkError, firmware_version, mavlink
    from .params import OPTIONAL_PARAMS, REQUIRED_PARAMS, check_params

    from .mavlink_client import signing_key_from
    try:
        key = signing_key_from(getattr(args, "signing_key", None), None)
    except ValueError as e:
        print(f"rover-gcs check: error: {e}", file=sys.stderr)
        return 2
    if getattr(args, "setup_signing", False) and key is None:
        print("rover-gcs check: error: --setup-signing needs --signing-key FILE", file=sys.stderr)
        return 2
    out: dict = {"vehicle_conn": args.master, "ok": False}
    zs = None
    frames: collections.deque = collections.deque(maxlen=100_000)   # bounded under a flood
    lock = threading.Lock()
    sub = None
    if args.zenoh_connect or args.zenoh_listen:
        zs = open_session(endpoints_from_args(args))

        def on_pose(sample):
            now = time.monotonic()
            try:
                if len(sample.payload) > MAX_PAYLOAD_BYTES:
                    raise PayloadError("too large", "too_large")
                m = decode(bytes(sample.payload.to_bytes()), POSE_SCHEMA, ("t",))
                ok = bool(m.get("valid", True)) and all(isinstance(m.get(k), (int, float)) and
                                                       math.isfinite(m.get(k)) for k in ("x", "y", "yaw"))
                with lock:
                    frames.append((now, float(m["t"]), ok))
            except PayloadError:
                with lock:
                    frames.append((now, math.nan, False))
        sub = zs.declare_subscriber(pose_key(args.name), on_pose)
    try:
        c = MavlinkClient(args.master, tlog=None, source_system=args.source_system, baud=args.baud,
                          signing_key=None if getattr(args, "setup_signing", False) else key)
    except MavlinkError as e:
        print(f"rover-gcs check: error: {e}", file=sys.stderr)
        # the zenoh session's threads would keep the process alive: close it on every exit path
        if sub is not None:
            sub.undeclare()
        if zs is not None:
            zs.close()
        return 1
    try:
        st = c.wait_heartbeat(args.timeout)
        if getattr(args, "setup_signing", False):
            c.setup_signing(key)
            if not c.wait_signed_heartbeat(min(args.timeout, 5.0)):
                raise MavlinkError("the vehicle did not take the signing key (no signed HEARTBEAT "
                                   "after SETUP_SIGNING; does it already have another key?)")
        if key is not None:
            out["signing"] = {"enabled": True, "setup_sent": bool(getattr(args, "setup_signing",
                                                                          False))}
        out["heartbeat"] = {"sysid": st.target_system, "compid": st.target_component, "type": st.vehicle_type,
                            "autopilot": st.autopilot, "mode": st.mode_name, "armed": st.armed,
                            "system_status": st.system_status}
        av = c.request_autopilot_version(2.0)
        vals = c.read_params(REQUIRED_PARAMS + OPTIONAL_PARAMS + ("ARMING_CHECK", "MODE_CH", "FRAME_CLASS"), 5.0)
        rep = check_params(vals, args.source_system)
        c.command_long(mavlink.MAV_CMD_DO_SEND_BANNER, [], 1.0, 1)   # "ArduRover V4.7.0-dev (...)"
        c.poll()
        texts = [t for _, _, t in st.statustexts]
        banner = ([t for t in texts if re.match(r"(Ardu\w+|APM:\w+) V?\d", t)]
                  or [t for t in texts if "rover" in t.lower() or "ardu" in t.lower()])
        out["firmware"] = {"version": firmware_version(av), "banner": banner[-1] if banner else None,
                           "major_inferred": rep.firmware_major,
                           "note": ("Rover 3.x: overrides never time out; failsafe 2 s + FS_TIMEOUT"
                                    if rep.firmware_major == 3 else "Rover 4.x: RC_OVERRIDE_TIME, 0.5 s + FS_TIMEOUT")}
        out["params"] = vals
        out["param_check"] = {"ok": rep.ok, "errors": list(rep.errors), "warnings": list(rep.warnings)}
        # rates: count from now for --listen seconds
        c.state.msg_counts.clear()
        c.state.msg_first_wall.clear()
        c.state.msg_last_wall.clear()
        with lock:
            frames.clear()
        t_end = time.monotonic() + args.listen
        next_hb = 0.0
        while time.monotonic() < t_end:
            if time.monotonic() >= next_hb:
                c.send_heartbeat()
                next_hb = time.monotonic() + 1.0
            c.poll()
            time.sleep(0.005)
        span = args.listen
        out["streams_hz_wall"] = {k: round(v / span, 2) for k, v in sorted(c.state.msg_counts.items())}
        out["streams_hz_vehicle"] = {k: round(v / span / args.speedup, 2)
                                     for k, v in sorted(c.state.msg_counts.items())}
        if zs is not None:
            with lock:
                fr = list(frames)
            n = len(fr)
            stamps = [f[1] for f in fr if math.isfinite(f[1])]
            out["mocap"] = {"key": pose_key(args.name), "frames": n, "rate_hz_wall": round(n / span, 2),
                            "valid_share": (sum(f[2] for f in fr) / n) if n else 0.0,
                            "stamp_rate_hz": (round((len(stamps) - 1) / (stamps[-1] - stamps[0]), 2)
                                              if len(stamps) > 1 and stamps[-1] > stamps[0] else None)}
        out["ok"] = rep.ok and (zs is None or out["mocap"]["frames"] > 0)
    except MavlinkError as e:
        out["error"] = str(e)
        print(f"rover-gcs check: error: {e}", file=sys.stderr)
    finally:
        c.close()
        if sub is not None:
            sub.undeclare()
        if zs is not None:
            zs.close()
    print(_text(out), flush=True)
    write_json(args, out)
    return 0 if out["ok"] else 1


def _text(o: dict) -> str:
    L = [f"vehicle {o['vehicle_conn']}"]
    hb = o.get("heartbeat")
    if hb:
        L.append(f"  heartbeat: sysid {hb['sysid']}/{hb['compid']} type {hb['type']} autopilot {hb['autopilot']} "
                 f"mode {hb['mode']} {'ARMED' if hb['armed'] else 'disarmed'} status {hb['system_status']}")
    fw = o.get("firmware")
    if fw:
        L.append(f"  firmware: {fw['version'] or 'AUTOPILOT_VERSION not answered'}"
                 f"{' / ' + fw['banner'] if fw['banner'] else ''}; behaves as Rover {fw['major_inferred']}.x "
                 f"({fw['note']})")
    if "params" in o:
        L.append("  parameters: " + ", ".join(f"{k}={v:g}" for k, v in sorted(o["params"].items())))
        pc = o["param_check"]
        for e in pc["errors"]:
            L.append(f"  ERROR: {e}")
        for w in pc["warnings"]:
            L.append(f"  warning: {w}")
    if "streams_hz_wall" in o:
        L.append("  streams (Hz wall): " + ", ".join(f"{k} {v:g}" for k, v in o["streams_hz_wall"].items()))
    if "mocap" in o:
        m = o["mocap"]
        L.append(f"  mocap {m['key']}: {m['frames']} frames, {m['rate_hz_wall']:g} Hz wall, stamps "
                 f"{m['stamp_rate_hz']} Hz, {100 * m['valid_share']:.0f} % valid")
    if "error" in o:
        L.append(f"  ERROR: {o['error']}")
    L.append(f"  => {'OK: rover-gcs run would accept this vehicle' if o['ok'] else 'NOT READY'}")
    return "\n".join(L)
