"""`rover-sitl`: software-in-the-loop ArduPilot Rover (contracts section 7).

    rover-sitl [--name NAME] [--instance N] [--tcp PORT] [--udp-out HOST:PORT] [--speedup K]
               [--seed S] [--vehicle PROFILE] [--effects FILE]
               [--zenoh-listen EP | --zenoh-connect EP | --no-zenoh]
               [--params FILE] [--wipe] [--home LAT,LON,ALT] [--start X,Y,YAW]
               [--rate HZ] [--truth-hz HZ] [--duration S] [--bench]

Prints one ready line on stdout (`rover-sitl ready ...`) once every socket is open, and one
summary line on exit (SIGINT/SIGTERM or `--duration`), exit code 0. Errors (bad flags, an
unreadable parameter or signing-key file, a bad or too stiff profile, a port in use) exit 2 with
a message on stderr; a bad parameter-file line is a named warning and that parameter's default.
"""
from __future__ import annotations

import argparse
import math
import signal
import socket
import sys

from rover_common.config import ConfigError

DEFAULT_HOME = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's CMAC location


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers")
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what}: numbers must be finite, got {text!r}")
    return vals


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        ip = socket.gethostbyname(host)
    except OSError:
        raise argparse.ArgumentTypeError(f"cannot resolve host {host!r}") from None
    if ip == "0.0.0.0":
        ip = "127.0.0.1"
    return ip, int(port)


def _say(line: str) -> None:
    """Print and flush one line; a closed stdout (reader gone) must not kill the vehicle."""
    try:
        print(line, flush=True)
    except (BrokenPipeError, OSError):
        try:
            import os
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except OSError:
            pass


def build_parser(prog: str = "rover-sitl") -> argparse.ArgumentParser:
    from rover_common.cli import ArgumentParser, PORT, SPEEDUP, add_flag, finite_float, int_range
    from rover_common.version import package_version
    from rover_common.zenoh_session import add_zenoh_args

    ap = ArgumentParser(prog=prog, description="Software-in-the-loop ArduPilot Rover "
                                 "(RC dynamic model behind a MAVLink endpoint; truth on Zenoh)")
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    ap.add_argument("--name", default="rover1", help="vehicle name (zenoh key rover/<name>/truth)")
    ap.add_argument("--instance", "-I", type=int_range(0, 255), default=0,
                    help="instance N: default TCP port 5760+10N, zenoh 7447+10N")
    ap.add_argument("--tcp", type=PORT, default=None, metavar="PORT",
                    help="TCP server port (default 5760+10*instance; 0 = any free port)")
    ap.add_argument("--no-tcp", action="store_true", help="no TCP server")
    ap.add_argument("--udp-out", type=_hostport, default=None, metavar="HOST:PORT",
                    help="send telemetry to a GCS listening there (e.g. 127.0.0.1:14550) and "
                         "accept its replies")
    ap.add_argument("--sysid", type=int_range(1, 255), default=None, metavar="N",
                    help="set SYSID_THISMAV (1..255) for this run, like ArduPilot's --sysid")
    ap.add_argument("--speedup", type=SPEEDUP, default=1.0, help="sim seconds per wall second (0.01-1000)")
    ap.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="random seed (the model itself is "
                    "deterministic; reserved for stochastic extensions)")
    ap.add_argument("--vehicle", default="dcsc_rover", metavar="PROFILE",
                    help="vehicle profile name or YAML path")
    ap.add_argument("--effects", default=None, metavar="FILE",
                    help="hidden unmodelled effects (contracts section 3)")
    ap.add_argument("--params", default=None, metavar="FILE",
                    help="parameter file (PARAM_SET values persist there; default "
                         "~/.local/state/rover-sitl/<name>-I<instance>.parm)")
    ap.add_argument("--wipe", action="store_true", help="start from default parameters "
                    "(deletes the parameter file, like ArduPilot SITL's -w)")
    ap.add_argument("--home", type=lambda s: _floats(s, 3, "--home"), default=DEFAULT_HOME,
                    metavar="LAT,LON,ALT", help="origin of the local frame (deg, deg, m)")
    ap.add_argument("--start", type=lambda s: _floats(s, 3, "--start"), default=(0.0, 0.0, 0.0),
                    metavar="X,Y,YAW", help="initial ENU pose (m, m, rad CCW from east)")
    add_flag(ap, "--rate-hz", "--rate", dest="rate", type=finite_float(50.0, 10000.0), default=240.0, metavar="HZ",
             help="physics rate (default 240 Hz, >= 200 recommended)")
    ap.add_argument("--truth-hz", type=finite_float(1.0, 10000.0), default=120.0, metavar="HZ",
                    help="truth publication rate in sim time (default 120)")
    add_flag(ap, "--duration-s", "--duration", dest="duration", type=finite_float(0.0, lo_open=True), default=None,
             metavar="S", help="exit after S simulated seconds")
    ap.add_argument("--script", default=None, metavar="CSV",
                    help="scripted GCS: CSV t,steer_pwm,throttle_pwm applied as RC overrides at "
                         "those boot times (MANUAL, armed at start; re-sent at 10 Hz)")
    ap.add_argument("--truth-log", default=None, metavar="CSV",
                    help="write the truth at --truth-hz as a contract pose log (t,x,y,yaw,"
                         "steer_pwm,throttle_pwm + vx,vy,yaw_rate,wheel_speed,steer_rad)")
    ap.add_argument("--bench", action="store_true",
                    help="run the speed benchmark (sim s per wall s) and exit")
    add_zenoh_args(ap)
    ap.add_argument("--no-zenoh", action="store_true", help="do not publish truth on zenoh")
    from .firmware import add_arguments as add_firmware_arguments
    add_firmware_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--bench" in argv:
        from . import bench
        from rover_common.cli import ArgumentParser

        bp = ArgumentParser(prog="rover-sitl --bench",
                                     description="SITL speed benchmark (see sitl_rover.bench)")
        bp.add_argument("--bench", action="store_true")
        bench.add_arguments(bp)
        return bench.run(bp.parse_args(argv))
    args = build_parser().parse_args(argv)
    try:
        if args.firmware:
            from .firmware import run as run_firmware
            return run_firmware(args)
        return _run(args)
    except KeyboardInterrupt:
        return 0


def _run(args) -> int:
    from pathlib import Path

    from rover_model.dynamics import load_kernel

    load_kernel()   # before the parameter saver's and the link's threads start

    from rover_common import zenoh_session as zs

    from rover_model.effects import load_effects
    from .link import LinkHub
    from .params import ParamFileError, default_params_path
    from .security import SigningKeyError, key_path_for
    from .sim import ScriptError, Sitl, SitlConfig, load_script
    from rover_model.vehicle import load_vehicle

    def fail(msg: str) -> int:
        print(f"rover-sitl: error: {msg}", file=sys.stderr, flush=True)
        return 2

    if not args.speedup > 0:
        return fail("--speedup must be > 0")
    if not args.rate >= 50:
        return fail("--rate must be >= 50 Hz")
    try:
        vehicle = load_vehicle(args.vehicle)
        effects = load_effects(args.effects)
    except (ConfigError, OSError) as e:
        return fail(str(e))
    params_path = Path(args.params) if args.params else default_params_path(args.name,
                                                                              args.instance)
    if args.wipe:  # as ArduPilot's -w wipes its storage: parameters and the signing key
        for f in (params_path, key_path_for(params_path)):
            if f.exists():
                f.unlink()
    script = None
    if args.script:
        try:
            script = load_script(args.script)
        except ScriptError as e:
            return fail(str(e))
    cfg = SitlConfig(script=script, name=args.name, instance=args.instance, vehicle=vehicle,
                     effects=effects,
                     home=tuple(args.home), start_pose=tuple(args.start), rate_hz=args.rate,
                     truth_hz=args.truth_hz, speedup=args.speedup, seed=args.seed,
                     params_path=str(params_path))
    try:
        sitl = Sitl(cfg)
    except (ParamFileError, ConfigError, SigningKeyError) as e:
        return fail(f"{e}")

    if args.sysid is not None:
        if not 1 <= args.sysid <= 255:
            return fail("--sysid must be 1..255")
        sitl.params.set("SYSID_THISMAV", args.sysid)
    tcp_port = None if args.no_tcp else (5760 + 10 * args.instance if args.tcp is None
                                         else args.tcp)
    try:
        hub = LinkHub(tcp_port, args.udp_out, sitl.sysid)
    except OSError as e:
        return fail(f"cannot open MAVLink sockets (tcp {tcp_port}, udp-out {args.udp_out}): {e}")
    sitl.hub = hub
    sitl.security.apply(hub)

    session = None
    zenoh_desc = "off"
    if not args.no_zenoh:
        ep = zs.endpoints_from_args(args)
        if not ep.listen and not ep.connect and not ep.config_file:
            ep = zs.ZenohEndpoints(listen=(f"tcp/127.0.0.1:{7447 + 10 * args.instance}",),
                                   mode=ep.mode)
        try:
            session = zs.open_session(ep)
            import zenoh
            # as the bridge's: no silent drops of truth frames on a loaded machine (the default,
            # DROP, lost frames with both cores busy), and no batching delay
            pub = session.declare_publisher(zs.truth_key(args.name),
                                            congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        except Exception as e:
            hub.close()
            return fail(f"cannot open zenoh session {ep}: {e}")
        sitl.truth_pub = pub.put
        zenoh_desc = ",".join(["listen=" + zs.normalize_endpoint(e) for e in ep.listen]
                              + ["connect=" + zs.normalize_endpoint(e) for e in ep.connect])

    if args.truth_log:
        from rover_common.pose_log import PoseLogWriter
        try:
            sitl.truth_log = PoseLogWriter(args.truth_log, "pwm", ("vx", "vy", "yaw_rate",
                                                                   "wheel_speed", "steer_rad"))
        except OSError as e:
            hub.close()
            return fail(f"cannot write --truth-log {args.truth_log}: {e}")

    def on_signal(signum, frame):
        sitl.stop_requested = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    udp_desc = f"{args.udp_out[0]}:{args.udp_out[1]}" if args.udp_out else "off"
    if args.udp_out:
        udp_desc += f" udp_local={hub.udp.getsockname()[1]}"

    def ready():
        _say(f"rover-sitl ready name={args.name} tcp={hub.tcp_port if hub.tcp_port else 'off'} "
             f"udp_out={udp_desc} zenoh={zenoh_desc} truth_key={zs.truth_key(args.name)} "
             f"speedup={args.speedup:g} rate={args.rate:g} sysid={sitl.sysid} "
             f"params={params_path}")

    try:
        sitl.run(args.duration, on_ready=ready)
    finally:
        sitl.saver.close()  # pending parameter changes reach the file before exit
        sitl.security.close()
        _say(sitl.summary())
        hub.close()
        if sitl.truth_log is not None:
            sitl.truth_log.close()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
