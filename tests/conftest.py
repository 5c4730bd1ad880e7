"""Shared test fixtures: repository paths and the default vehicle profile."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

# idle OpenBLAS threads sleep at once instead of spinning, as in `rover-gcs` (gcs/cli.py): the
# tests' in-process fits and the processes they start share two cores, and a spinning pool takes
# them from the others. Read when numpy loads, which no test module has done yet here.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")

REPO = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("ROVER_SHARED", REPO.parent / "shared"))


UNIT_BUDGET_CPU_S = 3.0
"""A unit test (no `heavy`, `integration` or `e2e` marker) using more CPU than this is named at
the end of the run: `make check` must stay within a minute on two cores, so such a test is
marked `heavy` (or `integration` if it starts processes). CPU, not wall time: the verdict must
not depend on the machine's load."""
_SLOW_UNITS: list[tuple[str, float]] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    t0 = time.process_time()
    yield
    item.user_properties.append(("cpu_s", time.process_time() - t0))


def pytest_runtest_logreport(report):
    if report.when != "call" or {"heavy", "integration", "e2e"} & set(report.keywords):
        return
    cpu = dict(report.user_properties).get("cpu_s", 0.0)
    if cpu > UNIT_BUDGET_CPU_S:
        _SLOW_UNITS.append((report.nodeid, cpu))


def pytest_terminal_summary(terminalreporter):
    if _SLOW_UNITS:
        terminalreporter.write_sep("-", f"unit tests over {UNIT_BUDGET_CPU_S:g} s of CPU: mark them "
                                        "heavy or integration")
        for nodeid, cpu in sorted(_SLOW_UNITS, key=lambda x: -x[1]):
            terminalreporter.write_line(f"{cpu:6.1f} s CPU  {nodeid}")


def pytest_collection_modifyitems(config, items):
    """The `heavy` tests first (stable otherwise): pytest-xdist hands tests out in this order,
    and longest-first keeps both workers busy to the end instead of finishing on one."""
    items.sort(key=lambda it: it.get_closest_marker("heavy") is None)


@pytest.fixture(autouse=True)
def _no_sitl_left_running():
    """A test that fails before it stops its `SitlProc` leaves no `rover-sitl` behind."""
    yield
    mod = sys.modules.get("test_sitl_support")
    if mod is None:
        return
    while mod.LIVE:
        s = mod.LIVE.pop()
        if s.alive():
            s.kill()


@pytest.fixture(scope="session", autouse=True)
def _worker_share_of_kernel_threads():
    """An xdist worker's compiled kernels use its share of the cores (numba's thread count, as
    `rover_common.pool` gives a pool worker): threaded grid runs in three workers on two cores
    would wait for each other's descheduled threads. Tests of the threaded path raise it back
    (`tests/test_kernel.py`)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if workers > 1:
        from rover_model import dynamics

        if dynamics.BACKEND == "numba":
            import numba

            numba.set_num_threads(max(1, min(numba.config.NUMBA_NUM_THREADS,
                                             (os.cpu_count() or 1) // workers)))
    yield


@pytest.fixture(scope="session")
def vehicle():
    from rover_model.vehicle import load_vehicle

    return load_vehicle("dcsc_rover")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.skip(f"shared/ not found at {SHARED}")
    return SHARED


LIVE_DRILL_PATH = "sine:amplitude=1.5,wavelength=5,length=38"


DRILLS = {"control": (60, ("--sitl-truth-log",)),
          "latency": (45, ("--effects", str(REPO / "config" / "effects" / "latency_0p3.yaml")))}
"""The live diagnosis drills: demo duration (s) and extra demo arguments."""

LIVE_DRILL_SPEEDUP = 5
"""Sim seconds per wall second of the drills. The RC-override transport's wall-clock delay is
this many times as long in sim time: at 10x its jitter spreads the logged command's lead over
several 50 ms rows and, added to the hidden 0.3 s latency, reaches the fit's 0.4 s bound
(`gcs/diagnose/fit.py`); at 5x the lead stays within about one row."""


@pytest.fixture(scope="session")
def live_drills(tmp_path_factory):
    """The live diagnosis drills (`DRILLS`): `rover-gcs demo` on clean mocap at
    `LIVE_DRILL_SPEEDUP`, then `rover-gcs diagnose` on the run's contract pose log. The demos
    run one after the other (each wants the machine to itself), then both diagnoses at once,
    one core each (a process pool per diagnosis would only compete for the same two cores).
    Returns {name: (demo result dict, run dir, diagnosis result dict)}."""
    import json
    import subprocess

    from rover_common.procs import command

    runs = {}
    for name, (duration_s, demo_args) in DRILLS.items():
        d = tmp_path_factory.mktemp(f"drill_{name}")
        demo_json = d / "demo.json"
        r = subprocess.run(command("rover-gcs", "demo", "--duration", str(duration_s),
                                   "--speedup", str(LIVE_DRILL_SPEEDUP), "--quiet", "--disturbance", "clean",
                                   "--path", LIVE_DRILL_PATH, "--mocap-rate", "20",
                                   "--truth-hz", "20", *demo_args,
                                   "--runs", str(d / "runs"), "--json", str(demo_json)),
                           capture_output=True, text=True, timeout=150)
        assert r.returncode == 0, f"{name} demo: " + r.stdout[-2000:] + r.stderr[-2000:]
        demo = json.loads(demo_json.read_text())
        runs[name] = (d, demo, Path(demo["run_dir"]))
    procs = {}
    for name, (d, _demo, run_dir) in runs.items():
        with open(d / "diagnose.out", "w") as fo, open(d / "diagnose.err", "w") as fe:
            procs[name] = subprocess.Popen(command("rover-gcs", "diagnose", str(run_dir / "pose_log.csv"),
                                                   "--jobs", "1", "--quiet", "--json", str(d / "diag.json")),
                                           stdout=fo, stderr=fe)
    out = {}
    try:
        for name, p in procs.items():
            d, demo, run_dir = runs[name]
            p.wait(timeout=400)
            assert p.returncode == 0, (f"{name} diagnose: " + (d / "diagnose.out").read_text()[-2000:]
                                       + (d / "diagnose.err").read_text()[-2000:])
            out[name] = (demo, run_dir, json.loads((d / "diag.json").read_text()))
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    return out
