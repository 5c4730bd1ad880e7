"""`rover-gcs run`: drive a vehicle (SITL or real) along a path over MAVLink + Zenoh.

    rover-gcs run --master udpin:127.0.0.1:14550 --zenoh-connect tcp/127.0.0.1:7447 \\
        --name rover1 --path sine --filter ekf_b_adp --controller stanley [--speedup 10]

Sequence: connect, wait for the HEARTBEAT, read and check the parameters the loop relies on,
wait for mocap poses (filter initialised at rest), MANUAL, arm, then the loop until the path's
end, `--duration-s`, a latched safety stop, Ctrl-C or SIGTERM; always: neutral, overrides
released, disarm, logs flushed, summary written. Exit codes: 0 done, 1 set-up failed or internal
error, 2 bad arguments, 3 vehicle link lost, 4 safety stop (geofence, long hold, second pose
publisher), 130 interrupted.
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path

from rover_common.cli import NON_NEGATIVE, SPEEDUP, add_flag, finite_float, int_range
from rover_common.config import ConfigError
from rover_common.zenoh_session import ZenohEndpoints, add_zenoh_args, endpoints_from_args, open_session


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--master", metavar="CONN",
                   help="MAVLink connection (MAVProxy's name): tcp:127.0.0.1:5760, udpin:0.0.0.0:14550, "
                        "udpout:HOST:PORT, /dev/ttyUSB0[,BAUD]; 'none' for a dry run without a vehicle "
                        "(default: the --profile's connection)")
    p.add_argument("--vehicle", metavar="PROFILE",
                   help="vehicle model profile name or YAML (config/vehicles/; default: the GCS config's, "
                        "dcsc_rover)")
    add_zenoh_args(p)
    p.add_argument("--name", default="rover1", help="rover name in the zenoh keys (default rover1)")
    p.add_argument("--config", metavar="FILE", help="GCS config YAML (config/gcs/*.yaml, section 'gcs')")
    p.add_argument("--profile", metavar="NAME|FILE",
                   help="vehicle connection profile (config/profiles/*.yaml): sitl, erlebrain")
    p.add_argument("--path", help="path spec: sine, sine:amplitude=1,wavelength=8,length=32, circle, "
                                  "figure8, FILE.csv, FILE.yaml")
    p.add_argument("--filter", help="filter name (ekf, ekf_iw, ekf_b, ekf_b_adp, ekf_iw_adp, wolf, ekf_aqr)")
    p.add_argument("--controller", help="pure_pursuit | stanley | stanley_robust")
    add_flag(p, "--duration-s", "--duration", dest="duration", type=NON_NEGATIVE, metavar="S",
             help="stop after S seconds of mocap time (0 or default: the path's end)")
    p.add_argument("--speedup", type=SPEEDUP, metavar="K",
                   help="expected vehicle clock speedup (SITL --speedup), scales wall-time limits "
                        "(default 1)")
    add_flag(p, "--mocap-timeout-s", "--mocap-timeout", dest="mocap_timeout",
             type=finite_float(0.05, 10.0), metavar="S",
             help="mocap silence limit before a safety hold (s, 0.05-10, default 1.0)")
    p.add_argument("--geofence", type=finite_float(), nargs=4, metavar=("XMIN_M", "XMAX_M", "YMIN_M", "YMAX_M"),
                   help="hold outside this box (m, ENU)")
    p.add_argument("--dry-run", action="store_true", help="compute and log commands, send none, do not arm")
    p.add_argument("--run-dir", metavar="DIR", help="write logs here (default runs/<time>-<name>/)")
    p.add_argument("--runs", default="runs", metavar="DIR", help="parent of new run directories")
    p.add_argument("--baud", type=int_range(1, 10_000_000), default=57600, help="serial baud rate")
    p.add_argument("--source-system", type=int_range(1, 255),
                   help="MAVLink sysid of this GCS (default 255, the vehicle's MAV_GCS_SYSID)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink2 signing key file (64 hex digits or a MAVProxy passphrase, mode "
                        "600): sign every message, drop unsigned input (default: the profile's "
                        "signing_key, else unsigned)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--ui", nargs="?", const=8765, type=int_range(0, 65535), metavar="PORT",
                   help="serve the live page on http://127.0.0.1:PORT/ (PORT 8765 if omitted, 0 = any "
                        "free port; docs/UI.md)")
    p.add_argument("--no-mcap", action="store_true", help="skip the MCAP log (run.mcap)")
    p.add_argument("--label", default="", metavar="TEXT",
                   help="describes the trial in the plot titles (e.g. 'outliers mocap')")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def build_config(args):
    """LiveConfig from --config, then the profile, then the flags (flags win)."""
    from .loop import LiveConfig, load_live_config
    from .profiles import load_profile

    cfg = load_live_config(args.config) if args.config else LiveConfig()
    prof = load_profile(args.profile) if args.profile else None
    over: dict = {}
    if prof is not None:
        over.update(prof.gcs_overrides())
    for k, a in (("path", "path"), ("filter", "filter"), ("controller", "controller"),
                 ("duration_s", "duration"), ("source_system", "source_system"),
                 ("vehicle_profile", "vehicle")):
        v = getattr(args, a, None)
        if v is not None:
            over[k] = v
    cfg = dataclasses.replace(cfg, **over)
    _check_names(cfg)
    s_over: dict = {}
    if getattr(args, "speedup", None):
        s_over["expected_speedup"] = float(args.speedup)
    if getattr(args, "mocap_timeout", None):
        s_over["mocap_timeout_s"] = float(args.mocap_timeout)
    if getattr(args, "geofence", None):
        s_over["geofence"] = tuple(args.geofence)
    if s_over:
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, **s_over))
    if getattr(args, "quiet", False):
        cfg = dataclasses.replace(cfg, progress_every_s=0.0)
    return cfg, prof


def _check_names(cfg) -> None:
    """Unknown filter or controller names are a one-line error listing the known ones."""
    from filters import registry

    from gcs import controllers as ctl

    if cfg.filter not in registry.names():
        raise ConfigError(f"unknown filter {cfg.filter!r} (available: {', '.join(registry.names())})")
    if cfg.controller not in ctl.CONTROLLERS:
        raise ConfigError(f"unknown controller {cfg.controller!r} (available: {', '.join(ctl.CONTROLLERS)})")


class _Signals:
    """SIGINT/SIGTERM set a stop event instead of killing the loop mid-message."""

    def __init__(self):
        self.stop = threading.Event()
        self.name = ""
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.name = signal.Signals(signum).name
        self.stop.set()

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def run(args) -> int:
    from rover_common.jsonout import write_json

    from .loop import VehicleLoop, run_loops, wait_for_init
    from rover_common.zenoh_session import ZenohConfigError

    from .mavlink_client import MavlinkClient, MavlinkError
    from .mocap_input import FrameQueue
    from .runlog import TLOG_NAME, new_run_dir

    try:
        cfg, prof = build_config(args)
    except (ConfigError, ValueError) as e:
        print(f"rover-gcs run: error: {e}", file=sys.stderr)
        return 2
    from .mavlink_client import signing_key_from
    try:
        key = signing_key_from(getattr(args, "signing_key", None), prof)
    except ValueError as e:
        print(f"rover-gcs run: error: {e}", file=sys.stderr)
        return 2
    if not args.master:
        if prof is None or not prof.connection:
            print("rover-gcs run: error: --master CONN is required (or a --profile with a connection)",
                  file=sys.stderr)
            return 2
        args.master = prof.connection
    run_dir = Path(args.run_dir) if args.run_dir else new_run_dir(args.runs, args.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    ep = endpoints_from_args(args)
    if prof is not None and not ep.connect and not ep.listen and prof.zenoh_connect:
        ep = ZenohEndpoints((), tuple(prof.zenoh_connect), ep.mode)
    print(f"rover-gcs run: {args.name} on {args.master}, zenoh {list(ep.connect) or list(ep.listen)}, "
          f"path {cfg.path}, filter {cfg.filter}, controller {cfg.controller}, speedup "
          f"{cfg.safety.expected_speedup:g}{', DRY RUN' if args.dry_run else ''}; logs in {run_dir}", flush=True)
    zs = None
    client = None
    lp = None
    ui_srv = None
    hub = None
    code = 1
    with _Signals() as sig:
        try:
            zs = open_session(ep)
            if args.master.lower() != "none":
                client = MavlinkClient(args.master, tlog=run_dir / TLOG_NAME,
                                       source_system=cfg.source_system, baud=args.baud,
                                       signing_key=key)
            elif not args.dry_run:
                raise MavlinkError("--master none needs --dry-run")
            lp = VehicleLoop(args.name, cfg, client, run_dir, zs, dry_run=args.dry_run,
                             plots=not args.no_plots)
            lp.label = args.label
            if not args.no_mcap:
                from .mcap_log import attach_mcap

                attach_mcap(lp)
            if args.ui is not None:
                from gcs.ui.server import start_ui

                try:
                    hub, ui_srv = start_ui([lp], args.ui, echo=lambda s: print(s, flush=True))
                except RuntimeError as e:   # port in use: a one-line error before anything moves
                    raise MavlinkError(str(e)) from None
            lp.setup_vehicle()
            q = FrameQueue(maxsize=256)   # bounded: a flood drops the oldest frames (counted)
            lp.attach_zenoh(q, 0)
            wait_for_init([lp], q, sig.stop, cfg.first_frame_timeout_wall_s, ui=hub)
            if not sig.stop.is_set():
                lp.start_driving()
                run_loops([lp], q, sig.stop, ui=hub)
            if sig.stop.is_set():
                lp.finish_request(f"interrupted ({sig.name or 'stop'})", code=130)
            code = lp.exit_code
        except MavlinkError as e:
            print(f"rover-gcs run: error: {e}", file=sys.stderr, flush=True)
            if lp is not None:
                lp.finish_request(f"error: {e}", code=1 if lp.phase == "setup" else 3)
                code = lp.exit_code
            else:
                code = 1
        except ZenohConfigError as e:
            print(f"rover-gcs run: error: {e}", file=sys.stderr, flush=True)
            code = 2
        except KeyboardInterrupt:
            if lp is not None:
                lp.finish_request("interrupted (KeyboardInterrupt)", code=130)
            code = 130
        except Exception as e:   # a bug: the summary says so (never "stopped, exit 0")
            print(f"rover-gcs run: internal error: {e!r}", file=sys.stderr, flush=True)
            if lp is not None:
                lp.finish_request(f"internal error: {e!r}", code=1)
            code = 1
        finally:
            stats = {}
            if lp is not None:
                # a second Ctrl-C during shutdown must not skip the release/disarm
                signal.signal(signal.SIGINT, signal.SIG_IGN) if threading.current_thread() is threading.main_thread() else None
                stats = lp.finish()
                if hub is not None:
                    hub.service([lp])   # the page shows the final state
            if ui_srv is not None:
                time.sleep(0.3)         # one more push (10 Hz) carries it
                ui_srv.stop()
            if client is not None:
                client.close()
                if client.tlog is not None:
                    client.tlog.close()
            if zs is not None:
                try:
                    zs.close()
                except Exception:
                    pass
    if stats:
        print(format_summary(stats), flush=True)
        write_json(args, stats)
    return code


def format_summary(s: dict) -> str:
    def f(v, unit=""):
        return "n/a" if v is None else f"{v:.4f}{unit}"
    lines = [f"run {s.get('name')}: {s.get('exit_reason')} (exit {s.get('exit_code')})",
             f"  duration {s.get('duration_s', 0):.1f} s, mocap frames {s.get('mocap_frames')} "
             f"({s.get('mocap_valid')} valid, {s.get('mocap_rejected')} rejected), overrides sent "
             f"{s.get('rc_overrides_sent')}, hold events {s.get('hold_events')}",
             f"  lateral RMSE {f(s.get('rmse_lateral'), ' m')}, orientation RMSE "
             f"{f(s.get('rmse_orientation'), ' rad')}, estimate RMSE {f(s.get('rmse_estimate_xy'), ' m')}"
             f" (truth: {s.get('truth_source', 'n/a')})"]
    st = s.get("stalls")
    if st:
        lines.append(f"  control-loop stalls (> {1e3 * (st.get('limit_wall_s') or 0):.0f} ms wall): {st['count']}, "
                     f"longest {st['max_wall_s']:.3f} s wall = {st['max_vehicle_s']:.2f} s vehicle time, total "
                     f"{st['total_wall_s']:.3f} s wall = {st['total_vehicle_s']:.2f} s vehicle time on frozen commands")
    if "frame_to_override_ms" in s:
        lat = s["frame_to_override_ms"]
        lines.append(f"  frame-to-override latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms")
    lines.append(f"  logs: {s.get('run_dir')}")
    return "\n".join(lines)
