"""`rover-sitl --firmware PATH`: the real ArduPilot Rover SITL firmware with our physics.

    rover-sitl --firmware PATH [-I N] [--effects FILE] [--vehicle PROFILE] [--speedup K]
               [--start X,Y,YAW] [--home LAT,LON,ALT] [--defaults FILE[,FILE]] [--udp-out HOST:PORT]
               [--zenoh-listen EP | --zenoh-connect EP | --no-zenoh] [--duration-s S] [--keep-dir]

Starts `PATH --model JSON:127.0.0.1 -I N -w --defaults <rover.parm>,<overlays>` in a fresh
temporary directory (it writes eeprom.bin and logs/ in its working directory) and answers its
physics frames with the RC model (`json_physics.JsonPhysics`, in a thread of this process). The
vehicle's MAVLink port is the firmware's own SERIAL0, TCP 5760+10N; with `--udp-out` the
firmware's SERIAL1 also sends to a GCS listening there (`udpclient:`). The firmware does not run
until a client connects to SERIAL0, so this process connects once, waits for a HEARTBEAT out of
the INITIALISING mode and disconnects; then it prints the ready line (the same fields as the
emulation's). On exit (SIGINT/SIGTERM, `--duration-s` of physics time, or the firmware exiting)
the firmware gets SIGTERM and, after a grace period, SIGKILL: once its physics peer is gone it
can ignore SIGTERM.

Parameter files, in order (later wins): the `rover.parm` next to the firmware binary (ArduPilot's
autotest defaults), `config/firmware/indoor_mocap.parm` (the lab settings, docs/REAL_ROVER.md),
`config/firmware/sitl_json.parm` (simulation-only settings), `config/firmware/no_rc_receiver.parm`
(unless `--rc-receiver`), then `--defaults`. The servo outputs
that drive the model follow their `SERVOn_FUNCTION` values in those files.
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from .autopilot import INITIALISING
from .json_physics import ChannelMap, JsonPhysics, PhysicsServer, SetupError, channel_map, open_truth_outputs

REPO = Path(__file__).resolve().parent.parent
FIRMWARE_PARM_DIR = REPO / "config" / "firmware"
LAB_OVERLAY = FIRMWARE_PARM_DIR / "indoor_mocap.parm"
SIM_OVERLAY = FIRMWARE_PARM_DIR / "sitl_json.parm"
NO_RECEIVER_OVERLAY = FIRMWARE_PARM_DIR / "no_rc_receiver.parm"
KILL_GRACE_S = 3.0


def read_parm(path: Path) -> dict[str, float]:
    """`NAME VALUE` (or `NAME,VALUE`) lines of an ArduPilot parameter file; `#` comments."""
    out: dict[str, float] = {}
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) >= 2:
            try:
                out[parts[0]] = float(parts[1])
            except ValueError:
                continue
    return out


def defaults_files(firmware: Path, extra: list[str], rc_receiver: bool = False) -> list[Path]:
    files = []
    base = Path(firmware).resolve().parent / "rover.parm"
    if base.exists():
        files.append(base)
    files += [LAB_OVERLAY, SIM_OVERLAY] + ([] if rc_receiver else [NO_RECEIVER_OVERLAY])
    return files + [Path(p).resolve() for p in extra]


def servo_map(files: list[Path]) -> ChannelMap:
    vals: dict[str, float] = {}
    for f in files:
        vals.update(read_parm(f))
    fns = {n: int(vals.get(f"SERVO{n}_FUNCTION", {1: 26, 3: 70}.get(n, 0))) for n in range(1, 17)}
    return channel_map(fns)


def firmware_argv(firmware: Path, instance: int, files: list[Path], speedup: float,
                  home: tuple, start_yaw_rad: float, udp_out: tuple | None) -> list[str]:
    # ArduPilot's --home heading is degrees clockwise from north; ours is CCW from east
    hdg = (90.0 - math.degrees(start_yaw_rad)) % 360.0
    argv = [str(firmware), "--model", "JSON:127.0.0.1", "-I", str(instance), "-w",
            "--defaults", ",".join(str(f) for f in files), "--speedup", f"{speedup:g}",
            "--home", f"{home[0]:.7f},{home[1]:.7f},{home[2]:g},{hdg:.1f}"]
    if udp_out is not None:
        argv += ["--serial1", f"udpclient:{udp_out[0]}:{udp_out[1]}"]
    return argv


PREARM_BIT = 0x10000000
"""MAV_SYS_STATUS_PREARM_CHECK: set in SYS_STATUS health while the pre-arm checks pass."""


def kick_serial0(port: int, timeout_s: float, prearm_timeout_s: float = 0.0) -> tuple[bool, bool]:
    """Connect to the firmware's SERIAL0 (it waits for a client before it runs), wait for a
    HEARTBEAT out of the INITIALISING mode (its setup has ended) and, up to `prearm_timeout_s`
    more, for SYS_STATUS to report the pre-arm checks passing (the accelerometers must agree for
    10 s after boot before Rover arms), then disconnect. Returns (heartbeat seen, pre-arm checks
    passed)."""
    from pymavlink import mavutil

    deadline = time.monotonic() + timeout_s
    hb = False
    while time.monotonic() < deadline:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
        except OSError:
            time.sleep(0.1)
            continue
        s.settimeout(0.5)
        mav = mavutil.mavlink.MAVLink(None)
        mav.robust_parsing = True
        try:
            while time.monotonic() < deadline:
                try:
                    data = s.recv(4096)
                except socket.timeout:
                    continue
                if not data:
                    break
                for m in mav.parse_buffer(data) or []:
                    # the firmware heartbeats in INITIALISING while it boots, and its setup
                    # undoes a mode change or an arm made before it ends (an arm was accepted,
                    # then "Throttle disarmed": tests/test_firmware_sitl.py)
                    if (m.get_type() == "HEARTBEAT" and not hb
                            and m.custom_mode != INITIALISING):
                        hb = True
                        deadline = time.monotonic() + prearm_timeout_s
                    elif (hb and m.get_type() == "SYS_STATUS"
                          and m.onboard_control_sensors_health & PREARM_BIT):
                        return True, True
                if hb and time.monotonic() >= deadline:
                    return True, False
        except OSError:
            pass
        finally:
            s.close()
    return hb, False


def stop_firmware(p: subprocess.Popen, grace_s: float = KILL_GRACE_S) -> int | None:
    if p.poll() is not None:
        return p.returncode
    try:
        os.killpg(p.pid, signal.SIGTERM)
    except OSError:
        pass
    try:
        return p.wait(grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except OSError:
            pass
        return p.wait(5.0)


def add_arguments(ap) -> None:
    """Flags of the firmware mode (the emulation's parser adds them as well)."""
    from rover_common.cli import finite_float

    ap.add_argument("--firmware", default=None, metavar="PATH",
                    help="run this ArduPilot Rover SITL binary (e.g. ../shared/ardupilot/ardurover) "
                         "with the RC model as its JSON physics instead of the emulation")
    ap.add_argument("--defaults", action="append", default=[], metavar="FILE",
                    help="with --firmware: extra parameter file(s) after the project's overlays")
    ap.add_argument("--prearm-timeout-s", type=finite_float(0.0, 600.0), default=0.0, metavar="S",
                    help="with --firmware: wait up to S wall seconds for the pre-arm checks to pass "
                         "before the ready line")
    ap.add_argument("--rc-receiver", action="store_true",
                    help="with --firmware: keep ArduPilot SITL's simulated RC receiver (always at "
                         "neutral; expired overrides fall back to it and the radio failsafe never "
                         "fires); default: no receiver, as on the lab rover")
    ap.add_argument("--keep-dir", action="store_true",
                    help="with --firmware: keep the firmware's working directory (eeprom, logs)")


def run(args) -> int:
    """The firmware mode of `rover-sitl` (args from `main.build_parser`)."""
    from rover_common import zenoh_session as zs
    from rover_common.config import ConfigError
    from rover_model.effects import load_effects
    from rover_model.vehicle import load_vehicle

    from .main import _say

    def fail(msg: str) -> int:
        print(f"rover-sitl: error: {msg}", file=sys.stderr, flush=True)
        return 2

    fw = Path(args.firmware)
    if not fw.is_file() or not os.access(fw, os.X_OK):
        return fail(f"--firmware {fw}: not an executable file")
    if args.tcp is not None or args.no_tcp:
        return fail("--firmware: the MAVLink port is the firmware's SERIAL0 (5760+10N); move it with -I")
    try:
        vehicle = load_vehicle(args.vehicle)
        effects = load_effects(args.effects)
    except (ConfigError, OSError) as e:
        return fail(str(e))
    files = defaults_files(fw, args.defaults, args.rc_receiver)
    for f in files:
        if not f.is_file():
            return fail(f"parameter file {f} not found")
    chmap = servo_map(files)
    n = args.instance
    tcp_port, phys_port = 5760 + 10 * n, 9002 + 10 * n
    x0 = [0.0] * 8
    x0[0], x0[1], x0[2] = args.start
    phys = JsonPhysics(vehicle, effects, chmap, tuple(x0))

    try:
        session, pub, zdesc, log = open_truth_outputs(args, n)
    except SetupError as e:
        return fail(str(e))
    try:
        server = PhysicsServer(phys, phys_port, args.truth_hz, pub.put if pub else None, log)
    except OSError as e:
        return fail(f"cannot bind the physics port UDP 127.0.0.1:{phys_port} (instance {n}): {e}")

    workdir = Path(tempfile.mkdtemp(prefix=f"ardurover-I{n}-"))
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    argv = firmware_argv(fw.resolve(), n, files, args.speedup, args.home, args.start[2],
                         args.udp_out)
    fwlog = open(workdir / "firmware.log", "wb")
    server.start()
    proc = subprocess.Popen(argv, cwd=workdir, stdout=fwlog, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    code = 0
    try:
        hb, prearm = kick_serial0(tcp_port, 60.0, args.prearm_timeout_s)
        if not hb:
            tail = (workdir / "firmware.log").read_text(errors="replace")[-2000:]
            print(f"rover-sitl: error: the firmware sent no HEARTBEAT out of INITIALISING on TCP "
                  f"{tcp_port} within 60 s:\n{tail}",
                  file=sys.stderr, flush=True)
            code = 2
        else:
            udp_desc = f"{args.udp_out[0]}:{args.udp_out[1]}" if args.udp_out else "off"
            _say(f"rover-sitl ready name={args.name} tcp={tcp_port} udp_out={udp_desc} "
                 f"zenoh={zdesc} truth_key={zs.truth_key(args.name)} speedup={args.speedup:g} "
                 f"firmware={fw} instance={n} physics_udp={phys_port} "
                 f"steer_servo={chmap.steer + 1} throttle_servo={chmap.throttle + 1} "
                 f"prearm={'ok' if prearm else 'failing'} dir={workdir}")
            while not stop.is_set():
                if proc.poll() is not None:
                    print(f"rover-sitl: firmware exited with code {proc.returncode}",
                          file=sys.stderr, flush=True)
                    code = 1
                    break
                if args.duration is not None and phys.t_s >= args.duration:
                    break
                stop.wait(0.1)
    finally:
        rc = stop_firmware(proc)
        server.close()
        fwlog.close()
        _say(f"rover-sitl summary firmware_exit={rc} frames={phys.frames} "
             f"repeated={phys.repeated} lost={phys.lost} resets={phys.resets} "
             f"rejected={phys.rejected} truth={server.seq} errors={server.errors} "
             f"t={phys.t_s:.3f}")
        if log is not None:
            log.close()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        if args.keep_dir:
            _say(f"rover-sitl: firmware directory kept: {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return code


def instance_ports_free(n: int) -> bool:
    """Are the firmware's ports of instance N free on loopback (TCP SERIAL0-2, UDP physics and
    RC input)?"""
    for kind, port in ((socket.SOCK_STREAM, 5760 + 10 * n), (socket.SOCK_STREAM, 5762 + 10 * n),
                       (socket.SOCK_STREAM, 5763 + 10 * n), (socket.SOCK_DGRAM, 9002 + 10 * n),
                       (socket.SOCK_DGRAM, 9003 + 10 * n), (socket.SOCK_DGRAM, 5501 + 10 * n)):
        s = socket.socket(socket.AF_INET, kind)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def free_instance(lo: int = 20, hi: int = 250) -> int:
    """A random instance number whose ports are free (tests and demos run in parallel)."""
    import random

    cands = list(range(lo, hi))
    random.shuffle(cands)
    for n in cands:
        if instance_ports_free(n):
            return n
    raise OSError("no free firmware instance")
