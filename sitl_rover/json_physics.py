"""Our RC dynamic model as ArduPilot's JSON SITL physics backend (`--model JSON:127.0.0.1`).

The firmware sends one binary servo packet per physics frame to UDP 9002+10N and blocks until
the physics answers with one JSON state line (`../shared/ardupilot/json-backend/readme.md`,
`SIM_JSON.cpp`). The physics therefore runs in lockstep with the firmware's `frame_count`: it
advances only when a new frame arrives and has no clock of its own.

Where the firmware's servo PWM meets the model (contracts section 2): the servo whose
`SERVOn_FUNCTION` is 26 (GroundSteering) is the model's `steer_pwm` and the one whose function is
70 (Throttle) its `throttle_pwm`, both in microseconds, unchanged. The firmware has already applied
`SERVOn_MIN/TRIM/MAX/REVERSED`; the model applies its own `steer_trim`, `throttle_trim` and
`steer_sign` (PWM above trim steers right). The project's parameter overlay
(`config/firmware/indoor_mocap.parm`) sets `SERVO1/3_MIN/TRIM/MAX` to the profile's
`steer_min/trim/max` and `throttle_min/trim/max` (1100/1500/1900) so the firmware's neutral is
the model's trim. A servo value below 500 us (no pulse, e.g. MOT_SAFE_DISARM) holds trim.

Frames (`JsonPhysics.on_frame`):
- the next `frame_count` advances the model by 1/frame_rate s;
- a repeated `frame_count` (the firmware re-sends after 1 s without a reply, i.e. our reply was
  lost) is answered with the previous reply again, without stepping;
- a jump of k frames advances by k frames' time (the frames in between were never answered);
- a `frame_count` that goes backwards is a firmware restart: the vehicle goes back to its start
  pose and the physics time keeps increasing (the firmware treats a timestamp that goes back as a
  physics reset and we do not want that).

State out (NED world, FRD body): position `[north, east, down]` = `[y, x, 0]` relative to the
firmware's home, velocity NED, attitude `[0, 0, pi/2 - yaw]`, body gyro `[0, 0, -yaw_rate]`, and
the accelerometer's specific force (kinematic acceleration minus gravity) in the body frame, so a
rover at rest reads `[0, 0, -9.80665]`. The acceleration is the step's mean (velocity difference
over the step), rotated into the body at the step's end.

Pure core here (`parse_servo_packet`, `channel_map`, `fdm_line`, `JsonPhysics`); the process shell
(`main`) owns the UDP socket and the Zenoh truth publisher (the same `rover.truth/1` payload as
`rover-sitl`, so `mocap-bridge --source sitl` and `rover-gcs` work unchanged).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from rover_model.effects import NO_EFFECTS, Effects
from rover_model.vehicle import IPSI, IR, IVX, IVY, IX, IY, STATE_NAMES, VehicleParams

from .physics import RoverBody

MAGIC_16 = 18458
MAGIC_32 = 29569
_HDR = struct.Struct("<HHI")
GRAVITY_MSS = 9.80665
FN_GROUND_STEERING = 26
FN_THROTTLE = 70
DT_MIN_S = 1e-4
DT_MAX_S = 0.05
"""A frame's time step is 1/frame_rate clamped to this range (a bad rate cannot blow up the model)."""
MAX_CATCHUP_FRAMES = 100
"""A jump in frame_count by more than this is treated as one frame (not as lost frames)."""


@dataclass(frozen=True)
class ServoFrame:
    frame_rate_hz: int
    frame_count: int
    pwm: tuple[int, ...]


def parse_servo_packet(data: bytes) -> ServoFrame | None:
    """Decode one firmware servo packet (16 or 32 channels); None if it is not one."""
    if len(data) < _HDR.size:
        return None
    magic, rate, count = _HDR.unpack_from(data)
    n = 16 if magic == MAGIC_16 else 32 if magic == MAGIC_32 else 0
    if n == 0 or len(data) != _HDR.size + 2 * n:
        return None
    return ServoFrame(rate, count, struct.unpack_from(f"<{n}H", data, _HDR.size))


@dataclass(frozen=True)
class ChannelMap:
    """0-based indices into the servo packet of the steering and throttle outputs."""
    steer: int = 0
    throttle: int = 2


def channel_map(functions: dict[int, int]) -> ChannelMap:
    """The map from `SERVOn_FUNCTION` values ({n: function}, n from 1): the lowest servo with
    GroundSteering (26) and with Throttle (70); servo 1 and 3 when none is found."""
    steer = [n for n, f in sorted(functions.items()) if int(f) == FN_GROUND_STEERING]
    thr = [n for n, f in sorted(functions.items()) if int(f) == FN_THROTTLE]
    return ChannelMap((steer[0] if steer else 1) - 1, (thr[0] if thr else 3) - 1)


def _num(v: float) -> str:
    """A float as the firmware's scanner reads it (always with a decimal point, finite)."""
    if not math.isfinite(v):
        v = 0.0
    s = repr(float(v))
    return s if ("." in s or "e" in s) else s + ".0"


def fdm_line(t_s: float, state: tuple, accel_enu: tuple[float, float]) -> bytes:
    """The JSON state line for the firmware (compact, `\\n`-framed) from an ENU model state and
    the ENU world acceleration (m/s^2) over the last step."""
    psi, r = state[IPSI], state[IR]
    c, s = math.cos(psi), math.sin(psi)
    ve = state[IVX] * c - state[IVY] * s
    vn = state[IVX] * s + state[IVY] * c
    ae, an = accel_enu
    # world ENU acceleration -> body FLU -> FRD; specific force = a - g, g = +9.80665 down
    ax = ae * c + an * s
    ay_left = -ae * s + an * c
    yaw_ned = math.atan2(math.sin(math.pi / 2 - psi), math.cos(math.pi / 2 - psi))
    return ("\n{\"timestamp\":%s,\"imu\":{\"gyro\":[0.0,0.0,%s],\"accel_body\":[%s,%s,%s]},"
            "\"position\":[%s,%s,0.0],\"attitude\":[0.0,0.0,%s],\"velocity\":[%s,%s,0.0]}\n"
            % (_num(t_s), _num(-r), _num(ax), _num(-ay_left), _num(-GRAVITY_MSS),
               _num(state[IY]), _num(state[IX]), _num(yaw_ned), _num(vn), _num(ve))).encode()


class JsonPhysics:
    """The RC model in lockstep with the firmware's frames (no I/O, no clock)."""

    def __init__(self, params: VehicleParams, effects: Effects = NO_EFFECTS,
                 chmap: ChannelMap = ChannelMap(), x0: tuple = (0.0,) * 8):
        self.params, self.effects, self.chmap, self.x0 = params, effects, chmap, tuple(x0)
        self.body = RoverBody(params, effects, self.x0)
        self.t_s = 0.0
        self.last_count: int | None = None
        self.last_reply: bytes | None = None
        self.accel_enu = (0.0, 0.0)
        self.frames = self.repeated = self.lost = self.resets = self.rejected = 0

    def _world_velocity(self) -> tuple[float, float]:
        st = self.body.state
        c, s = math.cos(st[IPSI]), math.sin(st[IPSI])
        return st[IVX] * c - st[IVY] * s, st[IVX] * s + st[IVY] * c

    def reset(self) -> None:
        """The firmware restarted: the vehicle goes back to its start state."""
        self.body = RoverBody(self.params, self.effects, self.x0)
        self.accel_enu = (0.0, 0.0)
        self.resets += 1

    def on_frame(self, frame: ServoFrame) -> bytes:
        """Advance for one servo frame and return the state line to send back."""
        n = 1
        if self.last_count is not None:
            d = frame.frame_count - self.last_count
            if d == 0 and self.last_reply is not None:
                self.repeated += 1
                return self.last_reply
            if d < 0:
                self.reset()
            elif 1 < d <= MAX_CATCHUP_FRAMES:
                self.lost += d - 1
                n = d
        self.last_count = frame.frame_count
        rate = frame.frame_rate_hz if frame.frame_rate_hz > 0 else 1.0 / DT_MAX_S
        dt = min(max(1.0 / rate, DT_MIN_S), DT_MAX_S)
        cm, pwm = self.chmap, frame.pwm
        steer = float(pwm[cm.steer]) if cm.steer < len(pwm) else 0.0
        thr = float(pwm[cm.throttle]) if cm.throttle < len(pwm) else 0.0
        v0 = self._world_velocity()
        for _ in range(n):
            prev = self.body.state
            st = self.body.step(steer, thr, self.t_s, dt)
            if not all(math.isfinite(v) for v in st):
                self.rejected += 1  # a profile that diverges: stop the vehicle where it is
                self.body.state = prev[:3] + (0.0,) * 5
            self.t_s += dt
        v1 = self._world_velocity()
        span = n * dt
        self.accel_enu = ((v1[0] - v0[0]) / span, (v1[1] - v0[1]) / span)
        self.frames += 1
        self.last_reply = fdm_line(self.t_s, self.body.state, self.accel_enu)
        return self.last_reply

    def truth_payload(self, seq: int, t_s: float) -> dict:
        """The `rover.truth/1` payload of `rover-sitl` (contracts section 7)."""
        st = self.body.state
        d = {"schema": "rover.truth/1", "seq": seq, "t": t_s}
        for i, name in enumerate(STATE_NAMES):
            d[name] = st[i]
        d["steer_pwm"], d["throttle_pwm"] = self.body.u
        e = self.effects
        if e.forward_m or e.left_m:
            d["marker_x"], d["marker_y"] = self.body.marker_xy()
        return d


# --------------------------------------------------------------------------------------------
# process shell

def build_parser(prog: str = "rover-json-physics"):
    from rover_common.cli import ArgumentParser, finite_float, int_range
    from rover_common.zenoh_session import add_zenoh_args

    ap = ArgumentParser(prog=prog, description="RC dynamic model as the JSON physics backend of "
                        "an ArduPilot SITL firmware started with --model JSON:127.0.0.1")
    ap.add_argument("--name", default="rover1", help="vehicle name (zenoh key rover/<name>/truth)")
    ap.add_argument("--instance", "-I", type=int_range(0, 255), default=0,
                    help="firmware instance N: listen on UDP 9002+10N, zenoh 7447+10N")
    ap.add_argument("--port", type=int_range(0, 65535), default=None,
                    help="UDP port to listen on (default 9002+10*instance)")
    ap.add_argument("--vehicle", default="dcsc_rover", metavar="PROFILE",
                    help="vehicle profile name or YAML path")
    ap.add_argument("--effects", default=None, metavar="FILE",
                    help="hidden unmodelled effects (contracts section 3)")
    ap.add_argument("--steer-servo", type=int_range(1, 32), default=1, metavar="N",
                    help="servo output that drives steering (SERVOn_FUNCTION 26)")
    ap.add_argument("--throttle-servo", type=int_range(1, 32), default=3, metavar="N",
                    help="servo output that drives throttle (SERVOn_FUNCTION 70)")
    ap.add_argument("--truth-hz", type=finite_float(1.0, 10000.0), default=120.0, metavar="HZ",
                    help="truth publication rate in physics time")
    ap.add_argument("--truth-log", default=None, metavar="CSV",
                    help="write the truth at --truth-hz as a contract pose log")
    ap.add_argument("--clock-offset-s", type=finite_float(-1e6, 1e6), default=0.0, metavar="S",
                    help="added to physics time in truth stamps (the firmware's boot time at "
                         "physics time 0, so truth stamps are on the vehicle clock)")
    add_zenoh_args(ap)
    ap.add_argument("--no-zenoh", action="store_true", help="do not publish truth on zenoh")
    return ap


class PhysicsServer:
    """The UDP side of `JsonPhysics`, in a thread: answers every servo packet from the address it
    came from, and publishes the truth like `rover-sitl` (at `truth_hz` of physics time)."""

    def __init__(self, phys: JsonPhysics, port: int, truth_hz: float, publish=None,
                 truth_log=None, clock_offset_s: float = 0.0):
        import socket
        import threading

        self.phys, self.publish, self.truth_log = phys, publish, truth_log
        self.clock_offset_s = clock_offset_s
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.period = 1.0 / truth_hz
        self.next_truth = 0.0
        self.seq = 0
        self.errors = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="json-physics", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        import socket

        from rover_common.zenoh_session import encode

        phys, sock = self.phys, self.sock
        while not self.stop.is_set():
            try:
                data, addr = sock.recvfrom(512)
            except (socket.timeout, OSError):
                continue
            frame = parse_servo_packet(data)
            if frame is None:
                phys.rejected += 1
                continue
            try:
                sock.sendto(phys.on_frame(frame), addr)
            except OSError:
                self.errors += 1
            t = phys.t_s
            if t + 1e-9 >= self.next_truth:
                self.next_truth = max(self.next_truth + self.period, t)
                self.seq += 1
                t += self.clock_offset_s
                try:
                    if self.publish is not None:
                        # `pose_time_offset` shifts the pose stream's stamps only
                        self.publish(encode(phys.truth_payload(
                            self.seq, t + phys.effects.pose_lag_s)))
                    if self.truth_log is not None:
                        st, u = phys.body.state, phys.body.u
                        self.truth_log.write(t, st[IX], st[IY], st[IPSI], u[0], u[1], vx=st[IVX],
                                             vy=st[IVY], yaw_rate=st[IR], wheel_speed=st[6],
                                             steer_rad=st[7])
                except Exception:  # zenoh or disk trouble must not stop the vehicle
                    self.errors += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


class SetupError(Exception):
    """A truth output that cannot be opened (the message names it)."""


def open_truth_outputs(args, instance: int):
    """The truth outputs both physics shells share: the Zenoh truth publisher (default: listen
    on 7447+10N, like rover-sitl) and the optional `--truth-log` pose log.
    Returns (session, publisher, description, log writer); SetupError names what failed."""
    from rover_common import zenoh_session as zs

    session = pub = None
    zdesc = "off"
    if not args.no_zenoh:
        ep = zs.endpoints_from_args(args)
        if not ep.listen and not ep.connect:
            ep = zs.ZenohEndpoints(listen=(f"tcp/127.0.0.1:{7447 + 10 * instance}",), mode=ep.mode)
        try:
            import zenoh
            session = zs.open_session(ep)
            pub = session.declare_publisher(zs.truth_key(args.name),
                                            congestion_control=zenoh.CongestionControl.BLOCK,
                                            express=True)
        except Exception as e:
            raise SetupError(f"cannot open zenoh session {ep}: {e}") from None
        zdesc = ",".join(["listen=" + zs.normalize_endpoint(e) for e in ep.listen]
                         + ["connect=" + zs.normalize_endpoint(e) for e in ep.connect])
    log = None
    if args.truth_log:
        from rover_common.pose_log import PoseLogWriter
        try:
            log = PoseLogWriter(args.truth_log, "pwm", ("vx", "vy", "yaw_rate", "wheel_speed",
                                                        "steer_rad"))
        except OSError as e:
            if session is not None:
                session.close()
            raise SetupError(f"cannot write --truth-log {args.truth_log}: {e}") from None
    return session, pub, zdesc, log


def main(argv: list[str] | None = None) -> int:
    import signal
    import sys
    import threading

    from rover_common import zenoh_session as zs
    from rover_common.config import ConfigError
    from rover_model.effects import load_effects
    from rover_model.vehicle import load_vehicle

    args = build_parser().parse_args(argv)

    def fail(msg: str) -> int:
        print(f"rover-json-physics: error: {msg}", file=sys.stderr, flush=True)
        return 2

    try:
        vehicle = load_vehicle(args.vehicle)
        effects = load_effects(args.effects)
    except (ConfigError, OSError) as e:
        return fail(str(e))
    port = 9002 + 10 * args.instance if args.port is None else args.port
    phys = JsonPhysics(vehicle, effects, ChannelMap(args.steer_servo - 1, args.throttle_servo - 1))
    try:
        session, pub, zdesc, log = open_truth_outputs(args, args.instance)
    except SetupError as e:
        return fail(str(e))
    try:
        server = PhysicsServer(phys, port, args.truth_hz, pub.put if pub else None, log,
                               args.clock_offset_s)
    except OSError as e:
        return fail(f"cannot bind UDP 127.0.0.1:{port}: {e}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"rover-json-physics ready name={args.name} udp=127.0.0.1:{port} zenoh={zdesc} "
          f"truth_key={zs.truth_key(args.name)} steer_servo={args.steer_servo} "
          f"throttle_servo={args.throttle_servo}", flush=True)
    server.start()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        server.close()
        print(f"rover-json-physics summary frames={phys.frames} repeated={phys.repeated} "
              f"lost={phys.lost} resets={phys.resets} rejected={phys.rejected} "
              f"truth={server.seq} errors={server.errors} t={phys.t_s:.3f}", flush=True)
        if log is not None:
            log.close()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
