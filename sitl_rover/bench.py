"""SITL speed benchmark: simulated seconds per wall second with default telemetry, one core.

Runs the real SITL loop unpaced (as fast as it goes) for `--duration` simulated seconds with
the default streams (Rover SRn_ defaults, 1 Hz groups + 1 Hz HEARTBEAT) sent over a real UDP
socket on loopback and ground truth published on a real Zenoh session at 120 Hz, the process
pinned to one CPU. Side by side, in the same run: the physics step alone, and the loop without
Zenoh. Target: >= 50x real time.

    rover-gcs bench sitl [--duration S] [--rate HZ] [--truth-hz HZ] [--no-zenoh]
    rover-sitl --bench [--duration S]
"""
from __future__ import annotations

import dataclasses
import math
import os
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from rover_common.cli import POSITIVE, add_flag, finite_float, int_range

TARGET_X = 50.0


def add_arguments(parser) -> None:
    add_flag(parser, "--duration-s", "--duration", dest="duration", type=POSITIVE, default=60.0, metavar="S",
                        help="simulated seconds per measurement (default 60)")
    add_flag(parser, "--rate-hz", "--rate", dest="rate", type=finite_float(50.0, 10000.0), default=240.0, metavar="HZ", help="physics rate")
    parser.add_argument("--truth-hz", type=finite_float(1.0, 1e4), default=120.0, metavar="HZ")
    parser.add_argument("--vehicle", default="dcsc_rover", metavar="PROFILE")
    parser.add_argument("--effects", default=None, metavar="FILE")
    parser.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh measurement")
    parser.add_argument("--paced-speedup", type=finite_float(0.0, 1000.0), default=20.0, metavar="K",
                        help="also run paced at this speedup and report the achieved real-time "
                             "factor (0 to skip)")
    parser.add_argument("--cpu", type=int_range(0, 4096), default=None,
                        help="CPU to pin to (default: the first one allowed)")


def _pin(cpu):
    try:
        allowed = sorted(os.sched_getaffinity(0))
        c = allowed[0] if cpu is None else cpu
        os.sched_setaffinity(0, {c})
        return c
    except (AttributeError, OSError):
        return None


def _measure(cfg, duration_s: float, with_zenoh: bool, speedup: float | None = None) -> dict:
    from rover_common import zenoh_session as zs

    from .link import LinkHub
    from .sim import Sitl

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    hub = LinkHub(None, sink.getsockname(), 1)
    if speedup is not None:
        cfg = dataclasses.replace(cfg, speedup=speedup)
    sitl = Sitl(cfg, hub=hub)
    session = None
    if with_zenoh:
        ep = zs.ZenohEndpoints(listen=(f"tcp/127.0.0.1:{zs.free_tcp_port()}",))
        session = zs.open_session(ep)
        pub = session.declare_publisher(zs.truth_key(cfg.name))
        sitl.truth_pub = pub.put
    # the sink is also the GCS: it arms, sets MANUAL and streams RC overrides at 10 Hz (sim),
    # so the benchmark measures a driving vehicle and the MAVLink input path
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    addr = hub.udp.getsockname()
    sink.sendto(gcs.command_long_encode(1, 1, 176, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs), addr)
    sink.sendto(gcs.command_long_encode(1, 1, 400, 0, 1, 2989, 0, 0, 0, 0, 0).pack(gcs), addr)
    try:
        t0 = time.perf_counter()
        c0 = time.process_time()
        sitl.pacer.start(0.0)
        sitl.pacer.start = lambda sim_t: None  # one wall origin for the whole paced run
        k = 0
        while sitl.clock.t_s < duration_s - 1e-9:
            steer = 1500 + int(300 * math.sin(0.05 * k))
            sink.sendto(gcs.rc_channels_override_encode(
                1, 1, steer, 65535, 1640, 65535, 65535, 65535, 65535, 65535).pack(gcs), addr)
            sitl.run(min(0.1, duration_s - sitl.clock.t_s))
            k += 1
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
    finally:
        ch = hub.udp_channel
        hub.close()
        sink.close()
        if session is not None:
            session.close()
    moved = math.hypot(sitl.body.state[0], sitl.body.state[1])
    return {"sim_s": sitl.clock.t_s, "wall_s": wall, "cpu_s": cpu,
            "x_real_time": sitl.clock.t_s / wall, "x_real_time_cpu": sitl.clock.t_s / cpu,
            "mavlink_msgs": ch.tx_packets, "mavlink_in": ch.rx_packets,
            "truth_msgs": sitl.truth_seq, "steps": sitl.clock.steps,
            "distance_m": moved, "armed": sitl.ap.armed, "overruns": sitl.pacer.overruns}


def _physics_only(cfg, duration_s: float) -> dict:
    from .physics import RoverBody
    body = RoverBody(cfg.vehicle, cfg.effects)
    dt = 1.0 / cfg.rate_hz
    n = int(duration_s * cfg.rate_hz)
    t0 = time.perf_counter()
    for k in range(n):
        body.step(1600.0 if (k // 500) % 2 else 1450.0, 1620.0, k * dt, dt)
    wall = time.perf_counter() - t0
    return {"sim_s": n * dt, "wall_s": wall, "x_real_time": n * dt / wall,
            "us_per_step": wall / n * 1e6}


def run(args) -> int:
    from rover_model.effects import load_effects
    from rover_model.vehicle import load_vehicle

    from .sim import SitlConfig

    duration = getattr(args, "duration", None) or 60.0
    rate = getattr(args, "rate", 240.0) or 240.0
    truth_hz = getattr(args, "truth_hz", 120.0)
    no_zenoh = getattr(args, "no_zenoh", False)
    cpu = _pin(getattr(args, "cpu", None))
    cfg = SitlConfig(name="bench", vehicle=load_vehicle(getattr(args, "vehicle", "dcsc_rover")),
                     effects=load_effects(getattr(args, "effects", None)), rate_hz=rate,
                     truth_hz=truth_hz, speedup=float("inf"), params_path=None)
    print(f"sitl bench: {duration:g} sim s per run, physics {rate:g} Hz, truth {truth_hz:g} Hz, "
          f"default MAVLink streams over UDP, pinned to cpu {cpu}", flush=True)
    res = {"physics_only": _physics_only(cfg, min(duration, 30.0))}
    print(f"  physics step alone     {res['physics_only']['x_real_time']:8.1f} x real time "
          f"({res['physics_only']['us_per_step']:.1f} us/step)", flush=True)
    res["loop_no_zenoh"] = _measure(cfg, duration, False)
    r = res["loop_no_zenoh"]
    print(f"  SITL loop, no zenoh    {r['x_real_time']:8.1f} x real time "
          f"({r['x_real_time_cpu']:.1f} x per CPU second; drove {r['distance_m']:.1f} m)",
          flush=True)
    if not no_zenoh:
        res["loop_with_zenoh"] = _measure(cfg, duration, True)
        r = res["loop_with_zenoh"]
        print(f"  SITL loop + zenoh truth {r['x_real_time']:7.1f} x real time "
              f"({r['x_real_time_cpu']:.1f} x per CPU second; {r['truth_msgs']} truth, "
              f"{r['mavlink_msgs']} MAVLink out, {r['mavlink_in']} in)", flush=True)
    k = getattr(args, "paced_speedup", 20.0) or 0.0
    if k > 0:
        r = _measure(cfg, min(duration, 10.0 * k), not no_zenoh, speedup=k)
        r["rtf_error_pct"] = 100.0 * (r["x_real_time"] / k - 1.0)
        res[f"paced_speedup_{k:g}"] = r
        print(f"  paced --speedup {k:g}     {r['x_real_time']:8.2f} x real time achieved "
              f"({r['rtf_error_pct']:+.2f} %, {r['overruns']} overruns)", flush=True)
    main = res.get("loop_with_zenoh", res["loop_no_zenoh"])
    res["x_real_time"] = main["x_real_time"]
    res["target_x"] = TARGET_X
    res["meets_target"] = main["x_real_time"] >= TARGET_X
    print(f"sitl bench: {main['x_real_time']:.1f} simulated s per wall s with default telemetry "
          f"(target >= {TARGET_X:g}x: {'met' if res['meets_target'] else 'NOT met'}; "
          f"process CPU share {main['cpu_s'] / main['wall_s']:.0%}, other load on this core "
          f"slows the wall figure)", flush=True)
    if getattr(args, "json", None):
        from rover_common.jsonout import write_json
        write_json(args, res)
    return 0
