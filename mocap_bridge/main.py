"""`mocap-bridge`: poses in (SITL truth, a log replay or OptiTrack NatNet), the lab's disturbed
mocap stream out on `rover/<name>/mocap/pose` (contracts sections 4, 6, 7).

Examples::

    mocap-bridge --source sitl --name rover1 --preset outliers --seed 1 \\
        --zenoh-connect tcp/127.0.0.1:7447
    mocap-bridge --source replay --log runs/x/poses.csv --replay-speed 2 --zenoh-listen tcp/127.0.0.1:7448
    mocap-bridge --source natnet --natnet-server 192.168.1.10:1510 --name rover1=1 --name rover2=2 \\
        --metadata full --zenoh-listen tcp/127.0.0.1:7447

Exit status: 0 on SIGINT/SIGTERM, `--duration` or the end of a replay; 2 on a bad
command line or config.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from mocap_bridge.config import (BridgeConfig, RoverEntry, load_config_file,
                                 replace, resolve_disturbance)
from mocap_bridge.disturbances import PRESETS
from rover_common.cli import ArgumentParser, add_flag, finite_float, int_range
from rover_common.config import ConfigError
from rover_common.version import package_version
from rover_common.zenoh_session import (ZenohConfigError, add_zenoh_args, endpoints_from_args, open_session,
                                        pose_key)

DEFAULT_NAME = "rover1"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="mocap-bridge",
        description="Motion-capture bridge: reads poses (SITL truth, a log replay or OptiTrack "
                    "NatNet), applies the configured disturbances (thesis 5.2) and publishes "
                    "rover/<name>/mocap/pose on Zenoh.")
    p.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    p.add_argument("--source", choices=("sitl", "replay", "natnet"), default=None,
                   help="pose source (default sitl, or the config file's)")
    p.add_argument("--name", action="append", default=[], metavar="NAME[=ID|=@BODY]",
                   help="rover name (repeatable); with natnet, =ID names its rigid body's streaming id, "
                        "=@BODY its Motive rigid body name (from the model description) "
                        "(default ids 1, 2, ... in order)")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="disturbance preset (default clean, or the config file's)")
    p.add_argument("--config", metavar="FILE",
                   help="bridge YAML (top-level 'bridge:') or disturbance YAML ('disturbance:')")
    add_flag(p, "--rate-hz", "--rate", dest="rate", type=finite_float(0.0, 10000.0, lo_open=True), metavar="HZ",
             help="decimate the output to at most HZ")
    add_flag(p, "--latency-s", "--latency", dest="latency", type=finite_float(0.0, 10.0), metavar="S",
             help="added latency (s, 0-10)")
    p.add_argument("--drop-prob", type=finite_float(0.0, 1.0), metavar="P", help="independent frame-drop probability")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=None, help="random seed (default 0)")
    p.add_argument("--metadata", choices=("receive_only", "full"), default=None,
                   help="receive_only: stamps on receipt, t_capture null, seq counts published "
                        "messages; full: source frame numbers and capture times passed through")
    p.add_argument("--debug-fields", action="store_true",
                   help="add outlier/stale/t_source to each message (a real mocap knows none)")
    p.add_argument("--log", metavar="FILE", help="pose log to replay (--source replay)")
    p.add_argument("--replay-speed", type=finite_float(0.0, 1000.0), metavar="K", default=None,
                   help="replay at K x recorded speed (default 1; 0 = as fast as possible)")
    add_flag(p, "--replay-delay-s", "--replay-delay", dest="replay_delay", type=finite_float(0.0, 600.0),
             metavar="S", default=0.5, help="wait S seconds after the ready line before replaying (subscribers connect)")
    p.add_argument("--replay-wait-subscribers", action="store_true",
                   help="start the replay only once every rover's pose key has a subscriber (then "
                        "--replay-delay): no row is published before a consumer listens")
    p.add_argument("--natnet-server", metavar="HOST:PORT", help="Motive command address (natnet)")
    p.add_argument("--natnet-local", metavar="IP", help="local interface address (natnet)")
    p.add_argument("--natnet-multicast", action="store_true",
                   help="receive NatNet frames by multicast instead of unicast")
    p.add_argument("--dispatch", choices=("inline", "queue"), default="inline",
                   help="inline: process each pose on the receiving thread (default, lowest "
                        "latency); queue: hand it to the loop thread")
    add_flag(p, "--duration-s", "--duration", dest="duration", type=finite_float(0.0, lo_open=True), metavar="S",
             help="exit 0 after S wall seconds")
    add_flag(p, "--stats-interval-s", "--stats-interval", dest="stats_interval", type=finite_float(0.0),
             metavar="S", default=None, help="log statistics to stderr every S seconds (default 5; 0 = only at exit)")
    p.add_argument("--stats-json", metavar="PATH", help="write the final statistics as JSON")
    add_zenoh_args(p)
    p.add_argument("--no-auto-listen", action="store_true",
                   help="without --zenoh-listen the bridge still listens on an ephemeral "
                        "tcp/127.0.0.1 port, so peers that learn of it by gossip (e.g. a "
                        "subscriber connected only to the SITL) can reach it; this turns that off")
    return p


def _rovers(args, base: BridgeConfig) -> tuple[RoverEntry, ...]:
    out = list(base.rovers) if not args.name else []
    for spec in args.name:
        name, _, rid = spec.partition("=")
        try:
            if rid.startswith("@"):
                if not rid[1:]:
                    raise ValueError("empty rigid body name after '@'")
                out.append(RoverEntry(name, None, rid[1:]))
                continue
            out.append(RoverEntry(name, int(rid) if rid else None))
        except ValueError as e:
            raise ConfigError(f"--name {spec!r}: {e}") from None
    if not out:
        out = [RoverEntry(DEFAULT_NAME, 1)]
    ids = [r.rigid_body_id for r in out if r.rigid_body_id is not None]
    nxt = 1
    for i, r in enumerate(out):
        if r.rigid_body_id is None and r.rigid_body_name is None:
            while nxt in ids:
                nxt += 1
            out[i] = replace(r, rigid_body_id=nxt)
            ids.append(nxt)
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"--name: duplicate rover names in {names}")
    return tuple(out)


def resolve(args) -> tuple[BridgeConfig, object]:
    """Merge defaults < config file < flags into (BridgeConfig, DisturbanceConfig)."""
    base, dist = BridgeConfig(), None
    if args.config:
        b, dist = load_config_file(args.config)
        base = b or base
    if args.preset:
        dist = resolve_disturbance(args.preset)
    if dist is None:
        dist = resolve_disturbance(base.disturbance)
    kw = {}
    if args.rate is not None:
        if not args.rate > 0:
            raise ConfigError("--rate: must be > 0")
        kw["rate_hz"] = args.rate
    if args.latency is not None:
        if not 0 <= args.latency <= 10:
            raise ConfigError("--latency: must be in [0, 10] s")
        kw["latency_s"] = args.latency
    if args.drop_prob is not None:
        if not 0 <= args.drop_prob <= 1:
            raise ConfigError("--drop-prob: must be in [0, 1]")
        kw["drop_prob"] = args.drop_prob
    if kw:
        dist = dist.replace(**kw)
    cfg = replace(base, rovers=_rovers(args, base))
    for k, v in (("source", args.source), ("metadata", args.metadata), ("seed", args.seed),
                 ("stats_interval_s", args.stats_interval), ("replay_speed", args.replay_speed),
                 ("replay_log", args.log)):
        if v is not None:
            cfg = replace(cfg, **{k: v})
    if args.debug_fields:
        cfg = replace(cfg, debug_fields=True)
    nn = cfg.natnet
    if args.natnet_server:
        nn = replace(nn, server=args.natnet_server)
    if args.natnet_local:
        nn = replace(nn, local_ip=args.natnet_local)
    if args.natnet_multicast:
        nn = replace(nn, multicast=True)
    cfg = replace(cfg, natnet=nn)
    if cfg.replay_speed < 0:
        raise ConfigError("--replay-speed: must be >= 0")
    if cfg.source == "replay" and not cfg.replay_log:
        raise ConfigError("--source replay needs --log FILE")
    return cfg, dist


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg, dist = resolve(args)
        log = None
        if cfg.source == "replay":
            from rover_common.pose_log import LogFormatError, read_pose_log
            try:
                log = read_pose_log(cfg.replay_log)
            except LogFormatError as e:
                raise ConfigError(str(e)) from None
        if cfg.source == "natnet":
            from mocap_bridge.natnet import parse_hostport
            parse_hostport(cfg.natnet.server, 1510)
    except ConfigError as e:
        print(f"mocap-bridge: {e}", file=sys.stderr)
        return 2

    from mocap_bridge.bridge import Bridge
    from mocap_bridge import sources

    # zenoh's threads release the GIL inside put/receive; the default 5 ms switch interval would
    # then dominate the added latency of a frame
    sys.setswitchinterval(0.0005)
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    names = [r.name for r in cfg.rovers]
    eps = endpoints_from_args(args)
    if not eps.listen and not args.no_auto_listen and eps.mode == "peer":
        # zenoh peers do not forward for each other: a subscriber that only connects to the SITL
        # reaches us through gossip + autoconnect, which needs a listener here
        eps = replace(eps, listen=("tcp/127.0.0.1:0",))
    try:
        session = open_session(eps)
    except ZenohConfigError as e:
        print(f"mocap-bridge: error: {e}", file=sys.stderr)
        return 2
    import zenoh
    pubs = {n: session.declare_publisher(pose_key(n), congestion_control=zenoh.CongestionControl.BLOCK,
                                         express=True) for n in names}

    # `src`: this publisher's id in every pose, so the GCS tells a second publisher on the key
    # (gcs.live.mocap_input) from this one
    src_tail = {n: f',"src":"{session.zid()}/{pubs[n].id.eid}"}}'.encode() for n in names}

    def publish(name: str, data: bytes) -> None:
        if data.endswith(b"}"):
            data = data[:-1] + src_tail[name]
        pubs[name].put(data)

    bridge = Bridge(names, dist, source=cfg.source, metadata=cfg.metadata, seed=cfg.seed,
                    debug_fields=cfg.debug_fields, publish=publish,
                    replay_speed=cfg.replay_speed, stats_interval_s=cfg.stats_interval_s,
                    inline=args.dispatch == "inline")
    workers = []
    subs = []
    try:
        if cfg.source == "sitl":
            subs = sources.start_sitl(session, names, bridge.inbox)
            where = "truth " + ",".join(f"rover/{n}/truth" for n in names)
        elif cfg.source == "replay":
            subscribed = None
            if args.replay_wait_subscribers:
                def subscribed() -> bool:
                    return all(p.matching_status.matching for p in pubs.values())
            rs = sources.ReplaySource(log, names, bridge.inbox, bridge.clocks, cfg.replay_speed,
                                      start_delay_s=args.replay_delay, subscribed=subscribed)
            workers.append(rs)
            where = f"replay {cfg.replay_log} ({len(log)} rows, speed {cfg.replay_speed:g}" + \
                (", once subscribed)" if subscribed else ")")
        else:
            from mocap_bridge.natnet import NatNetSource
            ns = NatNetSource(cfg.natnet, {r.rigid_body_id: r.name for r in cfg.rovers
                                           if r.rigid_body_id is not None}, bridge.inbox,
                              names={r.rigid_body_name: r.name for r in cfg.rovers if r.rigid_body_name})
            workers.append(ns)
            where = f"natnet {cfg.natnet.server} ({'multicast' if cfg.natnet.multicast else 'unicast'})"
        d = dist
        print(f"mocap-bridge ready source={cfg.source} rovers={','.join(names)} "
              f"disturbance={d.name} noise_var={list(d.noise_var)} outlier_prob={d.outlier_prob} "
              f"loss_prob={d.loss_prob} loss_duration_s={d.loss_duration_s} latency_s={d.latency_s} "
              f"rate_hz={d.rate_hz} drop_prob={d.drop_prob} metadata={cfg.metadata} seed={cfg.seed} "
              f"from {where} -> " + ",".join(pose_key(n) for n in names), flush=True)
        for w in workers:
            w.start()
        deadline = time.monotonic() + args.duration if args.duration else None
        bridge.run(lambda: stop["flag"], deadline)
    finally:
        for w in workers:
            w.stop.set()
        final = bridge.log_stats("final")
        if args.stats_json:
            p = Path(args.stats_json)
            p.parent.mkdir(parents=True, exist_ok=True)
            final["config"] = {"source": cfg.source, "rovers": names, "metadata": cfg.metadata,
                               "seed": cfg.seed, "disturbance": _dist_dict(dist)}
            p.write_text(json.dumps(final, indent=2) + "\n", encoding="utf-8")
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        try:
            session.close()
        except Exception:
            pass
    return 0


def _dist_dict(d) -> dict:
    import dataclasses
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(d).items()}


if __name__ == "__main__":
    sys.exit(main())
