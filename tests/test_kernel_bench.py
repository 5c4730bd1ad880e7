"""`rover-gcs bench kernel` runs end to end (tiny budgets) and `rover_common.progress`."""
from __future__ import annotations

import io
import json

from gcs.cli import main
from rover_common.progress import Progress, target_line


def test_bench_kernel_smoke(tmp_path, capsys):
    out = tmp_path / "k.json"
    rc = main(["bench", "kernel", "--sizes", "1,3", "--repeats", "1", "--budget-s", "0.002",
               "--no-compile", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr()
    assert "batched 3" in text.out and "scalar (SITL)" in text.out
    assert "target met" in text.out or "target NOT met" in text.out
    assert "[6/6]" in text.err  # progress on stderr
    res = json.loads(out.read_text())
    assert set(res["rows"]) == {"batched_1", "batched_3", "scalar"}
    assert all(r["numpy_ns"] > 0 and r["compiled_ns"] > 0 for r in res["rows"].values())


def test_bench_kernel_bad_value_exits_2(capsys):
    assert main(["bench", "kernel", "--repeats", "0"]) == 2
    assert "error" in capsys.readouterr().err
    assert main(["bench", "kernel", "--sizes", "1,x", "--no-compile"]) == 2


def test_progress_lines_and_eta():
    now = [0.0]
    buf = io.StringIO()
    p = Progress(2, "work", stream=buf, clock=lambda: now[0])
    now[0] = 2.0
    p.step("a")
    now[0] = 4.0
    p.step("b")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[1/2]  work  a  elapsed 2.0 s  ETA 2.0 s")
    assert lines[1].startswith("[2/2]  work  b  elapsed 4.0 s") and "ETA" not in lines[1]
    q = Progress(3, quiet=True, stream=buf)
    q.step()
    assert len(buf.getvalue().splitlines()) == 2


def test_target_line():
    assert target_line("speed", 12.0, 10.0, "x").endswith("target met")
    assert target_line("time", 6.0, 5.0, "s", higher_is_better=False).endswith("target NOT met")
    assert "(target <= 5 s)" in target_line("time", 4.0, 5.0, "s", higher_is_better=False)
