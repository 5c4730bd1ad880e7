"""`rover-gcs demo`: SITL + mocap bridge + GCS on loopback, one path-tracking trial.

    rover-gcs demo [--duration-s 60] [--speedup 10] [--filter ekf_b_adp] [--controller stanley]
                   [--disturbance outliers] [--transport udp|tcp] [--json OUT.json]
                   [--effects FILE.yaml] [--vehicle PROFILE] [--vehicle-sitl PROFILE]

Starts `rover-sitl` (zenoh listener on a free port; MAVLink to the GCS's `udpin:` port, or TCP),
`mocap-bridge --source sitl` (connects to it) and `rover-gcs run` as a subprocess (the same
command users run), shows their progress, prints the summary and writes `runs/<id>/` plus the
contracts-section-8 JSON. Children run in their own process groups and are always stopped
(SIGTERM, then SIGKILL), also on Ctrl-C and on failure. Exit 0 on a completed trial.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

from rover_common.cli import NON_NEGATIVE, POSITIVE, SPEEDUP, add_flag, finite_float, int_range

DEFAULT_PATH = "sine:amplitude=1,wavelength=8,length=32"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_flag(p, "--duration-s", "--duration", dest="duration", type=NON_NEGATIVE, default=60.0, metavar="S",
             help="trial length in simulated seconds (default 60; 0 = the whole path)")
    p.add_argument("--speedup", type=SPEEDUP, default=None, metavar="K",
                   help="SITL speedup (default 10; 1 with --ui, so a person can watch the trial)")
    p.add_argument("--ui", nargs="?", const=8765, type=int_range(0, 65535), metavar="PORT",
                   help="serve the live page on http://127.0.0.1:PORT/ (PORT 8765 if omitted, 0 = any free "
                        "port; docs/UI.md)")
    p.add_argument("--filter", default="ekf_b_adp", help="filter (default ekf_b_adp)")
    p.add_argument("--controller", default="stanley", help="controller (default stanley)")
    p.add_argument("--disturbance", default="outliers",
                   help="mocap disturbance preset: clean, gaussian, outliers, packet_loss (default outliers)")
    p.add_argument("--path", default=DEFAULT_PATH, help=f"path spec (default {DEFAULT_PATH})")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=1, help="seed of the SITL and the bridge")
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp",
                   help="MAVLink link: udp (SITL --udp-out to the GCS's udpin port) or tcp")
    add_flag(p, "--mocap-rate-hz", "--mocap-rate", dest="mocap_rate", type=finite_float(0.0, 1000.0),
             default=10.0, metavar="HZ", help="bridge output rate in sim time (default 10 Hz, the thesis's 0.1 s sampling "
                        "the filters are tuned for; 0 = every SITL truth sample)")
    p.add_argument("--truth-hz", type=finite_float(1.0, 1000.0), default=20.0, metavar="HZ",
                   help="SITL truth rate the bridge samples (default 20 Hz: 2 per 10 Hz mocap frame; "
                        "less work for the bridge at high speedup on a loaded machine)")
    p.add_argument("--effects", metavar="FILE",
                   help="hidden unmodelled effects YAML for the SITL only (it plays the real rover; the GCS "
                        "does not know them; see config/effects/)")
    p.add_argument("--vehicle", metavar="PROFILE",
                   help="vehicle model profile name or YAML for the SITL and the GCS (default dcsc_rover)")
    p.add_argument("--vehicle-sitl", metavar="PROFILE",
                   help="vehicle profile name or YAML for the SITL only (default: the SITL's own default)")
    p.add_argument("--sitl-truth-log", action="store_true",
                   help="also write the SITL's truth (servo in effect at exact sim time) to "
                        "<run dir>/sitl_truth_log.csv (rover-sitl --truth-log, at --truth-hz)")
    p.add_argument("--runs", default="runs", metavar="DIR", help="parent of the run directory")
    p.add_argument("--config", metavar="FILE", help="GCS config YAML passed to rover-gcs run")
    p.add_argument("--quiet", action="store_true", help="no child output")
    p.add_argument("--firmware", metavar="PATH",
                   help="drive the real ArduPilot Rover SITL binary (rover-sitl --firmware PATH, our RC model as "
                        "its physics, GCS profile ardupilot_sitl) instead of the emulation")
    add_flag(p, "--timeout-s", "--timeout", dest="timeout", type=POSITIVE, default=None, metavar="S",
             help="wall-clock limit for the trial (default: from duration and speedup)")


def run(args) -> int:
    from rover_common.jsonout import write_json
    from rover_common.procs import Child, Children, command
    from gcs.live.runlog import new_run_dir
    from rover_common.zenoh_session import free_tcp_port, free_udp_port

    if args.speedup is None:
        args.speedup = 1.0 if args.ui is not None else 10.0
    run_dir = new_run_dir(args.runs, "demo")
    name = "rover0"
    zport = free_tcp_port()
    zep = f"tcp/127.0.0.1:{zport}"
    fw_instance = None
    if args.firmware:
        from sitl_rover.firmware import free_instance
        fw_instance = free_instance()
        mport = 5760 + 10 * fw_instance
        sitl_link = ["--firmware", args.firmware, "-I", str(fw_instance)]
        gcs_conn = f"tcp:127.0.0.1:{mport}"
    elif args.transport == "udp":
        mport = free_udp_port()
        sitl_link = ["--udp-out", f"127.0.0.1:{mport}", "--tcp", str(free_tcp_port())]
        gcs_conn = f"udpin:127.0.0.1:{mport}"
    else:
        mport = free_tcp_port()
        sitl_link = ["--tcp", str(mport)]
        gcs_conn = f"tcp:127.0.0.1:{mport}"
    echo = not args.quiet
    print(f"rover-gcs demo: {args.filter} + {args.controller}, {args.disturbance} mocap, speedup "
          f"{args.speedup:g}, {'%g s' % args.duration if args.duration else 'whole path'}, MAVLink over "
          f"{'TCP, ArduPilot firmware ' + args.firmware if args.firmware else args.transport.upper()} ({gcs_conn}), zenoh {zep}; run dir {run_dir}", flush=True)
    from gcs.paths import make_path

    x0, y0, yaw0 = make_path(args.path).start_pose()   # start on the first waypoint, as offline
    sitl_argv = command("rover-sitl", "--name", name, *sitl_link, "--speedup", f"{args.speedup:g}",
                        "--seed", str(args.seed), "--zenoh-listen", zep,
                        "--start", f"{x0:.6f},{y0:.6f},{yaw0:.6f}", "--truth-hz", f"{args.truth_hz:g}")
    if not args.firmware:
        sitl_argv += ["--wipe", "--params", str(run_dir / "sitl_params.parm")]
    if args.effects:
        sitl_argv += ["--effects", args.effects]
    if args.vehicle_sitl or args.vehicle:
        sitl_argv += ["--vehicle", args.vehicle_sitl or args.vehicle]
    if args.sitl_truth_log:
        sitl_argv += ["--truth-log", str(run_dir / "sitl_truth_log.csv")]
    bridge_argv = command("mocap-bridge", "--source", "sitl", "--name", name, "--preset", args.disturbance,
                          "--seed", str(args.seed), "--zenoh-connect", zep)
    if args.mocap_rate:
        bridge_argv += ["--rate-hz", f"{args.mocap_rate:g}"]
    gcs_json = run_dir / "gcs_result.json"
    gport = free_tcp_port()
    gcs_argv = command("rover-gcs", "run", "--master", gcs_conn, "--zenoh-connect", zep,
                       "--zenoh-listen", f"tcp/127.0.0.1:{gport}", "--name", name,
                       "--path", args.path, "--filter", args.filter, "--controller", args.controller,
                       "--duration-s", f"{args.duration:g}", "--speedup", f"{args.speedup:g}",
                       "--run-dir", str(run_dir), "--json", str(gcs_json),
                       "--profile", "ardupilot_sitl" if args.firmware else "sitl")
    if args.config:
        gcs_argv += ["--config", args.config]
    if args.ui is not None:
        if args.ui == 0:
            args.ui = free_tcp_port()
        gcs_argv += ["--ui", str(args.ui)]
        print(f"rover-gcs demo: live page on http://127.0.0.1:{args.ui}/ once the GCS is up; open it in a "
              f"browser (HOLD, RESUME, DISARM act on the simulated rover)", flush=True)
    gcs_argv += ["--label", f"{args.disturbance} mocap" + (f", effects {Path(args.effects).stem}" if args.effects else "")]
    if args.vehicle:
        gcs_argv += ["--vehicle", args.vehicle]
    result: dict = {}
    code = 1
    stop = {"sig": None}

    def on_signal(signum, frame):
        stop["sig"] = signum
        raise KeyboardInterrupt
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    t0 = time.monotonic()
    try:
        with Children() as kids:
            sitl = kids.add(Child("sitl", sitl_argv, run_dir / "sitl.log", echo=echo))
            if not sitl.wait_ready("ready", 120.0 if args.firmware else 30.0):
                return _fail(args, "rover-sitl did not become ready", sitl, run_dir)
            bridge = kids.add(Child("bridge", bridge_argv, run_dir / "bridge.log", echo=echo))
            if not bridge.wait_ready("ready", 30.0):
                return _fail(args, "mocap-bridge did not become ready", bridge, run_dir)
            gcs = kids.add(Child("gcs", gcs_argv, run_dir / "gcs.log", echo=echo))
            sim_s = args.duration if args.duration > 0 else 200.0
            limit = args.timeout or (sim_s / args.speedup + 60.0)
            deadline = time.monotonic() + limit
            while gcs.alive():
                if time.monotonic() > deadline:
                    print(f"rover-gcs demo: trial exceeded {limit:.0f} s wall; stopping the GCS", flush=True)
                    gcs.signal(signal.SIGINT)
                    try:
                        gcs.p.wait(15.0)
                    except Exception:
                        pass
                    break
                for c, what in ((sitl, "rover-sitl"), (bridge, "mocap-bridge")):
                    if not c.alive():
                        print(f"rover-gcs demo: {what} exited early (code {c.p.returncode}):\n{c.tail()}",
                              flush=True)
                        gcs.signal(signal.SIGINT)
                        gcs.p.wait(15.0)
                        break
                time.sleep(0.1)
            gcs_code = gcs.stop(10.0)
            if not gcs_json.exists():
                return _fail(args, f"rover-gcs run failed (exit {gcs_code})", gcs, run_dir)
            s = json.loads(gcs_json.read_text())
            result = {
                "rmse_lateral": s.get("rmse_lateral"), "rmse_orientation": s.get("rmse_orientation"),
                "rmse_estimate_xy": s.get("rmse_estimate_xy"), "duration_s": s.get("duration_s"),
                "speedup": args.speedup, "rc_overrides_sent": s.get("rc_overrides_sent"),
                "mocap_frames": s.get("mocap_frames"), "tlog": s.get("tlog"), "run_dir": str(run_dir),
                "filter": args.filter, "controller": args.controller, "disturbance": args.disturbance,
                "transport": args.transport, "exit_reason": s.get("exit_reason"), "gcs_exit_code": gcs_code,
                "hold_events": s.get("hold_events"), "wall_s": time.monotonic() - t0,
                "stalls": s.get("stalls"), "path": args.path,
                "sitl_effects": args.effects, "firmware": args.firmware, "sitl_vehicle": args.vehicle_sitl or args.vehicle,
            }
            expect = min(s.get("path_length_m") or 0.0, (s.get("v_ref_mps") or 0.4) * (s.get("duration_s") or 0.0))
            result["progress_m"] = s.get("progress_m")
            result["hold_share"] = s.get("hold_share")
            ok = gcs_code == 0 and result["rmse_lateral"] is not None and (s.get("progress_m") or 0.0) >= 0.5 * expect
            if not ok:
                print(f"rover-gcs demo: FAILED: GCS exit {gcs_code}, progress {s.get('progress_m') or 0:.1f} m of "
                      f"~{expect:.1f} m expected, {100 * (s.get('hold_share') or 0):.0f} % of the run in safety hold",
                      file=sys.stderr, flush=True)
            code = 0 if ok else 1
    except KeyboardInterrupt:
        print("rover-gcs demo: interrupted; children stopped", file=sys.stderr, flush=True)
        code = 130
    finally:
        for s_, h in old.items():
            signal.signal(s_, h)
    if result:
        (run_dir / "demo.json").write_text(json.dumps(result, indent=2) + "\n")
        print(_summary_text(result), flush=True)
        write_json(args, result)
    return code


def _fail(args, msg: str, child, run_dir: Path) -> int:
    print(f"rover-gcs demo: error: {msg}\n--- last output of {child.name} ---\n{child.tail(30)}",
          file=sys.stderr, flush=True)
    return 1


def _summary_text(r: dict) -> str:
    def f(v, u):
        return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4f} {u}"
    d = Path(r["run_dir"])
    lines = [f"demo result ({r['filter']} + {r['controller']}, {r['disturbance']}, speedup {r['speedup']:g}):",
             f"  lateral RMSE     {f(r['rmse_lateral'], 'm')}",
             f"  orientation RMSE {f(r['rmse_orientation'], 'rad')}",
             f"  estimate RMSE    {f(r['rmse_estimate_xy'], 'm')}",
             f"  duration {r['duration_s'] or 0:.1f} s sim in {r['wall_s']:.1f} s wall, {r['mocap_frames']} mocap "
             f"frames, {r['rc_overrides_sent']} RC overrides, {r['exit_reason']}",
             f"  progress {r.get('progress_m') or 0:.1f} m along the path, "
             f"{100 * (r.get('hold_share') or 0):.0f} % in safety hold"]
    st = r.get("stalls")
    if st:
        lines.append(f"  control-loop stalls: {st['count']}, longest {st['max_wall_s']:.3f} s wall "
                     f"({st['max_vehicle_s']:.2f} s sim on a frozen command), total {st['total_vehicle_s']:.2f} s sim")
    plots = [p for p in ("trajectory.png", "errors.png", "filter.png") if (d / p).exists()]
    lines.append("plots:")
    lines += [f"  {d / p}" for p in plots] or ["  (none written)"]
    lines.append("logs:")
    for name, what in (("pose_log.csv", "contract pose log (t, x, y, yaw, steer_pwm, throttle_pwm)"),
                       ("run.csv", "every frame: mocap, estimate, truth, commands, safety"),
                       ("run.mcap", "MCAP for Foxglove / Rerun: poses, estimates, commands, MAVLink"),
                       ("mavlink.tlog", "MAVLink telemetry log (MAVProxy, QGroundControl)"),
                       ("events.log", "mode changes, safety holds, warnings"),
                       ("summary.json", "the run's figures")):
        if (d / name).exists():
            lines.append(f"  {d / name}  {what}")
    lines += ["next:",
              f"  rover-gcs diagnose {d / 'pose_log.csv'}     # sim-to-real diagnosis of this run",
              f"  rover-gcs sysid {d / 'pose_log.csv'}        # identify the model from this run",
              "  rover-gcs demo --ui                          # watch a trial live at http://127.0.0.1:8765/",
              f"  rover-gcs demo --filter ekf --disturbance {r['disturbance']}   # the same trial, a baseline filter"]
    return "\n".join(lines)
