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


def test_join_logs_puts_a_record_gap_between_runs():
    import numpy as np

    from rover_common.pose_log import JOIN_GAP_S, PoseLog, join_logs
    from gcs.diagnose.data import prepare

    def run(n, t0, x0, thr):
        t = t0 + 0.01 * np.arange(n)
        return PoseLog(t, x0 + 0.01 * np.arange(n), np.zeros(n), np.zeros(n), np.full(n, 1500.0),
                       np.full(n, thr), "pwm", {"q": np.ones(n)}, f"run{x0}")

    a, b = run(800, 5.0, 0.0, 1600.0), run(600, 100.0, 50.0, 1500.0)
    j = join_logs([a, b])
    assert j.t.size == 1400 and j.source == "run0.0 + run50.0" and set(j.extra) == {"q"}
    assert j.t[800] - j.t[799] == pytest.approx(JOIN_GAP_S)
    assert np.all(np.diff(j.t) > 0)
    assert join_logs([a]) is a
    with pytest.raises(ValueError, match="different command units"):
        join_logs([a, PoseLog(b.t, b.x, b.y, b.yaw, b.steer, b.throttle, "normalized")])
    # to the tools the seam is a record gap: no pose, state or known command across it
    g = prepare(j.t, j.pose, j.u, "pwm")
    seam = (g.t > j.t[799] - j.t[0] + 0.5) & (g.t < j.t[800] - j.t[0] - 0.5)
    assert seam.sum() > 100
    assert np.isnan(g.pose[seam]).all() and np.isnan(g.est[seam]).all() and not g.u_known[seam].any()
