"""The JSON physics backend's pure core (sitl_rover.json_physics): packets, the state line,
lockstep frame handling. Sub-second; no firmware needed."""
from __future__ import annotations

import json
import math
import struct

import pytest

from sitl_rover.json_physics import (GRAVITY_MSS, MAGIC_16, MAGIC_32, ChannelMap, JsonPhysics,
                                     channel_map, fdm_line, parse_servo_packet)


def packet(count: int, steer: int = 1500, thr: int = 1500, rate: int = 400, n: int = 16) -> bytes:
    pwm = [0] * n
    pwm[0], pwm[2] = steer, thr
    return struct.pack(f"<HHI{n}H", MAGIC_16 if n == 16 else MAGIC_32, rate, count, *pwm)


def test_parse_16_and_32_channels_and_reject_garbage():
    f = parse_servo_packet(packet(7, 1600, 1700))
    assert (f.frame_rate_hz, f.frame_count, f.pwm[0], f.pwm[2], len(f.pwm)) == (400, 7, 1600, 1700, 16)
    assert len(parse_servo_packet(packet(1, n=32)).pwm) == 32
    assert parse_servo_packet(b"") is None
    assert parse_servo_packet(b"\x00" * 40) is None
    assert parse_servo_packet(packet(1)[:-2]) is None


def test_channel_map_follows_servo_functions():
    assert channel_map({1: 26, 3: 70}) == ChannelMap(0, 2)
    assert channel_map({2: 70, 5: 26}) == ChannelMap(4, 1)
    assert channel_map({}) == ChannelMap(0, 2)


def test_state_line_is_compact_json_the_firmware_parses():
    line = fdm_line(1.25, (1.0, 2.0, 0.0, 0.5, 0.0, 0.1, 0.0, 0.0), (0.0, 0.0))
    assert line.startswith(b"\n") and line.endswith(b"\n")
    assert b" " not in line and b": " not in line        # its scanner needs compact JSON
    d = json.loads(line)
    assert d["position"] == [2.0, 1.0, 0.0]                # NED: north = y, east = x
    assert d["velocity"][1] == pytest.approx(0.5)          # facing east: vx is east
    assert d["attitude"][2] == pytest.approx(math.pi / 2)  # yaw_ned = pi/2 - psi
    assert d["imu"]["gyro"][2] == pytest.approx(-0.1)      # CCW (ENU) is negative about down
    assert d["imu"]["accel_body"] == [0.0, 0.0, -GRAVITY_MSS]


def test_lockstep_repeated_lost_and_reset_frames(vehicle):
    ph = JsonPhysics(vehicle)
    r1 = ph.on_frame(parse_servo_packet(packet(1, thr=1700)))
    t1 = ph.t_s
    assert t1 == pytest.approx(1 / 400)
    assert ph.on_frame(parse_servo_packet(packet(1, thr=1700))) == r1   # our reply was lost
    assert ph.t_s == t1 and ph.repeated == 1
    ph.on_frame(parse_servo_packet(packet(4, thr=1700)))                 # 2 frames never answered
    assert ph.t_s == pytest.approx(4 / 400) and ph.lost == 2
    for k in range(5, 400):
        ph.on_frame(parse_servo_packet(packet(k, thr=1700)))
    assert ph.body.state[3] > 0.05                                        # it drives forward
    t_before = ph.t_s
    ph.on_frame(parse_servo_packet(packet(0)))                            # firmware restarted
    assert ph.resets == 1 and ph.body.state[0] == 0.0
    assert ph.t_s > t_before                                              # time never goes back


def test_accelerometer_sees_the_speed_change(vehicle):
    ph = JsonPhysics(vehicle, x0=(0.0, 0.0, math.pi / 2, 0, 0, 0, 0, 0))   # facing north
    for k in range(1, 41):
        line = ph.on_frame(parse_servo_packet(packet(k, thr=1900)))
    d = json.loads(line)
    assert d["imu"]["accel_body"][0] > 0.05            # speeding up: forward specific force
    assert d["velocity"][0] > 0 and abs(d["velocity"][1]) < 1e-9
    assert d["imu"]["accel_body"][2] == pytest.approx(-GRAVITY_MSS)
