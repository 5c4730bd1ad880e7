"""`rover-gcs bench fleet`: one GCS process driving N SITL rovers at 10 Hz control.

Starts N `rover-sitl` processes (speedup 1, each MAVLink over its own UDP port, zenoh listening
on its own port) and one `mocap-bridge` for all N rovers (outliers, 10 Hz); this process runs
N `VehicleLoop`s multiplexed in one thread (`run_loops`). Deadlines: every mocap frame's
override is sent within `--deadline-ms` (default 100 ms, one control period: the step is done
before the next frame) of the frame's arrival, and no rover goes longer than 1.5 control periods
(150 ms) without an override while driving. Frames over 20 ms are counted too (information). Reports
missed deadlines, latency percentiles and each rover's tracking error.
"""
from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rover_common.cli import POSITIVE, add_flag, finite_float, int_range


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rovers", type=int_range(1, 200), default=10, help="number of SITL rovers (default 10)")
    add_flag(p, "--duration-s", "--duration", dest="duration", type=POSITIVE, default=20.0, help="seconds of driving (default 20)")
    p.add_argument("--filter", default="ekf_aqr")
    p.add_argument("--controller", default="stanley")
    p.add_argument("--preset", default="outliers", help="bridge disturbance preset (default outliers)")
    p.add_argument("--deadline-ms", type=finite_float(0.1, 1e5), default=100.0,
                   help="frame-to-override deadline (ms; default one 10 Hz control period)")
    add_flag(p, "--sitl-rate-hz", "--sitl-rate", dest="sitl_rate", type=finite_float(50.0, 10000.0), default=100.0, help="SITL physics rate (Hz, default 100)")
    p.add_argument("--run-dir", metavar="DIR", help="keep the logs here (default: a temp dir)")
    p.add_argument("--ui", nargs="?", const=8765, type=int_range(1, 65535), metavar="PORT",
                   help="serve the live page of the whole fleet on http://127.0.0.1:PORT/ (8765 if omitted)")
    p.add_argument("--nice", type=int_range(0, 19), default=0, metavar="N",
                   help="change this GCS process's niceness by N (negative = higher priority, needs "
                        "privileges), as a real-time GCS host would; default 0")


def run(args) -> int:
    from gcs.paths import make_path
    from rover_common.jsonout import write_json
    from rover_common.zenoh_session import (
        ZenohEndpoints,
        free_tcp_port,
        free_udp_port,
        open_session,
    )

    from .mocap_input import FrameQueue
    from .loop import LiveConfig, VehicleLoop, run_loops, wait_for_init
    from .mavlink_client import MavlinkClient
    from rover_common.procs import Child, Children, command
    from .runlog import TLOG_NAME

    base = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    base.mkdir(parents=True, exist_ok=True)
    n = args.rovers
    path = "sine:amplitude=1,wavelength=8,length=32"
    x0, y0, yaw0 = make_path(path).start_pose()
    names = [f"rover{i}" for i in range(n)]
    zports = [free_tcp_port() for _ in range(n)]
    uports = [free_udp_port() for _ in range(n)]
    gport = free_tcp_port()
    cfg = LiveConfig(path=path, filter=args.filter, controller=args.controller, duration_s=args.duration,
                     progress_every_s=0.0)
    print(f"bench fleet: {n} SITL rovers, one GCS thread, control 10 Hz, {args.preset} mocap, "
          f"{args.duration:g} s", flush=True)
    loops: list[VehicleLoop] = []
    clients: list[MavlinkClient] = []
    t0 = time.monotonic()
    with Children() as kids:
        for i, nm in enumerate(names):
            kids.add(Child(nm, command(
                "rover-sitl", "--name", nm, "--instance", str(i), "--no-tcp", "--udp-out",
                f"127.0.0.1:{uports[i]}", "--zenoh-listen", f"tcp/127.0.0.1:{zports[i]}", "--wipe",
                "--params", str(base / f"{nm}.parm"), "--start", f"{x0},{y0},{yaw0}",
                "--rate", f"{args.sitl_rate:g}", "--truth-hz", "50"), base / f"{nm}.log"))
        for c in kids.items:
            if not c.wait_ready("rover-sitl ready", 60):
                print(f"bench fleet: {c.name} did not start:\n{c.tail()}")
                return 1
        zs = open_session(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{gport}",),
                                         connect=tuple(f"tcp/127.0.0.1:{p}" for p in zports)))
        bargs = ["--source", "sitl", "--preset", args.preset, "--rate", "10", "--seed", "1"]
        for nm in names:
            bargs += ["--name", nm]
        for p in zports:
            bargs += ["--zenoh-connect", f"tcp/127.0.0.1:{p}"]
        bargs += ["--zenoh-connect", f"tcp/127.0.0.1:{gport}"]
        bridge = kids.add(Child("bridge", command("mocap-bridge", *bargs), base / "bridge.log"))
        if not bridge.wait_ready("mocap-bridge ready", 60):
            print(f"bench fleet: mocap-bridge did not start:\n{bridge.tail()}")
            return 1
        if args.nice:   # only this GCS process: the children are already running
            import os

            try:
                os.nice(args.nice)
            except PermissionError:
                print(f"bench fleet: --nice {args.nice}: not permitted; running at normal priority")
        q = FrameQueue(maxsize=256 * max(1, n))
        stop = threading.Event()
        try:
            for i, nm in enumerate(names):
                d = base / nm
                d.mkdir(exist_ok=True)
                c = MavlinkClient(f"udpin:127.0.0.1:{uports[i]}", tlog=d / TLOG_NAME)
                clients.append(c)
                lp = VehicleLoop(nm, cfg, c, d, zs, echo=False, plots=False)
                lp.send_times: list[float] = []
                loops.append(lp)
                lp.setup_vehicle()
                lp.attach_zenoh(q, i)
            hub = srv = None
            if args.ui is not None:
                from gcs.ui.server import start_ui

                hub, srv = start_ui(loops, args.ui, echo=lambda s: print(s, flush=True))
            wait_for_init(loops, q, stop, 30.0, ui=hub)
            for lp in loops:
                lp.start_driving()
            # arming is sequential (blocking ACKs); frames queued meanwhile are not the loop's
            # latency: count from here, once the backlog is drained
            q_backlog = q.qsize()
            t_drive = time.monotonic()
            for lp in loops:
                lp.latency_s.clear()
                lp.latency_from_wall = t_drive
            # record every override's send time per rover
            for lp in loops:
                orig = lp._send_rc

                def rec(ch1, ch3, _lp=lp, _orig=orig):
                    _orig(ch1, ch3)
                    _lp.send_times.append(time.monotonic())
                lp._send_rc = rec
            deadline = time.monotonic() + args.duration + 30

            def watchdog():
                while time.monotonic() < deadline and any(lp.phase == "drive" for lp in loops):
                    time.sleep(0.2)
                stop.set()
            threading.Thread(target=watchdog, daemon=True).start()
            run_loops(loops, q, stop, ui=hub)
            t_done = time.monotonic()
            if srv is not None:
                srv.stop()
        finally:
            stop.set()
            stats = [lp.finish() for lp in loops]
            for c in clients:
                c.close()
                c.tlog.close()
            zs.close()
    lat = np.concatenate([np.array(lp.latency_s) for lp in loops]) * 1e3 if loops else np.zeros(0)
    gaps = []
    gap_at = []
    for lp in loops:
        st = np.array(lp.send_times)
        st = st[(st > t_drive + 1.0) & (st < t_done - 0.05)]
        if st.size > 1:
            gaps.append(np.diff(st).max())
            k = int(np.argmax(np.diff(st)))
            gap_at.append(round(float(st[k] - t_drive), 2))
    gaps_ms = np.array(gaps) * 1e3
    split = np.array([x for lp in loops for x in lp.latency_split]) * 1e3 if loops else np.zeros((0, 2))
    missed_latency = int((lat > args.deadline_ms).sum())
    over_20 = int((lat > 20.0).sum())
    missed_gap = int((gaps_ms > 150.0).sum())
    res = {"rovers": n, "duration_s": args.duration, "control_hz": 10.0, "frames": int(lat.size),
           "frame_to_override_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                    "max": float(lat.max())} if lat.size else None,
           "max_override_gap_ms": float(gaps_ms.max()) if gaps_ms.size else None,
           "missed_deadlines": missed_latency + missed_gap, "missed_latency": missed_latency,
           "deadline_ms": args.deadline_ms, "frames_over_20ms": over_20,
           "rovers_with_gap_over_150ms": missed_gap, "max_gap_at_s": gap_at,
           "exit_reasons": [s["exit_reason"] for s in stats],
           "rmse_lateral": [s.get("rmse_lateral") for s in stats],
           "hold_events": [s.get("hold_events") for s in stats],
           "wall_s": time.monotonic() - t0, "nice": args.nice,
           "queue_wait_ms": {"p50": float(np.percentile(split[:, 0], 50)), "p99": float(np.percentile(split[:, 0], 99)),
                             "max": float(split[:, 0].max())} if len(split) else None,
           "processing_ms": {"p50": float(np.percentile(split[:, 1], 50)), "p99": float(np.percentile(split[:, 1], 99)),
                             "max": float(split[:, 1].max())} if len(split) else None, "arming_backlog_frames": q_backlog, "run_dir": str(base)}
    fl = res["frame_to_override_ms"] or {}
    print(f"{n} rovers, {lat.size} control frames: frame-to-override p50 {fl.get('p50', float('nan')):.2f} ms, "
          f"p99 {fl.get('p99', float('nan')):.2f} ms, max {fl.get('max', float('nan')):.2f} ms; "
          f"longest gap between overrides {res['max_override_gap_ms'] or float('nan'):.0f} ms")
    print(f"missed deadlines: {res['missed_deadlines']} (frames > {args.deadline_ms:g} ms: {missed_latency}; "
          f"rovers with an override gap > 150 ms: {missed_gap}); frames > 20 ms: {over_20}")
    print("lateral RMSE per rover (m): " + ", ".join("n/a" if v is None else f"{v:.3f}" for v in res["rmse_lateral"]))
    write_json(args, res)
    ok = res["missed_deadlines"] == 0 and all(r == "duration reached" for r in res["exit_reasons"])
    return 0 if ok else 1
