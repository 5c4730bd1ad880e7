"""`rover-gcs bench mocap`: mocap-bridge throughput and added latency.

1. pipeline: poses/s through the bridge's processing (truth JSON parse, disturbances, hold
   queue, message encode) in this process, one rover, for each preset; no network.
2. live, one rover: a real `mocap-bridge` process, truth published as fast as Zenoh takes it,
   poses/s received by a subscriber (end to end over loopback).
3. fleet: 20 rovers at 120 Hz (2400 poses/s) into one bridge process in clean mode: added
   latency receive->publish inside the process (the bridge's own measurement) and truth
   publish -> pose receive through Zenoh (end to end), p50/p99.
Targets: >= 2000 poses/s, p99 < 2 ms.
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from rover_common.cli import POSITIVE, add_flag, finite_float, int_range

TARGET_POSES_S = 2000.0
TARGET_P99_MS = 2.0


def add_arguments(parser) -> None:
    parser.add_argument("--poses", type=int_range(1, 10**8), default=30000, help="poses per pipeline run")
    parser.add_argument("--live-poses", type=int_range(1, 10**8), default=20000, help="poses in the live burst")
    parser.add_argument("--rovers", type=int_range(1, 1000), default=20)
    add_flag(parser, "--rate-hz", "--rate", dest="rate", type=finite_float(0.1, 10000.0), default=120.0, help="Hz per rover in the fleet run")
    add_flag(parser, "--duration-s", "--duration", dest="duration", type=POSITIVE, default=5.0, help="fleet run length (s)")
    parser.add_argument("--quick", action="store_true", help="short runs (smoke test)")


def bench_pipeline(n: int, preset: str) -> dict:
    from mocap_bridge.bridge import TRUTH, Bridge
    from mocap_bridge.disturbances import load_disturbance
    from mocap_bridge.harness import truth_payload

    out = []
    br = Bridge(["r1"], load_disturbance(preset), source="sitl", seed=1,
                publish=lambda name, data: out.append(len(data)), stats_interval_s=0)
    payloads = [truth_payload(i, i / 120.0, math.cos(i / 500), math.sin(i / 500), 0.1) for i in range(n)]
    t0 = time.perf_counter()
    now = time.monotonic()
    for p in payloads:
        br.handle((TRUTH, "r1", p, now))
    br.flush_all()
    el = time.perf_counter() - t0
    return {"preset": preset, "poses": n, "published": len(out), "elapsed_s": el,
            "poses_per_s": n / el, "us_per_pose": el / n * 1e6}


def _session_pubs(endpoint, names):
    import zenoh

    from mocap_bridge.harness import Collector, client_session, wait_matched
    from rover_common.zenoh_session import truth_key

    s = client_session(endpoint)
    col = Collector(s, names)
    pubs = {n: s.declare_publisher(truth_key(n), congestion_control=zenoh.CongestionControl.BLOCK,
                                   express=True) for n in names}
    for p in pubs.values():
        wait_matched(p)
    time.sleep(0.3)
    return s, col, pubs


def bench_live_burst(n: int) -> dict:
    from mocap_bridge.harness import BridgeProcess, truth_payload

    payloads = [truth_payload(i, i / 120.0, 1.0, 2.0, 0.3) for i in range(n)]
    with BridgeProcess(["--source", "sitl", "--name", "r1", "--stats-interval", "0"]) as b:
        s, col, pubs = _session_pubs(b.endpoint, ["r1"])
        pub = pubs["r1"]
        t0 = time.monotonic()
        for p in payloads:
            pub.put(p)
        t_sent = time.monotonic() - t0
        col.wait_for(lambda: col.count() >= n, 60)
        arr = [w for w, _ in col.msgs["r1"]]
        el = (arr[-1] - t0) if arr else math.nan
        col.close()
        s.close()
    return {"poses": n, "received": len(arr), "send_s": t_sent, "elapsed_s": el,
            "poses_per_s": len(arr) / el if el > 0 else math.nan}


def bench_fleet(rovers: int, rate_hz: float, duration_s: float, dispatch: str = "inline") -> dict:
    from mocap_bridge.harness import BridgeProcess, truth_payload

    names = [f"rover{i + 1}" for i in range(rovers)]
    n_ticks = int(duration_s * rate_hz)
    with tempfile.TemporaryDirectory() as td:
        sj = str(Path(td) / "stats.json")
        args = ["--source", "sitl", "--stats-interval", "0", "--dispatch", dispatch]
        for nm in names:
            args += ["--name", nm]
        with BridgeProcess(args, stats_json=sj) as b:
            s, col, pubs = _session_pubs(b.endpoint, names)
            sent = {}
            w0 = time.monotonic()
            late = 0
            for k in range(n_ticks):
                due = w0 + k / rate_hz
                d = due - time.monotonic()
                if d > 0:
                    time.sleep(d)
                elif d < -1.0 / rate_hz:
                    late += 1
                t = k / rate_hz
                for nm in names:
                    p = truth_payload(k, t, 0.01 * k, 1.0, 0.2)
                    sent[(nm, k)] = time.monotonic()
                    pubs[nm].put(p)
            wall = time.monotonic() - w0
            col.wait_for(lambda: col.count() >= n_ticks * rovers, 30)
            e2e = []
            for nm in names:
                for w, m in col.msgs[nm]:
                    k = int(round(m["t"] * rate_hz))
                    e2e.append(w - sent[(nm, k)])
            col.close()
            s.close()
        st = b.stats()
    e2e = np.array(e2e)
    inproc = st.get("added_latency", {})
    return {"dispatch": dispatch, "rovers": rovers, "rate_hz": rate_hz, "duration_s": duration_s,
            "offered_poses_per_s": rovers * n_ticks / wall, "ticks_late": late,
            "sent": rovers * n_ticks, "received": int(e2e.size),
            "published_by_bridge": st.get("totals", {}).get("published"),
            "in_process_p50_ms": inproc.get("p50_ms"), "in_process_p99_ms": inproc.get("p99_ms"),
            "in_process_max_ms": inproc.get("max_ms"),
            "end_to_end_p50_ms": float(np.percentile(e2e, 50) * 1e3) if e2e.size else None,
            "end_to_end_p99_ms": float(np.percentile(e2e, 99) * 1e3) if e2e.size else None,
            "end_to_end_max_ms": float(e2e.max() * 1e3) if e2e.size else None}


def run(args) -> int:
    from rover_common.jsonout import write_json

    t0 = time.monotonic()
    n = 3000 if args.quick else args.poses
    live_n = 3000 if args.quick else args.live_poses
    dur = 1.0 if args.quick else args.duration
    res: dict = {"targets": {"poses_per_s": TARGET_POSES_S, "p99_ms": TARGET_P99_MS}}
    print("mocap pipeline (in process, one rover, no network):")
    res["pipeline"] = {}
    for preset in ("clean", "gaussian", "outliers", "packet_loss"):
        r = bench_pipeline(n, preset)
        res["pipeline"][preset] = r
        print(f"  {preset:<12} {r['poses_per_s']:9.0f} poses/s  ({r['us_per_pose']:.1f} us/pose)",
              flush=True)
    print("live, one rover, burst through a mocap-bridge process (zenoh loopback):", flush=True)
    r = bench_live_burst(live_n)
    res["live_one_rover"] = r
    print(f"  {r['received']}/{r['poses']} poses in {r['elapsed_s']:.2f} s: "
          f"{r['poses_per_s']:.0f} poses/s end to end", flush=True)
    for dispatch in ("inline", "queue"):
        print(f"fleet: {args.rovers} rovers at {args.rate:g} Hz for {dur:g} s, clean, "
              f"--dispatch {dispatch}:", flush=True)
        r = bench_fleet(args.rovers, args.rate, dur, dispatch)
        res["fleet" if dispatch == "inline" else "fleet_queue_dispatch"] = r
        print(f"  offered {r['offered_poses_per_s']:.0f} poses/s, received {r['received']}/{r['sent']}",
              flush=True)
        print(f"  added latency in process (receive->publish): p50 {r['in_process_p50_ms']:.3f} ms, "
              f"p99 {r['in_process_p99_ms']:.3f} ms, max {r['in_process_max_ms']:.3f} ms")
        print(f"  end to end (truth put -> pose received):   p50 {r['end_to_end_p50_ms']:.3f} ms, "
              f"p99 {r['end_to_end_p99_ms']:.3f} ms, max {r['end_to_end_max_ms']:.3f} ms", flush=True)
    r = res["fleet"]
    ok_rate = res["pipeline"]["clean"]["poses_per_s"] >= TARGET_POSES_S and \
        r["received"] == r["sent"]
    ok_lat = (r["in_process_p99_ms"] or math.inf) < TARGET_P99_MS
    res["meets_targets"] = {"poses_per_s": ok_rate, "in_process_p99": ok_lat,
                            "end_to_end_p99": (r["end_to_end_p99_ms"] or math.inf) < TARGET_P99_MS}
    res["elapsed_s"] = time.monotonic() - t0
    print(f"targets (>= {TARGET_POSES_S:.0f} poses/s, p99 < {TARGET_P99_MS} ms): "
          + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in res["meets_targets"].items()))
    write_json(args, res)
    return 0
