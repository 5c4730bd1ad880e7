"""Pose log (contracts section 5): round trip, tolerance of NaN/duplicates, precise errors."""
from __future__ import annotations

import numpy as np
import pytest

from rover_common.pose_log import LogFormatError, PoseLogWriter, read_pose_log, write_pose_log


def test_round_trip_and_extra_columns(tmp_path):
    t = np.array([0.0, 0.1, 0.1, 0.3])
    pose = np.array([[0, 0, 0], [0.1, 0.0, 0.01], [0.1, 0.0, 0.01], [np.nan, np.nan, np.nan]])
    u = np.array([[1500, 1600]] * 4, float)
    p = write_pose_log(tmp_path / "a.csv", t, pose, u, extra={"valid": np.array([1, 1, 1, 0])})
    log = read_pose_log(p)
    assert len(log) == 4 and log.units == "pwm"
    np.testing.assert_array_equal(log.t, t)
    assert np.isnan(log.x[3])
    np.testing.assert_array_equal(log.extra["valid"], [1, 1, 1, 0])


def test_normalized_commands(tmp_path):
    f = tmp_path / "n.csv"
    f.write_text("t,x,y,yaw,steer_cmd,throttle_cmd\n0,0,0,0,0.1,0.2\n")
    assert read_pose_log(f).units == "normalized"


@pytest.mark.parametrize("text,match", [
    ("t,x,y,yaw,steer_pwm,throttle_pwm\n0,0,0,0,1500,1500\n0.1,0,zz,0,1500,1500\n",
     r"b.csv:3: column 3 \(y\): not a number"),
    ("t,x,y,steer_pwm,throttle_pwm\n0,0,0,1500,1500\n", "lacks column 'yaw'"),
    ("t,x,y,yaw\n0,0,0,0\n", "steer_pwm"),
    ("t,x,y,yaw,steer_pwm,throttle_pwm\n0,0,0,0,1500\n", r"b.csv:2: expected 6 columns"),
    ("t,x,y,yaw,steer_pwm,throttle_pwm\n1,0,0,0,1500,1500\n0.5,0,0,0,1500,1500\n",
     r"b.csv:3: column 1 \(t\): time goes backwards"),
    ("", "empty file"),
])
def test_malformed_logs_name_file_line_column(tmp_path, text, match):
    f = tmp_path / "b.csv"
    f.write_text(text)
    with pytest.raises(LogFormatError, match=match):
        read_pose_log(f)


def test_writer_flushes_each_row(tmp_path):
    f = tmp_path / "w.csv"
    w = PoseLogWriter(f)
    w.write(0.0, 1.0, 2.0, 0.5, 1500, 1600)
    # readable before close: a crash loses nothing already written
    assert read_pose_log(f).x[0] == 1.0
    w.close()
