"""`rover-gcs import dart`: the shared DART logs become valid contract pose logs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from rover_common.pose_log import LogFormatError, read_pose_log
from rover_model.vehicle import load_vehicle

DART_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "dart"
FILES = sorted(DART_DIR.glob("*.csv")) if DART_DIR.is_dir() else []


@pytest.mark.skipif(not FILES, reason="shared DART data not present")
def test_import_produces_valid_log(tmp_path):
    src = min(FILES, key=lambda p: p.stat().st_size)
    out = tmp_path / "dart.csv"
    assert main(["import", "dart", str(src), "-o", str(out)]) == 0
    log = read_pose_log(out)
    assert log.units == "normalized"
    assert len(log) > 5000
    assert log.t[0] == 0.0 and np.all(np.diff(log.t) >= 0)
    assert np.isclose(np.median(np.diff(log.t)), 0.01, rtol=0.05)   # 100 Hz Vicon
    assert np.all(np.isfinite(log.pose))
    assert log.steer.min() >= -1 and log.steer.max() <= 1
    assert log.throttle.min() >= 0 and log.throttle.max() <= 1
    assert "encoder_speed" in log.extra
    assert "MIT License" in out.read_text().splitlines()[1]
    assert load_vehicle("dart_jetracer").input_units == log.units


def test_malformed_dart_names_line_and_column(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("elapsed time sensors,safety_value,throttle,steering,vicon time,vicon x,"
                   "vicon y,vicon yaw\n0,1,0.2,0.1,100.0,1.0,2.0,0.1\n0,1,0.2,oops,100.01,1.0,2.0,0.1\n")
    with pytest.raises(LogFormatError, match=r"bad.csv:3: column 4 \(steering\)"):
        from gcs.importers import dart_to_pose_log
        dart_to_pose_log(bad, tmp_path / "o.csv")
    assert main(["import", "dart", str(bad), "-o", str(tmp_path / "o.csv")]) == 2


def test_import_reports_how_far_the_onboard_streams_lag_the_pose(tmp_path, capsys):
    # a 40-s drive whose IMU column is the pose's yaw rate 60 ms late, at every row, and whose
    # encoder column is constant (no correlation: a reason, not a number)
    t = np.arange(0, 40, 0.01)
    r = lambda tt: 0.8 * np.sin(0.9 * tt) + 0.3 * np.sin(2.3 * tt + 1.0)
    yaw = 0.8 / 0.9 * (1 - np.cos(0.9 * t)) + 0.3 / 2.3 * (np.cos(1.0) - np.cos(2.3 * t + 1.0))
    x, y = np.cumsum(np.cos(yaw)) * 0.01, np.cumsum(np.sin(yaw)) * 0.01
    src = tmp_path / "drive.csv"
    with src.open("w") as fh:
        fh.write("elapsed time sensors,vel encoder,W (IMU),safety_value,throttle,steering,vicon time,"
                 "vicon x,vicon y,vicon yaw\n")
        for i in range(t.size):
            fh.write(f"{t[i]:.2f},1.0,{r(t[i] - 0.06):.6f},1,0.3,0.1,{1e9 + t[i]:.3f},{x[i]:.6f},{y[i]:.6f},"
                     f"{np.angle(np.exp(1j * yaw[i])):.6f}\n")
    from gcs.importers import dart_to_pose_log
    lags = dart_to_pose_log(src, tmp_path / "o.csv")["stream_lags"]
    imu = lags["imu_yaw_rate"]
    assert imu["lo_s"] <= 0.06 <= imu["hi_s"] and abs(imu["lag_s"] - 0.06) < 0.005
    assert "constant" in lags["encoder_speed"]["error"]
    assert main(["import", "dart", str(src), "-o", str(tmp_path / "o2.csv")]) == 0
    out = capsys.readouterr().out
    assert "imu_yaw_rate 60 ms" in out and "encoder_speed: not estimated" in out
    # one speed throughout: the point and the heading offset cannot be told apart
    assert "the pose point: not estimated (the yaw rate does not vary independently of the speed" in out
    # one throttle and one speed throughout: the drive's terms cannot be told apart either
    assert "the drive (from the poses and commands): not estimated (" in out


@pytest.mark.skipif(not FILES, reason="shared DART data not present")
def test_import_of_the_shared_free_log_prints_its_drive(tmp_path, capsys):
    src = next(DART_DIR.glob("91_free_driving_*.csv"))
    assert main(["import", "dart", str(src), "-o", str(tmp_path / "o.csv"), "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("the drive (from the poses and commands): "))
    assert "throttle dead band 0." in line and " ms, motor gain " in line and "95 % intervals" in line
    import json
    d = json.loads((tmp_path / "s.json").read_text())["drive_force"]
    assert d["deadband_lo"] <= d["deadband"] <= d["deadband_hi"] and d["n_logs"] == 1


def test_the_second_free_run_is_the_copy_its_readme_names():
    import hashlib
    import re
    from pathlib import Path

    from gcs.importers import dart_pose_log

    d = Path(__file__).resolve().parents[1] / "data" / "dart"
    csv_path = next(d.glob("*.csv"))
    want = re.search(r"SHA-256\s+`([0-9a-f]{64})`", (d / "README.md").read_text()).group(1)
    assert hashlib.sha256(csv_path.read_bytes()).hexdigest() == want
    assert "Copyright (c) 2024 Lorenzo Lyons" in (d / "LICENSE").read_text()
    lg = dart_pose_log(csv_path)
    assert len(lg) == 10452 and lg.t[-1] > 100


def test_a_measured_drive_becomes_catalogue_entries_and_is_not_tried_where_it_may_not_be():
    from gcs.diagnose.cli import measured_drive
    from gcs.importers import drive_effects
    from rover_model.effects import effects_from_mapping
    from rover_model.vehicle import load_vehicle

    d = {"deadband": 0.17, "lag_s": 0.0, "gain_n": 30.0, "v_free_mps": None, "coulomb_n": -0.2,
         "coefficients": {"viscous_n_s_per_m": 1.6}}
    eff = drive_effects(d)
    # no fall-off is the entry off, a negative friction its bound; the entries load as effects
    assert eff["drivetrain"] == {"lag_s": 0.0, "v_free_mps": 0.0} and eff["rolling_friction"] == {"force_n": 0.0}
    assert effects_from_mapping(eff).active() == ("throttle_deadband", "motor_force", "viscous_friction")
    assert drive_effects({"error": "the dead band needs coasting at speed: 0.22 s"}) is None
    dart, pwm = load_vehicle("dart_jetracer"), load_vehicle("dcsc_rover")
    # PWM logs: not this measurement's; a held drive: the user's; neither reads a log
    assert measured_drive([], pwm, set()) == ({}, None)
    assert measured_drive([], dart, {"throttle_deadband"})[1] == "not tried: --with-effects holds throttle_deadband"
