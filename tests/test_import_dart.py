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
