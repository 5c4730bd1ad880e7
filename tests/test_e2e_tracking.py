"""End to end: rover-sitl + mocap-bridge + rover-gcs run on loopback (real processes).

Tracking with outliers over UDP against the offline framework (gcs/closed_loop.py) with the same
settings; the tlog read back with pymavlink; speedup 1 and 10 agree on a short run."""
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from gcs.live.harness import Stack, frame_stall_s  # noqa: E402
from gcs.live.mavlink_client import RC_IGNORE, read_tlog  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.integration, pytest.mark.alone]

PATH = "sine:amplitude=1,wavelength=8,length=32"
FILTER = "ekf_aqr"
SPEEDUP = float(os.environ.get("E2E_SPEEDUP", "5"))
"""Sim seconds per wall second of the tracking run: a stall of the machine is this many times as
long in vehicle time (`MAX_STALL_S`), and at 10x a shared VM's stalls of tens of ms of wall time
exceed it even with nothing beside the run."""


def offline_lateral_rmse(duration_s: float, filt: str, n: int = 8) -> np.ndarray:
    from gcs.bench.tracking import make_observer
    from gcs.closed_loop import TrialGroup, run_closed_loop
    from gcs.paths import make_path
    from mocap_bridge.disturbances import load_disturbance
    from rover_model.vehicle import load_vehicle

    res = run_closed_loop(make_path(PATH), [TrialGroup("stanley", n, disturbance=load_disturbance("outliers"))],
                          load_vehicle("dcsc_rover"), observer=make_observer(filt, 1e-3, "dcsc_rover"),
                          rng=np.random.default_rng(3), max_duration_s=duration_s)
    return np.sqrt(np.nanmean(res.lateral_m ** 2, axis=1))


MAX_STALL_S = 0.5
"""A run in which frames reached the GCS more than this (vehicle time) late was starved by the
machine (other jobs on 2 cores at 10x real time): it is repeated once, and reported."""


def run_trial(tmp_path, speedup, preset, duration_s, tries=2):
    for i in range(tries):
        with Stack(tmp_path / f"try{i}", speedup=speedup, transport="udp", path=PATH) as st:
            st.start_sitl()
            st.start_gcs(filter=FILTER, duration_s=duration_s)
            st.start_bridge(preset)
            code = st.wait_gcs(90)
            s = st.gcs_summary()
        stall = frame_stall_s(s["run_log"], speedup)
        print(f"speedup {speedup:g} try {i}: longest frame stall {stall:.2f} s vehicle time")
        if stall <= MAX_STALL_S:
            break
    return code, s, stall


def test_tracking_outliers_udp_matches_offline_and_tlog(tmp_path):
    dur = 0.0      # the whole path (about 92 s at 0.4 m/s): less variance than a part of it
    code, s, stall = run_trial(tmp_path, SPEEDUP, "outliers", dur)
    assert code == 0, s.get("exit_reason")
    assert stall <= MAX_STALL_S, f"machine too loaded: frames {stall:.2f} s late at speedup {SPEEDUP:g}"
    assert s["exit_reason"] == "end of path"
    # a loaded machine can starve the bridge at speedup 10 (a real sim-time mocap gap: the GCS
    # holds, then resumes); allow a little of that, not more
    assert s["hold_share"] < 0.05, s["safety_events"]
    assert 85 < s["duration_s"] < 110
    off = offline_lateral_rmse(120.0, FILTER)
    print(f"live lateral RMSE {s['rmse_lateral']:.4f} m, offline {off.mean():.4f} m (trials {off.round(4)}); "
          f"estimate RMSE {s['rmse_estimate_xy']:.4f} m")
    assert s["rmse_lateral"] <= 1.5 * off.mean(), (s["rmse_lateral"], off)
    assert s["rmse_estimate_xy"] < 0.10, s["rmse_estimate_xy"]
    assert s["progress_m"] > s["path_length_m"] - 0.5    # Stanley ends when its front-axle point does
    # tlog: pymavlink reads it back; it holds our overrides (sysid 255, ch1/ch3 driven, rest ignored),
    # the release (0) and the vehicle's own messages
    msgs = read_tlog(s["tlog"])
    ov = [m for m in msgs if m.get_type() == "RC_CHANNELS_OVERRIDE"]
    assert len(ov) == s["rc_overrides_sent"]
    assert all(m.get_srcSystem() == 255 for m in ov)
    driven = [m for m in ov if m.chan1_raw not in (0, RC_IGNORE)]
    assert len(driven) > 0.8 * len(ov)
    assert all(m.chan2_raw == RC_IGNORE and m.chan8_raw == RC_IGNORE for m in ov)
    assert len({m.chan1_raw for m in driven}) > 10     # the steering actually varies
    assert ov[-1].chan1_raw == 0 and ov[-1].chan3_raw == 0
    # pymavlink's own command-line tool reads it too
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    dump = shutil.which("mavlogdump.py") or str(Path(sys.executable).parent / "mavlogdump.py")
    r = subprocess.run([sys.executable, dump, "--types", "RC_CHANNELS_OVERRIDE", s["tlog"]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.count("RC_CHANNELS_OVERRIDE") == len(ov)
    from_vehicle = {m.get_type() for m in msgs if m.get_srcSystem() == 1}
    assert {"HEARTBEAT", "PARAM_VALUE", "COMMAND_ACK", "SERVO_OUTPUT_RAW"} <= from_vehicle
    # the contract pose log is readable by the core reader and carries SERVO outputs
    from rover_common.pose_log import read_pose_log

    pl = read_pose_log(s["pose_log"])
    assert len(pl) == s["mocap_frames"] and np.nanmax(pl.throttle) > 1550


def test_speedup_1_and_10_agree(tmp_path):
    dur = 8.0
    out = {}
    for k in (10, 1):
        code, out[k], stall = run_trial(tmp_path / f"k{k}", k, "clean", dur)
        assert code == 0
        assert stall <= MAX_STALL_S, f"machine too loaded: frames {stall:.2f} s late at speedup {k}"
    a, b = out[1]["rmse_lateral"], out[10]["rmse_lateral"]
    pa, pb = out[1]["progress_m"], out[10]["progress_m"]
    print(f"speedup 1: lateral {a:.4f} m, progress {pa:.2f} m; speedup 10: lateral {b:.4f} m, progress {pb:.2f} m")
    # 20 %, or 3 mm where both runs track to a few millimetres: there the difference is which
    # control tick meets which mocap frame (a clean stream; loopback transport takes 10x more
    # sim time at speedup 10)
    assert abs(a - b) <= max(0.2 * max(a, b), 0.003)
    assert abs(pa - pb) <= 0.2 * max(pa, pb)
