"""Live no-effect control: the SITL runs the nominal model (no hidden effect), the GCS tracks a
path; `rover-gcs diagnose` on the run's contract pose log must select nothing the run does not
have. The pose log's command columns are the command in effect at each mocap stamp (what the GCS
sent), so they never lag the servo the SITL applies (its truth log), they lead it by the
transport delay. That delay is real (a few ms of wall time are `LIVE_DRILL_SPEEDUP` times as
long in vehicle time), so the one effect the diagnosis may find is a latency no longer than the
transport delay measured from the truth log."""
import numpy as np
import pytest

from rover_common.pose_log import read_pose_log

pytestmark = [pytest.mark.e2e, pytest.mark.integration, pytest.mark.alone]


def _best_shift(log, truth, shifts):
    """Shift s (s) for which log.steer(t) is closest to truth.steer(t + s) (ZOH lookup, least
    mean absolute difference), and the share of rows where the two are equal at that shift."""
    m = log.t > log.t[0] + 5.0
    mae, agree = [], []
    for s in shifts:
        i = np.clip(np.searchsorted(truth.t, log.t[m] + s + 1e-9, side="right") - 1, 0, len(truth.t) - 1)
        d = np.abs(log.steer[m] - truth.steer[i])
        mae.append(np.mean(d))
        agree.append(np.mean(d < 0.5))
    k = int(np.argmin(mae))
    return shifts[k], agree[k]


def test_live_control_selects_nothing_beyond_the_transport_delay(live_drills):
    _, run, d = live_drills["control"]
    log = read_pose_log(run / "pose_log.csv")
    truth = read_pose_log(run / "sitl_truth_log.csv")
    step_s = 0.025
    shift, agree = _best_shift(log, truth, np.round(np.arange(-0.1, 0.151, step_s), 3))
    assert 0.0 <= shift <= 0.125 and agree > 0.6, (shift, agree)
    # a ZOH lookup sees the new servo only from the first truth row after it changed, so the
    # best shift is at least the transport delay (to within the shift grid)
    transport_max_s = shift + step_s
    found = [(c["effect"], c["params"], c["shrink_pct"], c["removed_xy"]) for c in d["candidates"]]
    for s in d["selected"]:
        assert s["effect"] == "latency" and s["params"]["delay_s"] <= transport_max_s, (
            s, shift, transport_max_s, found)
