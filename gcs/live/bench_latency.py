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
import dataclasses
import math
import queue
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rover_common.cli import add_flag, finite_float


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=600, help="frames to time (default 600)")
    add_flag(p, "--rate-hz", "--rate", dest="rate", type=finite_float(0.1, 1000.0), default=20.0, help="mocap = control rate, Hz (default 20)")
    p.add_argument("--filter", default="ekf_b_adp")
    p.add_argument("--controller", default="stanley")
    p.add_argument("--warmup", type=int, default=20, help="frames not counted at the start")
    p.add_argument("--run-dir", metavar="DIR", help="keep the run logs here (default: a temp dir)")


def run(args) -> int:
    from rover_common.jsonout import write_json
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

    from .loop import LiveConfig, VehicleLoop, run_loops, wait_for_init
    from .mavlink_client import MavlinkClient
    from .procs import Child, Children, command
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
            q: queue.SimpleQueue = queue.SimpleQueue()
            lp.attach_zenoh(q, 0)
            th = threading.Thread(target=publisher, daemon=True)
            th.start()
            wait_for_init([lp], q, stop, 15.0)
            lp.start_driving()
            t_end = time.monotonic() + duration + 10.0

            def watchdog():
                while time.monotonic() < t_end and lp.phase == "drive":
                    time.sleep(0.1)
                stop.set()
            threading.Thread(target=watchdog, daemon=True).start()
            run_loops([lp], q, stop)
        finally:
            stop.set()
            lp.finish()
            client.close()
            client.tlog.close()
            tsub.undeclare()
            zp.close()
            zs.close()
    seqs = sorted(s for s in lp.sent_at_seq if s in pub_t)[args.warmup:args.warmup + args.frames]
    lat = np.array([lp.sent_at_seq[s] - pub_t[s] for s in seqs]) * 1e3
    inloop = np.array(lp.latency_s[args.warmup:]) * 1e3
    if lat.size == 0:
        print("bench latency: no frame produced an override")
        return 1
    res = {"frames": int(lat.size), "rate_hz": args.rate, "filter": args.filter, "controller": args.controller,
           "latency_ms": {"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                          "p99": float(np.percentile(lat, 99)), "max": float(lat.max()), "mean": float(lat.mean())},
           "in_loop_ms": {"p50": float(np.percentile(inloop, 50)), "p99": float(np.percentile(inloop, 99))},
           "target_p99_ms": 5.0, "meets_target": bool(np.percentile(lat, 99) < 5.0),
           "overrides_sent": lp.n_overrides, "run_dir": str(tmp)}
    L = res["latency_ms"]
    print(f"mocap publish -> RC override sent ({lat.size} frames): p50 {L['p50']:.2f} ms, p90 {L['p90']:.2f} ms, "
          f"p99 {L['p99']:.2f} ms, max {L['max']:.2f} ms  (target p99 < 5 ms: "
          f"{'met' if res['meets_target'] else 'NOT met'})")
    print(f"  of which in the loop (frame dequeued... sent): p50 {res['in_loop_ms']['p50']:.2f} ms, "
          f"p99 {res['in_loop_ms']['p99']:.2f} ms")
    write_json(args, res)
    return 0
