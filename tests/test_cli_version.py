"""Every program answers --version with the installed package version; `rover-gcs bench --help`
lists the benchmarks; `rover-gcs results` renders a page from --json files."""
from __future__ import annotations

import json

import pytest

from rover_common.version import package_version


def test_versions(capsys):
    from gcs.cli import main as gcs_main
    from mocap_bridge.main import main as bridge_main
    from sitl_rover.main import main as sitl_main

    v = package_version()
    assert v != "unknown"
    assert gcs_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"rover-gcs {v}"
    for prog, main in (("rover-sitl", sitl_main), ("mocap-bridge", bridge_main)):
        with pytest.raises(SystemExit) as e:
            main(["--version"])
        assert e.value.code == 0 and capsys.readouterr().out.strip() == f"{prog} {v}"


def test_bench_help_lists_every_benchmark(capsys):
    from gcs.cli import BENCHES, main

    assert main(["bench", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: rover-gcs bench NAME")
    assert all(f"  {name} " in out for name in BENCHES)


def test_results_page_from_json(tmp_path, capsys):
    from gcs.cli import main

    d = tmp_path / "res"
    d.mkdir()
    (d / "sysid.json").write_text(json.dumps({"elapsed_s": 12.5, "params": {"K_delta": {"err_pct": 0.7}}}))
    (d / "speed.json").write_text(json.dumps({
        "filters": {"ekf": {"us_per_step": 8.0, "us_per_trial_step_batched": 0.7, "i": 1}},
        "reference": {"filterpy_ekf_us_per_step": 31.0}, "ratios": {"filterpy_over_ekf": 3.9},
        "targets": {"ekf_3x_faster_than_filterpy": True}}))
    (d / "dart_same_day.json").write_text(json.dumps({"pairs": [{"ident": "free", "shrink_pct": 42.0}]}))
    (d / "dart.json").write_text(json.dumps({"pairs": [{"ident": "free", "shrink_pct": 22.0}]}))
    (d / "sysid.stamp.json").write_text(json.dumps({"commit": "0123456789abcdef", "dirty": True,
                                                   "utc": "2026-01-01 00:00 UTC", "load_average": [1.5]}))
    out = tmp_path / "RESULTS.md"
    assert main(["results", "--from", str(d), "-o", str(out)]) == 0
    page = out.read_text()
    assert page.startswith("# Results") and "Commit `" in page and "load average" in page
    assert page.index("## speed") < page.index("## sysid")      # in the benchmarks' order
    assert "| `params.K_delta.err_pct` | 0.7 |" in page and "filterpy_over_ekf`: 3.9" in page
    # a run named apart from its benchmark sits after it and names the benchmark's command
    assert page.index("## dart:") < page.index("## dart_same_day: the same benchmark on two free-driving runs")
    assert "`rover-gcs bench dart --logs ../shared/data/real/dart/91_free" in page
    assert "Ran 2026-01-01 00:00 UTC on commit `0123456789ab` (with uncommitted changes)" in page
    assert "Not in this run: observers" in page
    assert main(["results", "--from", str(tmp_path / "nope")]) == 2
