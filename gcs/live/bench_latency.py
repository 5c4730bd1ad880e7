"""`rover-gcs bench latency`: mocap-frame-to-override latency of the live loop on loopback.

A real `rover-sitl` (speedup 1, MAVLink over UDP) is driven by the real GCS loop
(`gcs.live.loop.VehicleLoop`, in this process). This process also plays the mocap: a separate
zenoh session (connected to the GCS's over TCP loopback) republishes the SITL's truth as
`rover.pose/1` frames at `--rate` Hz with the control rate set equal, so every frame triggers a
control step and an RC_CHANNELS_OVERRIDE. Latency = the override's send time minus the frame's
publish time (both `time.monotonic()` in this process): zenoh transport + decode + filter step +
controller + command map + MAVLink pack/send. Target: p99 < 5 ms.
"""
from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rover_common.cli import add_flag, finite_float, int_range


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int_range(1, 10**7), default=600, help="frames to time (default 600)")
    add_flag(p, "--rate-hz", "--rate", dest="rate", type=finite_float(0.1, 1000.0), default=20.0, help="mocap = control rate, Hz (default 20)")
    p.add_argument("--filter", default="ekf_b_adp")
    p.add_argument("--controller", default="stanley")
    p.add_argument("--warmup", type=int_range(0, 10**6), default=20, help="frames not counted at the start")
    p.add_argument("--run-dir", metavar="DIR", help="keep the run logs here (default: a temp dir)")
    p.add_argument("--ui-compare", choices=("off", "ws", "browser"), default="off",
                   help="also time the loop with the live page open (--ui) and a client connected: "
                        "'ws' a WebSocket client, 'browser' headless Chromium; runs without and with "
                        "the page alternately, --ui-pairs times, and reports both side by side")
    p.add_argument("--ui-pairs", type=int_range(1, 100), default=2, help="(without, with) page pairs for --ui-compare")


def run(args) -> int:
    from rover_common.jsonout import write_json

    if args.ui_compare == "off":
        res = _measure(args, None)
        if res is None:
            return 1
        _print(res)
        write_json(args, res)
        return 0
    base = args.run_dir
    sides: dict[str, list] = {"without page": [], "with page": []}
    for k in range(args.ui_pairs):
        for label, mode in (("without page", None), ("with page", args.ui_compare)):
            if base:
                args.run_dir = str(Path(base) / f"{k}-{'ui' if mode else 'noui'}")
            r = _measure(args, mode)
            if r is None:
                return 1
            print(f"  [{label}, pair {k + 1}] p50 {r['latency_ms']['p50']:.2f} ms, p99 {r['latency_ms']['p99']:.2f} ms"
                  + (f"  ({r['ui']})" if mode else ""), flush=True)
            sides[label].append(r)
    out: dict = {"ui_client": args.ui_compare, "pairs": args.ui_pairs, "frames_per_run": args.frames}
    for label, rs in sides.items():
        lat = np.concatenate([r["_lat"] for r in rs])
        out[label.replace(" ", "_")] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                        "max": float(lat.max()), "frames": int(lat.size)}
    a, b = out["without_page"], out["with_page"]
    out["p99_ratio_with_over_without"] = b["p99"] / a["p99"] if a["p99"] > 0 else None
    print(f"frame-to-override latency, {args.ui_pairs} alternating pairs of {args.frames} frames "
          f"(page client: {args.ui_compare}):")
    print(f"  without page: p50 {a['p50']:.2f} ms, p99 {a['p99']:.2f} ms, max {a['max']:.2f} ms ({a['frames']} frames)")
    print(f"  with page:    p50 {b['p50']:.2f} ms, p99 {b['p99']:.2f} ms, max {b['max']:.2f} ms ({b['frames']} frames)")
    print(f"  p99 ratio with/without: {out['p99_ratio_with_over_without']:.2f}")
    write_json(args, out)
    return 0


def _measure(args, ui_mode: str | None) -> dict | None:
    """One timed run; `ui_mode` None (no page), 'ws' or 'browser' (page open, a client on it)."""
    from rover_common.zenoh_session import (
        POSE_SCHEMA,
        TRUTH_SCHEMA,
        ZenohEndpoints,
        decode,
        encode,
        free_tcp_port,
        free_udp_port,
        open_session,
        pose_key,
        truth_key,
    )

    from .mocap_input import FrameQueue
    from .loop import LiveConfig, VehicleLoop, run_loops, wait_for_init
    from .mavlink_client import MavlinkClient
    from rover_common.procs import Child, Children, command
    from .runlog import TLOG_NAME

    tmp = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="bench_latency_"))
    tmp.mkdir(parents=True, exist_ok=True)
    name = "rover0"
    z_sitl, z_gcs, udp = free_tcp_port(), free_tcp_port(), free_udp_port()
    path = "sine:amplitude=1,wavelength=8,length=32"
    from gcs.paths import make_path

    x0, y0, yaw0 = make_path(path).start_pose()
    n_total = args.frames + args.warmup
    duration = n_total / args.rate + 1.0
    cfg = LiveConfig(path=path, filter=args.filter, controller=args.controller, control_rate_hz=args.rate,
                     override_hz=args.rate, duration_s=duration, progress_every_s=0.0)
    pub_t: dict[int, float] = {}
    print(f"bench latency: {args.frames} frames at {args.rate:g} Hz, filter {args.filter}, controller "
          f"{args.controller}; SITL over UDP, zenoh over TCP loopback", flush=True)
    with Children() as kids:
        sitl = kids.add(Child("sitl", command(
            "rover-sitl", "--name", name, "--no-tcp", "--udp-out", f"127.0.0.1:{udp}", "--zenoh-listen",
            f"tcp/127.0.0.1:{z_sitl}", "--wipe", "--params", str(tmp / "sitl.parm"),
            "--start", f"{x0},{y0},{yaw0}"), tmp / "sitl.log"))
        if not sitl.wait_ready("rover-sitl ready", 30):
            print(f"bench latency: rover-sitl did not start:\n{sitl.tail()}")
            return 1
        zs = open_session(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{z_gcs}",), connect=(f"tcp/127.0.0.1:{z_sitl}",)))
        zp = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{z_gcs}",)))
        latest = {}

        def on_truth(sample):
            try:
                latest["m"] = decode(bytes(sample.payload.to_bytes()), TRUTH_SCHEMA, ("t", "x", "y", "yaw"))
            except Exception:
                pass
        tsub = zp.declare_subscriber(truth_key(name), on_truth)
        pub = zp.declare_publisher(pose_key(name))
        client = MavlinkClient(f"udpin:127.0.0.1:{udp}", tlog=tmp / TLOG_NAME)
        lp = VehicleLoop(name, cfg, client, tmp, zs, echo=False, plots=False)
        stop = threading.Event()
        hub = srv = probe = None
        if ui_mode:
            import sys

            from gcs.ui.server import start_ui

            hub, srv = start_ui([lp], 0, echo=lambda s: None)
            probe = kids.add(Child("probe", [sys.executable, "-m", "gcs.ui.probe", srv.url, "--duration-s",
                                             f"{duration + 40:g}"] + (["--browser"] if ui_mode == "browser" else []),
                                   tmp / "probe.log"))
            if not probe.wait_ready("probe: connected", 60):
                print(f"bench latency: the page client did not connect:\n{probe.tail()}")
                return None

        def publisher():
            seq = 0
            period = 1.0 / args.rate
            nxt = time.monotonic()
            while not stop.is_set() and seq < n_total + 2 * args.rate:
                m = latest.get("m")
                if m is not None:
                    seq += 1
                    payload = encode({"schema": POSE_SCHEMA, "seq": seq, "t": m["t"], "t_capture": None,
                                      "x": m["x"], "y": m["y"], "z": 0.0, "yaw": m["yaw"], "valid": True})
                    pub_t[seq] = time.monotonic()
                    pub.put(payload)
                nxt += period
                time.sleep(max(0.0, nxt - time.monotonic()))
        try:
            lp.setup_vehicle()
            q = FrameQueue(maxsize=256)
            lp.attach_zenoh(q, 0)
            th = threading.Thread(target=publisher, daemon=True)
            th.start()
            wait_for_init([lp], q, stop, 15.0, ui=hub)
            lp.start_driving()
            t_end = time.monotonic() + duration + 10.0

            def watchdog():
                while time.monotonic() < t_end and lp.phase == "drive":
                    time.sleep(0.1)
                stop.set()
            threading.Thread(target=watchdog, daemon=True).start()
            run_loops([lp], q, stop, ui=hub)
        finally:
            stop.set()
            lp.finish()
            client.close()
            client.tlog.close()
            tsub.undeclare()
            zp.close()
            zs.close()
            ui_info = ""
            if srv is not None:
                sv = np.array(hub.service_s) * 1e3
                ui_info = (f"{ui_mode} client, {srv.n_sent} snapshots pushed; the page's work in the loop "
                           f"thread per pass: p50 {np.percentile(sv, 50):.3f} ms, p99 {np.percentile(sv, 99):.3f} ms, "
                           f"max {sv.max():.3f} ms over {sv.size} passes")
                srv.stop()
    seqs = sorted(s for s in lp.sent_at_seq if s in pub_t)[args.warmup:args.warmup + args.frames]
    lat = np.array([lp.sent_at_seq[s] - pub_t[s] for s in seqs]) * 1e3
    inloop = np.array(lp.latency_s[args.warmup:]) * 1e3
    if lat.size == 0:
        print("bench latency: no frame produced an override")
        return None
    res = {"frames": int(lat.size), "rate_hz": args.rate, "filter": args.filter, "controller": args.controller,
           "latency_ms": {"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                          "p99": float(np.percentile(lat, 99)), "max": float(lat.max()), "mean": float(lat.mean())},
           "in_loop_ms": {"p50": float(np.percentile(inloop, 50)), "p99": float(np.percentile(inloop, 99))},
           "target_p99_ms": 5.0, "meets_target": bool(np.percentile(lat, 99) < 5.0),
           "overrides_sent": lp.n_overrides, "run_dir": str(tmp), "ui": ui_info, "_lat": lat}
    return res


def _print(res: dict) -> None:
    lat = res.pop("_lat")
    L = res["latency_ms"]
    print(f"mocap publish -> RC override sent ({lat.size} frames): p50 {L['p50']:.2f} ms, p90 {L['p90']:.2f} ms, "
          f"p99 {L['p99']:.2f} ms, max {L['max']:.2f} ms  (target p99 < 5 ms: "
          f"{'met' if res['meets_target'] else 'NOT met'})")
    print(f"  of which in the loop (frame dequeued... sent): p50 {res['in_loop_ms']['p50']:.2f} ms, "
          f"p99 {res['in_loop_ms']['p99']:.2f} ms")
