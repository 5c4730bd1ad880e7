"""`rover-gcs bench kernel`: ns per vehicle-step of the RC dynamic model, numpy vs compiled.

Side by side in one run, best of `--repeats`: the numpy reference (`rover_model.dynamics_ref`)
and the compiled kernel (`rover_model.dynamics`), batched `rc_dynamic_step` at 1, 100 and
10 000 vehicles and the scalar `rc_dynamic_step_scalar` the SITL calls at 240 Hz. The states
are a driving fleet (0.05-1 m/s, a tenth of them near standstill, random steering and
throttle), with every effect of the catalogue off or (`--effects all`) on. The compile cost is
measured in child processes with an empty numba cache directory (the first call after an
install) and again with the cache that run wrote (every later start).

Targets (issue: compiled vs numpy): >= 50x at 1 vehicle, >= 4x per vehicle at 100, no slower at
10 000, >= 10x on the scalar path; a cached start-up (import + first call) under 1 s.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from rover_common.cli import POSITIVE, int_range
from rover_common.progress import Progress, target_line, target_met

TARGETS = {"batched_1": 50.0, "batched_100": 4.0, "batched_10000": 1.0, "scalar": 10.0}
TARGET_CACHED_START_S = 1.0

_START = ("import time; t0 = time.perf_counter(); import numpy as np; "
          "from rover_model import dynamics as D; from rover_model.vehicle import VehicleParams; "
          "D.rc_dynamic_step_scalar((0.0,) * 8, 1600.0, 1600.0, 0.01, VehicleParams()); "
          "t1 = time.perf_counter(); c1 = time.process_time(); D.warm_up(); "
          "print(t1 - t0, time.perf_counter() - t0, c1, time.process_time())")


def add_arguments(p) -> None:
    p.add_argument("--vehicle", default="dcsc_rover", help="vehicle profile (default dcsc_rover)")
    p.add_argument("--effects", choices=("none", "all"), default="none",
                   help="every catalogue effect off or on (default none)")
    p.add_argument("--dt-s", type=POSITIVE, default=0.05, help="batched step (default 0.05 s)")
    p.add_argument("--repeats", type=int_range(1), default=3,
                   help="best of this many runs (default 3)")
    p.add_argument("--sizes", default="1,100,10000", help="batch sizes (default 1,100,10000)")
    p.add_argument("--budget-s", type=POSITIVE, default=0.6,
                   help="seconds of stepping per timed run (default 0.6)")
    p.add_argument("--no-compile", action="store_true",
                   help="skip the compile/start-up measurement in child processes")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def _effects(kind: str, params):
    from rover_model.effects import Effects

    if kind == "none":
        return Effects()
    span = params.throttle_max - params.throttle_trim
    return Effects(rate_rad_s=2.0, delta_max_rad=0.35, offset_rad=0.01, deadband_us=0.05 * span,
                   rate_per_s=0.002, force_max_n=2.0 * params.m)


def _fleet(params, v: int, rng):
    x = np.zeros((v, 8))
    x[:, 2] = rng.uniform(-3, 3, v)
    x[:, 3] = np.where(rng.random(v) < 0.1, rng.uniform(0.0, 0.05, v), rng.uniform(0.05, 1.0, v))
    x[:, 5] = rng.normal(0, 0.3, v)
    x[:, 6] = x[:, 3] / params.r_wheel
    ss = params.steer_max - params.steer_trim
    st = params.throttle_max - params.throttle_trim
    u = np.stack([params.steer_trim + ss * rng.uniform(-0.8, 0.8, v),
                  params.throttle_trim + st * rng.uniform(0.1, 0.5, v)], -1)
    return x, u


def _time_batched(step, x0, u, dt, params, eff, budget_s: float, repeats: int) -> float:
    """Best seconds per call of `step` over a run of about `budget_s` (states evolve)."""
    x = step(x0, u, dt, params, eff, 0.0)  # first call (compile/load) outside the timing
    t = time.perf_counter()
    x = step(x, u, dt, params, eff, dt)
    one = max(time.perf_counter() - t, 1e-7)
    n = max(3, int(budget_s / one))
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        x = x0
        t, c = time.perf_counter(), time.process_time()
        for k in range(n):
            x = step(x, u, dt, params, eff, k * dt)
        best = min(best, (time.perf_counter() - t) / n)
        best_cpu = min(best_cpu, (time.process_time() - c) / n)
    return best, best_cpu


def _time_scalar(step, params, eff, budget_s: float, repeats: int) -> float:
    dt = 1.0 / 240.0
    s = step((0.0,) * 8, 1600.0, 1620.0, dt, params, eff, 0.0)
    t = time.perf_counter()
    for k in range(50):
        s = step(s, 1600.0, 1620.0, dt, params, eff, k * dt)
    one = max((time.perf_counter() - t) / 50, 1e-8)
    n = max(100, int(budget_s / one))
    ss = params.steer_max - params.steer_trim
    st = params.throttle_max - params.throttle_trim
    cmds = [(params.steer_trim + ss * 0.5 * np.sin(0.01 * k),
             params.throttle_trim + st * 0.3) for k in range(1000)]
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        s = (0.0,) * 8
        t, c = time.perf_counter(), time.process_time()
        for k in range(n):
            a, b = cmds[k % 1000]
            s = step(s, a, b, dt, params, eff, k * dt)
        best = min(best, (time.perf_counter() - t) / n)
        best_cpu = min(best_cpu, (time.process_time() - c) / n)
    return best, best_cpu


def _start_times(cache_dir: str) -> tuple[float, float, float]:
    """(import + first scalar call, import + every entry point, process wall, child CPU) (s)
    in a child process."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _START], env=env, capture_output=True, text=True,
                       check=True)
    wall = time.perf_counter() - t
    first, every, cpu_first, cpu = (float(v) for v in r.stdout.split())
    return first, every, wall, cpu_first, cpu


def _row(v: int, t_np: tuple, t_k: tuple) -> dict:
    return {"vehicles": v, "numpy_ns": t_np[0] / v * 1e9, "compiled_ns": t_k[0] / v * 1e9,
            "ratio": t_np[0] / t_k[0], "numpy_cpu_ns": t_np[1] / v * 1e9,
            "compiled_cpu_ns": t_k[1] / v * 1e9,
            "cpu_ratio": t_np[1] / t_k[1] if t_k[1] > 0 else float("inf")}


def _print_row(name: str, row: dict) -> None:
    print(f"{name:<16}{row['numpy_ns']:>19.0f}{row['compiled_ns']:>22.0f}{row['ratio']:>7.1f}x"
          f"{row['cpu_ratio']:>10.1f}x", flush=True)


def run(args) -> int:
    from rover_model import dynamics as D
    from rover_model import dynamics_ref as R
    from rover_model.vehicle import load_vehicle

    if args.repeats < 1 or args.dt_s <= 0 or args.budget_s <= 0:
        print("rover-gcs bench kernel: error: --repeats >= 1, --dt-s > 0 and --budget-s > 0",
              file=sys.stderr)
        return 2
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        print(f"rover-gcs bench kernel: error: --sizes: not a list of ints: {args.sizes}",
              file=sys.stderr)
        return 2
    params = load_vehicle(args.vehicle)
    eff = _effects(args.effects, params)
    rng = np.random.default_rng(0)
    print(f"kernel bench: {params.name}, effects {args.effects}, batched dt {args.dt_s:g} s, "
          f"scalar dt 1/240 s, best of {args.repeats}; backend {D.BACKEND}, "
          f"{D._kernel().num_threads() if D.BACKEND == 'numba' else 1} threads from "
          f"{D.PARALLEL_MIN_VEHICLES} vehicles", flush=True)
    res: dict = {"vehicle": params.name, "effects": args.effects, "dt_s": args.dt_s,
                 "backend": D.BACKEND, "rows": {}}
    prog = Progress(2 * len(sizes) + 2 + (0 if args.no_compile else 2), "kernel bench",
                    quiet=args.quiet)
    if not args.no_compile:
        with tempfile.TemporaryDirectory(prefix="numba_cache_") as cdir:
            cold = _start_times(cdir)
            prog.step("cold start")
            warm = _start_times(cdir)
            prog.step("cached start")
        res["start"] = {"cold_first_call_s": cold[0], "cold_all_entry_points_s": cold[1],
                        "cold_process_s": cold[2], "cold_first_call_cpu_s": cold[3],
                        "cold_all_entry_points_cpu_s": cold[4],
                        "cached_first_call_s": warm[0], "cached_all_entry_points_s": warm[1],
                        "cached_process_s": warm[2], "cached_first_call_cpu_s": warm[3],
                        "cached_all_entry_points_cpu_s": warm[4]}
    print(f"{'case':<16}{'numpy ns/veh-step':>19}{'compiled ns/veh-step':>22}{'ratio':>8}"
          f"{'CPU ratio':>11}   (wall ns; CPU ratio from process CPU time)", flush=True)
    for v in sizes:
        x0, u = _fleet(params, v, rng)
        budget = args.budget_s
        t_np = _time_batched(R.rc_dynamic_step, x0, u, args.dt_s, params, eff, budget, args.repeats)
        prog.step(f"numpy, {v} vehicles")
        t_k = _time_batched(D.rc_dynamic_step, x0, u, args.dt_s, params, eff, budget, args.repeats)
        prog.step(f"compiled, {v} vehicles")
        row = _row(v, t_np, t_k)
        res["rows"][f"batched_{v}"] = row
        _print_row(f"batched {v}", row)
    t_np = _time_scalar(R.rc_dynamic_step_scalar, params, eff, args.budget_s, args.repeats)
    prog.step("numpy scalar")
    t_k = _time_scalar(D.rc_dynamic_step_scalar, params, eff, args.budget_s, args.repeats)
    prog.step("compiled scalar")
    row = _row(1, t_np, t_k)
    res["rows"]["scalar"] = row
    _print_row("scalar (SITL)", row)
    if "start" in res:
        s = res["start"]
        print(f"start-up, empty cache (JIT compile): first call {s['cold_first_call_s']:.2f} s, "
              f"every entry point {s['cold_all_entry_points_s']:.2f} s; cached: first call "
              f"{s['cached_first_call_s']:.2f} s, every entry point "
              f"{s['cached_all_entry_points_s']:.2f} s (process {s['cached_process_s']:.2f} s); "
              f"CPU: compile {s['cold_all_entry_points_cpu_s']:.2f} s, cached first call "
              f"{s['cached_first_call_cpu_s']:.2f} s", flush=True)
    verdicts = {}
    for key, tgt in TARGETS.items():
        if key in res["rows"]:
            r = res["rows"][key]
            verdicts[key] = target_met(r["ratio"], tgt)
            print(target_line(f"compiled vs numpy, {key.replace('_', ' ')}", r["ratio"], tgt, "x"))
    if "start" in res:
        # CPU time: what the start-up costs on an idle core (the wall time under load is the
        # other processes' too)
        v = res["start"]["cached_first_call_cpu_s"]
        verdicts["cached_start"] = target_met(v, TARGET_CACHED_START_S, higher_is_better=False)
        print(target_line("cached start-up to the first integration (child CPU time, from "
                          "interpreter start)", v, TARGET_CACHED_START_S, "s",
                          higher_is_better=False))
    res["targets"] = TARGETS
    res["meets_targets"] = verdicts
    if getattr(args, "json", None):
        from rover_common.jsonout import write_json
        write_json(args, res)
    return 0
