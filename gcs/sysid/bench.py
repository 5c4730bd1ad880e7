"""`rover-gcs bench sysid`: identify a 200 s, 50 Hz synthetic log (target: within `TARGET_S`).

The log comes from our model with known non-nominal parameters (`synthetic.TRUTH_OVERRIDES`)
through mocap noise (variance 1e-3), 1 % outliers, packet loss with stale frames and
duplicated rows. Prints the elapsed time and each parameter's error against the truth in
standard errors.
"""
from __future__ import annotations

import time

import numpy as np

from rover_model.vehicle import SYSID_PARAMS, load_vehicle

from . import core
from .cli import progress_printer
from .preprocess import prepare_arrays
from .synthetic import TRUTH_OVERRIDES, make_log
from rover_common.cli import finite_float, int_range
from rover_common.progress import target_line, target_met

TARGET_S = 5.0
"""Wall time target of the default run (200 s of 50 Hz data, s)."""


def add_arguments(p) -> None:
    p.add_argument("--duration", type=finite_float(1.0, 1e5), default=200.0, help="log length (s)")
    p.add_argument("--rate", type=finite_float(0.1, 1e4), default=50.0, help="log rate (Hz)")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=7)
    p.add_argument("--segment-s", type=finite_float(0.05, 1e4), default=core.DEFAULT_SEGMENT_S)
    p.add_argument("--max-nfev", type=int_range(1, 100000), default=40)


def run(args) -> int:
    lg = make_log(seed=args.seed, duration_s=args.duration, dt_s=1.0 / args.rate)
    base = load_vehicle("dcsc_rover")
    print(f"synthetic log: {args.duration:g} s at {args.rate:g} Hz, {lg.t.size} rows "
          f"({lg.n_outliers} outliers, {lg.n_stale} stale frames drawn)", flush=True)
    t0 = time.perf_counter()
    prep = prepare_arrays(lg.t, lg.pose, lg.u)
    res = core.fit(prep, base, segment_s=args.segment_s, max_nfev=args.max_nfev,
                   progress=progress_printer(time.perf_counter()))
    elapsed = time.perf_counter() - t0
    rows = {}
    print(f"{'param':<11}{'truth':>12}{'fitted':>12}{'err %':>8}{'stderr %':>10}{'err/se':>8}")
    for n in SYSID_PARAMS:
        tr, v, se = TRUTH_OVERRIDES[n], res.values[n], res.stderr[n]
        err = 100 * (v - tr) / tr
        z = (v - tr) / se if se > 0 else float("inf")
        rows[n] = {"truth": tr, "fitted": v, "err_pct": err, "stderr": se,
                   "rel_stderr_pct": 100 * se / abs(v), "err_over_se": z,
                   "flags": res.flags.get(n, [])}
        print(f"{n:<11}{tr:>12.6g}{v:>12.6g}{err:>8.2f}{100 * se / abs(v):>10.2f}{z:>8.2f}  "
              f"{','.join(res.flags.get(n, []))}")
    pinned = [n for n in SYSID_PARAMS if rows[n]["rel_stderr_pct"] < 10]
    honest = all(abs(rows[n]["err_over_se"]) <= 3 for n in pinned)
    print(f"fit rmse_xy {res.metrics['rmse_xy'] * 100:.2f} cm (noise floor "
          f"{np.hypot(*prep.noise_std[:2]) * 100:.2f} cm); K_delta error "
          f"{rows['K_delta']['err_pct']:.2f} %; parameters with stderr < 10 % within 3 se: {honest}")
    print(f"elapsed {elapsed:.1f} s for {prep.duration_s:.0f} s of data")
    print(target_line("bench sysid wall time", elapsed, TARGET_S, "s", higher_is_better=False))
    from rover_common.jsonout import write_json
    write_json(args, {"elapsed_s": elapsed, "duration_s": args.duration, "rate_hz": args.rate,
                      "params": rows, "rmse_xy": res.metrics["rmse_xy"],
                      "k_delta_err_pct": rows["K_delta"]["err_pct"], "stderr_honest": honest,
                      "preprocessing": prep.counts, "nfev": res.nfev, "target_s": TARGET_S,
                      "target_met": target_met(elapsed, TARGET_S, higher_is_better=False)})
    return 0
