"""`rover-gcs sysid LOG.csv [LOG.csv ...] [--vehicle PROFILE] [--validate LOG2.csv] [--report DIR] [--write-profile FILE.yaml]`.

Gray-box identification of the RC dynamic model (thesis chapter 4) from a pose log; JSON as
contracts section 8 plus k-step, free-run, correlations, flags, pre-processing counts and a
verdict.

Several logs of one vehicle are identified together, each run of its own: they are joined with
a record gap between them (`rover_common.pose_log.join_logs`), which the multiple-shooting
segments and the k-step windows never cross, and the fit is scored on each run separately
(`fit_per_log`; its free run starts at the run's own first sample). The headline fit scores
pool the runs (root mean square over all their samples).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rover_common.pose_log import join_logs, read_pose_log
from rover_model.effects import load_effects
from rover_model.vehicle import SYSID_PARAMS, load_vehicle

from . import core, report


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rover_common.cli import finite_float, int_range

    p.add_argument("log", nargs="+", help="pose log CSV (contracts section 5); several runs of one vehicle "
                                         "are identified together")
    p.add_argument("--vehicle", default="dcsc_rover", help="profile name or YAML path")
    p.add_argument("--effects", default=None, help="effects YAML held fixed during the fit")
    p.add_argument("--validate", metavar="LOG2", action="append", default=[],
                   help="held-out log(s) scored with the identified parameters")
    p.add_argument("--report", metavar="DIR", help="write plots and result.json here")
    p.add_argument("--free", default=",".join(SYSID_PARAMS),
                   help="comma-separated VehicleParams/Effects fields to fit "
                        "(default: the thesis Table 4.1 list)")
    p.add_argument("--fit-effects", default="", help="extra Effects fields to fit, e.g. delay_s")
    p.add_argument("--profile-guess", action="store_true",
                   help="start from the profile's values instead of the thesis initial guesses")
    p.add_argument("--segment-s", type=finite_float(0.05, 1e4), default=core.DEFAULT_SEGMENT_S, help="multiple-shooting segment length (s)")
    p.add_argument("--dt", type=finite_float(1e-4, 10.0), default=None, help="model step (s); default from the log")
    p.add_argument("--loss", default="soft_l1", choices=("soft_l1", "huber", "linear", "cauchy"))
    p.add_argument("--max-nfev", type=int_range(1, 100000), default=60)
    p.add_argument("--horizon-s", type=finite_float(0.01, 1e4), default=1.0, help="k-step-ahead horizon")
    p.add_argument("--write-profile", metavar="FILE.yaml", default=None,
                   help="write the identified vehicle profile (fitted values on top of --vehicle) there; "
                        "every command's --vehicle loads it (default: none)")


def progress_printer(t0: float):
    """A `core.fit` progress callback that prints each line, the solver's `Timed` lines
    stamped with the seconds since t0 (the shell's clock; the fit reads none)."""
    from gcs.ident.solvers import Timed

    def show(msg: str) -> None:
        print(f"{msg}, {time.perf_counter() - t0:.1f} s" if isinstance(msg, Timed) else msg,
              flush=True)
    return show


def run(args) -> int:
    t0 = time.perf_counter()
    if args.write_profile:
        try:   # before the fit: a bad output path fails in a second, not after minutes
            Path(args.write_profile).parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            print(f"rover-gcs sysid: cannot write {args.write_profile}: {e.strerror or e}", file=sys.stderr)
            return 2
    params = load_vehicle(args.vehicle)
    effects = load_effects(args.effects)
    logs = [read_pose_log(p) for p in args.log]
    try:
        log = join_logs(logs)
    except ValueError as e:
        print(f"rover-gcs sysid: {e}", file=sys.stderr)
        return 2
    runs = [core.prepare(lg, params, dt_s=args.dt) for lg in logs] if len(logs) > 1 else []
    prep = core.prepare(log, params, dt_s=args.dt)
    # warned only once the logs prepare: a log that cannot be used gets its one-line error alone
    for path, lg in zip(args.log, logs):
        if lg.units != params.input_units:
            print(f"rover-gcs sysid: warning: {path}: log commands are {lg.units} but profile "
                  f"'{params.name}' expects {params.input_units}", file=sys.stderr)
    for path, rp in zip(args.log, runs or [prep]):
        c = rp.counts
        print(f"{path}: {c['rows']} rows, kept {c['kept']} (nan {c['nan']}, duplicate "
              f"{c['duplicate']}, stale {c['stale']}, outlier {c['outlier']}, gaps {c['gaps']}); "
              f"{rp.duration_s:.1f} s, model step {rp.dt_s * 1000:.1f} ms, noise std "
              f"{rp.noise_std[0] * 1000:.2f} mm / {rp.noise_std[2] * 1000:.2f} mrad")
    if runs:
        print(f"identifying on the {len(runs)} runs together ({sum(r.duration_s for r in runs):.1f} s), "
              f"model step {prep.dt_s * 1000:.1f} ms")
    names = [n for n in args.free.split(",") if n] + [n for n in args.fit_effects.split(",") if n]
    free = core.free_spec(names, params, effects, thesis_guess=not args.profile_guess)
    t_fit = time.perf_counter()
    res = core.fit(prep, params, effects, free=free, segment_s=args.segment_s, loss=args.loss,
                   progress=progress_printer(t_fit), max_nfev=args.max_nfev, intervals=True)
    print(f"  optimizer: {res.message} ({res.nfev} evaluations, "
          f"{time.perf_counter() - t_fit:.1f} s)")
    if runs:
        per_run = [report.evaluate(rp, res.params, res.effects, args.segment_s, args.horizon_s) for rp in runs]
        fit_scores = report.pooled([r[0] for r in per_run])
        for path, r in zip(args.log, per_run):
            r[0]["log"] = path
    else:
        fit_scores, seg, ks, fr = report.evaluate(prep, res.params, res.effects, args.segment_s,
                                                  args.horizon_s)
        per_run = []
    val_scores, val_runs = None, []
    for vpath in args.validate:
        vlog = read_pose_log(vpath)
        vprep = core.prepare(vlog, params, dt_s=args.dt)
        print(f"validating on {vpath} ({vprep.duration_s:.1f} s)", flush=True)
        sc, vseg, vks, vfr = report.evaluate(vprep, res.params, res.effects, args.segment_s,
                                             args.horizon_s)
        sc["log"] = vpath
        val_runs.append((vpath, vprep, vseg, vfr, sc))
    if val_runs:
        val_scores = val_runs[0][4]
    elapsed = time.perf_counter() - t0
    extra = {"log": " + ".join(args.log)}
    if runs:
        # the runs' own counts (the joined log's would count each join as a record gap)
        extra.update({"logs": list(args.log), "fit_per_log": [r[0] for r in per_run],
                      "preprocessing": {k: sum(int(rp.counts.get(k, 0)) for rp in runs) for k in runs[0].counts},
                      "preprocessing_per_log": [rp.counts for rp in runs]})
    if val_runs:
        extra["validation_all"] = [v[4] for v in val_runs]
    obj = report.result_object(res, prep, fit_scores, val_scores, elapsed, extra)
    print(f"{'param':<14}{'value':>14}{'stderr':>12}{'rel %':>8}{'95 % interval':>28}  flags")
    for n, v in res.values.items():
        se = res.stderr[n]
        rel = obj["rel_stderr_pct"][n]
        lo, hi = res.intervals.get(n, (float("nan"), float("nan")))
        print(f"{n:<14}{v:>14.6g}{se:>12.3g}{(rel if rel is not None else float('nan')):>8.1f}"
              f"{f'[{lo:.4g}, {hi:.4g}]':>28}  {','.join(res.flags.get(n, []))}")
    if res.intervals:
        print(f"  intervals: {res.info['intervals_method']}")
    for label, sc in [("fit:", fit_scores)] + [("  run:", r[0]) for r in per_run]:
        print(f"{label:<12}rmse_xy {sc['rmse_xy'] * 100:.2f} cm, rmse_yaw "
              f"{sc['rmse_yaw']:.4f} rad, nrmse {sc['nrmse_pct']:.2f} %; "
              f"{args.horizon_s:g}-s-ahead {sc['kstep']['rmse_xy'] * 100:.2f} cm; "
              f"free run {sc['free_run']['rmse_xy'] * 100:.1f} cm" + (f"  [{sc['log']}]" if "log" in sc else ""))
    for vpath, _, _, _, sc in val_runs:
        print(f"validation: rmse_xy {sc['rmse_xy'] * 100:.2f} cm, rmse_yaw {sc['rmse_yaw']:.4f} rad, "
              f"nrmse {sc['nrmse_pct']:.2f} %; {args.horizon_s:g}-s-ahead "
              f"{sc['kstep']['rmse_xy'] * 100:.2f} cm; free run {sc['free_run']['rmse_xy'] * 100:.1f} cm"
              f"  [{vpath}]")
    print("verdict:", obj["verdict"])
    if args.write_profile:
        try:
            wp = report.write_profile(args.write_profile, res, params.name,
                                      " + ".join(Path(p).name for p in args.log))
        except OSError as e:
            print(f"rover-gcs sysid: cannot write {args.write_profile}: {e.strerror or e}", file=sys.stderr)
            return 2
        obj["profile_written"] = str(wp)
        print(f"profile: {wp}")
    print(f"elapsed {elapsed:.1f} s")
    if args.report:
        d = Path(args.report)
        files = []
        for i, (path, rp) in enumerate(zip(args.log, runs or [prep])):
            _, rseg, _, rfr = per_run[i] if runs else (None, seg, None, fr)
            files += report.plots(d, rp, rseg, rfr, Path(path).name, f"fit{i}" if runs else "fit")
        for i, (vpath, vprep, vseg, vfr, _) in enumerate(val_runs):
            files += report.plots(d, vprep, vseg, vfr, Path(vpath).name, f"validation{i}")
        from gcs.cli import to_json_text
        (d / "result.json").write_text(to_json_text(obj) + "\n", encoding="utf-8")
        print(f"report: {d} ({', '.join(f.name for f in files)}, result.json)")
    from rover_common.jsonout import write_json
    write_json(args, obj)
    return 0
