"""The loop closes: a log with a withheld effect -> `sysid --write-profile` -> `diagnose
--write-effects` -> the model run with those files (`simulate --vehicle --effects`) on the same
commands -> `diagnose --with-effects` of that log, and of the original one, leaves nothing.
Also: the written files load in every command that takes them (round trips, unit tier)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gcs.cli import main as gcs_main
from gcs.diagnose import synth
from rover_common.pose_log import read_pose_log, write_pose_log
from rover_model.effects import NO_EFFECTS, dump_effects, load_effects
from rover_model.vehicle import dump_vehicle, load_vehicle

P = load_vehicle()


def test_dumped_profiles_and_effects_load_back_exactly(tmp_path):
    for name in ("dcsc_rover", "dart_jetracer"):
        v = load_vehicle(name).replace(C_alpha=3.1415926535897931, tau_delta=1e-5)
        f = tmp_path / f"{name}.yaml"
        f.write_text(dump_vehicle(v, "a header\nof two lines"))
        assert load_vehicle(f) == v
    for eff in (NO_EFFECTS, NO_EFFECTS.replace(delay_s=0.1234567890123, left_m=-0.01, rate_per_s=1e-5),
                NO_EFFECTS.replace(**{f: 0.01 for f in ("offset_rad", "deadband_us", "rate_per_s")})):
        f = tmp_path / "e.yaml"
        f.write_text(dump_effects(eff, "header"))
        assert load_effects(f) == eff


def test_write_options_fail_with_one_line_on_an_unwritable_path(tmp_path, capsys):
    s = synth.generate(P, NO_EFFECTS, 8.0, np.random.default_rng(3), nominal_spread=0.0)
    log = write_pose_log(tmp_path / "a.csv", s.t, s.pose, s.u)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = gcs_main(["sysid", str(log), "--max-nfev", "1", "--write-profile", str(blocker / "p.yaml")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("rover-gcs sysid: cannot write") and "Traceback" not in "".join(err)


def _diagnose(tmp_path, name, log, *extra):
    # one process: the pool's equality with the serial path is test_diagnose_core's, and here
    # its workers' start-up would be half the CPU
    out = tmp_path / f"{name}.json"
    rc = gcs_main(["diagnose", str(log), "--effects", "latency,steering_offset", "--quiet", "--jobs", "1",
                   "--json", str(out), *map(str, extra)])
    assert rc == 0
    return json.loads(out.read_text())


@pytest.mark.heavy
@pytest.mark.integration
def test_profile_and_effects_written_from_a_log_leave_nothing_to_explain(tmp_path):
    s = synth.generate(P, NO_EFFECTS.replace(offset_rad=0.05), 30.0, np.random.default_rng(21), nominal_spread=0.1)
    l0 = write_pose_log(tmp_path / "L0.csv", s.t, s.pose, s.u)
    prof, effs = tmp_path / "P1.yaml", tmp_path / "E1.yaml"
    assert gcs_main(["sysid", str(l0), "--max-nfev", "10", "--write-profile", str(prof)]) == 0
    assert load_vehicle(prof).name == "P1"
    d0 = _diagnose(tmp_path, "d0", l0, "--vehicle", prof, "--write-effects", effs)
    assert [x["effect"] for x in d0["selected"]] == ["steering_offset"]
    assert load_effects(effs).offset_rad == pytest.approx(0.05, rel=0.2)
    # the model with those files, on the same commands
    assert gcs_main(["simulate", str(l0), "-o", str(tmp_path / "S1.csv"), "--vehicle", str(prof),
                     "--effects", str(effs)]) == 0
    with open(tmp_path / "S1.csv", newline="") as fh:
        pose = np.array([[float(r[k]) for k in ("x", "y", "yaw")] for r in csv.DictReader(fh)])
    orig = read_pose_log(l0)
    l1 = write_pose_log(tmp_path / "L1.csv", orig.t, pose, orig.u)
    for name, log in (("d1", l1), ("d0b", l0)):
        d = _diagnose(tmp_path, name, log, "--vehicle", prof, "--with-effects", effs)
        assert d["selected"] == [] and d["unexplained"]["nothing_left"], name
        assert d["fixed_effects"]["steering_offset"]["offset_rad"] == pytest.approx(load_effects(effs).offset_rad)
        assert any(x.startswith("Nothing left") for x in d["sentences"])
    # the original log left a gap well above the noise floor before the effects were added
    assert d0["baseline"]["gap_xy"] > 5 * d0["baseline"]["kstep_floor_xy"]


def test_diagnose_write_effects_fails_with_one_line_on_an_unwritable_path(tmp_path, capsys):
    s = synth.generate(P, NO_EFFECTS, 8.0, np.random.default_rng(3), nominal_spread=0.0)
    log = write_pose_log(tmp_path / "a.csv", s.t, s.pose, s.u)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert gcs_main(["diagnose", str(log), "--write-effects", str(blocker / "e.yaml"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diagnose:")
    assert gcs_main(["diagnose", str(log), "--with-effects", str(tmp_path / "none.yaml"), "--quiet"]) == 2
