"""`rover-gcs bench tracking` end to end on a short path (JSON of contracts section 8, plots)."""
import json

import pytest

from gcs.cli import main


@pytest.mark.heavy
def test_bench_tracking_short(tmp_path, capsys):
    pytest.importorskip("filters.registry")
    out = tmp_path / "bench.json"
    plots = tmp_path / "plots"
    rc = main(["bench", "tracking", "--trials", "1", "--path",
               "sine:amplitude=0.5,wavelength=6,length=6", "--filters", "ekf,ekf_b_adp",
               "--controllers", "pure_pursuit_ld0.5,stanley", "--duration", "25",
               "--plots", str(plots), "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table 6.1" in text and "findings check" in text and "thesis" in text
    d = json.loads(out.read_text())
    assert set(d) >= {"controller_sweep", "framework", "improper_q", "elapsed_s"}
    row = d["controller_sweep"][0]
    assert set(row) >= {"controller", "param", "rmse_lateral", "rmse_orientation"}
    assert any(r["controller"] == "stanley" and r["param"] == 1.0 and
               r["thesis_rmse_lateral"] == pytest.approx(0.104) for r in d["controller_sweep"])
    for part in ("framework", "improper_q"):
        for c in ("pure_pursuit_ld0.5", "stanley"):
            for dist in ("gaussian", "outliers", "packet_loss"):
                for f in ("ekf", "ekf_b_adp"):
                    cell = d[part][c][dist][f]
                    assert 0 <= cell["rmse_lateral"] < 0.5
                    assert cell["rmse_orientation"] >= 0
    names = {p.name for p in plots.iterdir()}
    assert {"fig3_4_rc_maps.png", "fig6_5_rmse_stanley.png", "fig6_7_rmse_improper_q.png",
            "fig6_6_controllers_outliers.png"} <= names
    assert d["findings"] and all("holds" in f for f in d["findings"])


def test_bench_tracking_rejects_bad_args(tmp_path, capsys):
    assert main(["bench", "tracking", "--trials", "0", "--no-plots"]) == 2
    assert main(["bench", "tracking", "--controllers", "mpc", "--no-plots",
                 "--skip", "sweep,grid,improper"]) == 2
    assert "unknown controller" in capsys.readouterr().err


def test_ignored_frame_statistics():
    import numpy as np

    from gcs.bench.tracking import _ignored_frac, _ignored_longest_s

    w = np.array([[1, 0, 0, np.nan, 0, 1, 0, 0, 1], [1] * 9], float)
    assert _ignored_longest_s(w, 0.1) == pytest.approx(0.15)  # 3 frames across the gap, 0
    assert _ignored_frac(w) == pytest.approx(5 / 17)
    assert _ignored_frac(np.full((2, 3), np.nan)) is None
