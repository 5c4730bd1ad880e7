"""`rover-gcs tune FILTER --cell SCENARIO/DISTURBANCE`: Bayesian optimisation of a filter's
hyperparameters on a chapter-5 benchmark cell (or `--log FILE` for recorded pose logs).

    rover-gcs tune ekf_b_adp --cell identified_small_q/outliers --trials 50 --out tuned.yaml
    rover-gcs tune all --cell all --trials 50 --json-dir tune_runs/json     # the full sweep
    rover-gcs tune ekf_aqr --log runs/a/pose.csv --log runs/b/pose.csv     # no ground truth
    rover-gcs tune --report-from tune_runs/json --report-md docs/TUNING.md

Each trial runs the filter on the bench's seeded trials (`--bench-trials`, `--steps`, `--seed`
are `rover-gcs bench observers`' `--trials`, `--steps`, `--seed`). The study lives in
`--storage` (a SQLite file by default; any database URL Optuna supports); the same command on
several machines, or `--jobs J` on one, work on one study; a killed study resumes when the
command is run again. The thesis's parameters of the cell are the first trial (warm start) and
the reference (`baseline_rmse_xy`); `--holdout-seed` re-scores both on fresh trials.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Optional

from rover_common.cli import finite_float, int_range
from rover_common.config import ConfigError

DEFAULT_STORAGE = "sqlite:///tune_runs/tune.db"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("filter", nargs="?", metavar="FILTER|CONTROLLER",
                   help="filter name, comma-separated names, or 'all' (every filter with a "
                        "declared search space); or a controller with --path")
    p.add_argument("--cell", metavar="SCENARIO/DISTURBANCE",
                   help="chapter-5 cell(s): e.g. identified_small_q/outliers, comma-separated, "
                        "or 'all' (the nine cells)")
    p.add_argument("--log", action="append", default=[], metavar="FILE",
                   help="tune on recorded pose logs (repeatable) by the censored one-step "
                        "predictive log-likelihood instead of a cell's truth RMSE")
    p.add_argument("--path", metavar="SPEC",
                   help="tune a CONTROLLER on this path (gcs.paths spec, e.g. winding, sine)")
    p.add_argument("--observer", metavar="FILTER",
                   help="with --path: the filter in the loop (default: ground-truth feedback, "
                        "as thesis Table 6.1)")
    p.add_argument("--disturbance", metavar="NAME",
                   help="with --observer: mocap disturbance preset (default gaussian)")
    p.add_argument("--duration-s", type=finite_float(0.0, lo_open=True), default=100.0,
                   help="with --path: longest closed-loop trial (s; Table 6.2)")
    p.add_argument("--trials", type=int_range(1), default=50, metavar="N",
                   help="complete optimisation trials the study ends with")
    p.add_argument("--jobs", type=int_range(1), default=1, metavar="J",
                   help="worker processes on this machine (one study)")
    p.add_argument("--storage", default=DEFAULT_STORAGE, metavar="URL",
                   help="Optuna RDB URL: sqlite:///FILE, postgresql://user@host/db, ...")
    p.add_argument("--study", metavar="NAME",
                   help="study name (default FILTER-SCENARIO-DISTURBANCE-<trials>x<steps>-s<seed>)")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="dataset seed (the bench's --seed)")
    p.add_argument("--bench-trials", type=int_range(1), default=None, metavar="B",
                   help="seeded trials per evaluation: the bench's --trials (default 100 on a "
                        "cell; on a path 1 with ground truth, 10 with --observer)")
    p.add_argument("--steps", type=int_range(2), default=1000, help="steps per trial (the bench's --steps)")
    p.add_argument("--sampler-seed", type=int_range(0, 2**32 - 1), default=None, metavar="S",
                   help="TPE seed (worker w uses S+w; give each machine its own); default: fresh")
    p.add_argument("--holdout-seed", type=int_range(-1, 2**32 - 1), default=None, metavar="S",
                   help="also score the best and the baseline on this dataset seed "
                        "(default --seed + 1; -1: skip)")
    p.add_argument("--no-warm-start", action="store_true",
                   help="do not enqueue the thesis's parameters as the first trial")
    p.add_argument("--out", metavar="FILE.yaml",
                   help="write the best parameters as a filter config (config/filters schema)")
    p.add_argument("--out-dir", metavar="DIR", help="one filter config per study (several studies)")
    p.add_argument("--json-dir", metavar="DIR", help="one JSON result per study")
    p.add_argument("--plots", default="runs/tune", metavar="DIR",
                   help="optimisation history and importance PNGs ('' for none)")
    p.add_argument("--quiet", action="store_true", help="no per-trial progress lines")
    p.add_argument("--report-from", metavar="DIR",
                   help="write the markdown results table from the JSON results in DIR and exit")
    p.add_argument("--report-md", default="docs/TUNING.md", metavar="FILE",
                   help="markdown file whose generated section --report-from replaces")


def _filters(arg: str) -> list[str]:
    from filters import registry

    if arg == "all":
        return [n for n in registry.names() if registry.search_space(n)]
    out = [n.strip() for n in arg.split(",") if n.strip()]
    for n in out:
        try:
            registry.get(n)
        except KeyError as e:
            raise ConfigError(str(e.args[0])) from None
        if not registry.search_space(n):
            raise ConfigError(f"filter {n!r} has no hyperparameters to tune "
                              "(its Q and R belong to the scenario)")
    return out


def _cells(arg: Optional[str]) -> list[str]:
    from .objective import all_cells, parse_cell

    if arg is None:
        raise ConfigError("give --cell SCENARIO/DISTURBANCE (or --log FILE)")
    if arg == "all":
        return all_cells()
    out = [c.strip() for c in arg.split(",") if c.strip()]
    for c in out:
        parse_cell(c)
    return out


def _validate(args) -> None:
    if sum(bool(x) for x in (args.log, args.cell, args.path)) > 1:
        raise ConfigError("give one of --cell, --log, --path")
    if (args.observer or args.disturbance) and not args.path:
        raise ConfigError("--observer and --disturbance go with --path")
    if args.disturbance and not args.observer:
        raise ConfigError("--disturbance needs --observer (ground truth sees no disturbance)")



def _objective(spec: dict):
    from .objective import CellObjective, LogObjective, PathObjective

    if spec["kind"] == "cell":
        return CellObjective(spec["filter"], spec["scenario"], spec["disturbance"],
                             spec["trials"], spec["steps"], spec["seed"])
    if spec["kind"] == "path":
        return PathObjective(spec["filter"], spec["path"], spec["observer"],
                             spec["disturbance"], spec["trials"], spec["seed"],
                             spec["duration_s"])
    return LogObjective(spec["filter"], spec["logs"])


def _space(spec: dict) -> dict:
    from filters import registry

    if spec["kind"] == "path":
        from gcs import controllers as ctl

        return dict(ctl.SEARCH_SPACE[spec["filter"]])
    return registry.search_space(spec["filter"])


def _child(spec: dict, storage_url: str, study_name: str, n_trials: int, sampler_seed,
           label: str, quiet: bool, queue) -> None:
    """One extra worker process of `--jobs`."""
    from . import study as S

    obj = _objective(spec)
    st, _ = S.open_study(S.make_storage(storage_url), study_name, obj.key, sampler_seed)
    show = None if quiet else S.progress_printer(n_trials, label)
    queue.put(S.work(st, obj.score, _space(spec), n_trials, show))


def _write_config(path: Path, name: str, params: dict, header: list[str],
                  section: str = "filter") -> None:
    """``SECTION: {name, params}``: the config/filters (config/controllers) schema."""
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    body = yaml.safe_dump({section: {"name": name, "params": {k: (int(v) if isinstance(v, int)
                                                                   else float(v))
                                                               for k, v in params.items()}}},
                          sort_keys=False)
    path.write_text("".join(f"# {h}\n" for h in header) + body)


def tune_one(args, name: str, cell: Optional[str]) -> dict:
    """One study: run it to --trials complete trials, then report best against baseline."""
    import multiprocessing as mp



    from . import study as S
    from .objective import baseline_values, parse_cell

    t_start = time.perf_counter()
    if cell is not None:
        scen, dist = parse_cell(cell)
        bt = args.bench_trials or 100
        spec = {"kind": "cell", "filter": name, "scenario": scen, "disturbance": dist,
                "trials": bt, "steps": args.steps, "seed": args.seed}
        default_study = f"{name}-{scen}-{dist}-{bt}x{args.steps}-s{args.seed}"
        base = baseline_values(name, scen, dist)
        unit = "mean RMSE X-Y [m]"
    elif args.path:
        from .objective import controller_baseline

        bt = args.bench_trials or (10 if args.observer else 1)
        spec = {"kind": "path", "filter": name, "path": args.path, "observer": args.observer,
                "disturbance": (args.disturbance or "gaussian") if args.observer else None,
                "trials": bt, "seed": args.seed, "duration_s": args.duration_s}
        fb = f"{args.observer}-{spec['disturbance']}" if args.observer else "truth"
        default_study = f"{name}-path-{args.path}-{fb}-{bt}-s{args.seed}".replace("/", "_")
        base = controller_baseline(name)
        unit = "mean lateral RMSE [m]"
        cell = f"path {args.path}, {fb.replace('-', ' / ')}"
    else:
        spec = {"kind": "logs", "filter": name, "logs": [str(p) for p in args.log]}
        default_study = f"{name}-logs-" + "-".join(Path(p).stem for p in args.log)[:80]
        base = baseline_values(name, None, None)
        unit = "-mean log-likelihood per frame [nats]"
    study_name = args.study or default_study
    obj = _objective(spec)
    space = _space(spec)
    storage = S.make_storage(args.storage)
    st, created = S.open_study(storage, study_name, obj.key, args.sampler_seed)
    if created and not args.no_warm_start:
        st.enqueue_trial(base, user_attrs={"baseline": True})
    label = f"{name} {cell or 'logs'}"
    before = S.counts(st)
    if not args.quiet:
        print(f"[{label}] study {study_name!r} in {S.redact(args.storage)}: "
              f"{before['COMPLETE']} of {args.trials} trials complete; {args.jobs} worker(s)",
              flush=True)
    procs, q = [], None
    if args.jobs > 1 and before["COMPLETE"] < args.trials:
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        for w in range(1, args.jobs):
            seed = None if args.sampler_seed is None else args.sampler_seed + w
            pr = ctx.Process(target=_child, args=(spec, args.storage, study_name, args.trials,
                                                  seed, f"{label} w{w}", args.quiet, q))
            pr.start()
            procs.append(pr)
    show = None if args.quiet else S.progress_printer(args.trials, f"{label} w0")
    here = S.work(st, obj.score, space, args.trials, show)
    for pr in procs:
        here += q.get()
        pr.join()
        if pr.exitcode != 0:
            raise RuntimeError(f"tune worker exited with code {pr.exitcode}")
    rows = S.trial_rows(st)
    best = st.best_trial
    baseline_val = next((r["value"] for r in rows if r["params"] == base), None)
    if baseline_val is None:
        baseline_val = obj.score(base)
    best_params = dict(best.params)
    res: dict[str, Any] = {
        "filter": name, "kind": spec["kind"], "study": study_name,
        "storage": S.redact(args.storage), "sampler": "TPE (multivariate, constant liar)",
        "search_space": {k: {"lo": r.lo, "hi": r.hi, "log": r.log, "integer": r.integer}
                         for k, r in space.items()},
        "n_trials_complete": len(rows), "trials_run_here": sorted(here),
        "best_trial": best.number, "best_params": best_params,
        "best_is_baseline": bool(best.user_attrs.get("baseline", False)) or best_params == base,
        "baseline_params": base, "warm_start": not args.no_warm_start,
        "trial_s_mean": (sum(r["seconds"] for r in rows) / len(rows)) if rows else None,
        "trials": rows,
    }
    if spec["kind"] == "cell":
        res.update({"cell": cell, "scenario": spec["scenario"], "disturbance": spec["disturbance"],
                    "bench_trials": spec["trials"], "steps": args.steps, "seed": args.seed,
                    "best_rmse_xy": best.value, "baseline_rmse_xy": baseline_val,
                    "change_pct": 100.0 * (best.value - baseline_val) / baseline_val})
        hs = args.seed + 1 if args.holdout_seed is None else args.holdout_seed
        if hs >= 0:
            ho = _objective({**spec, "seed": hs})
            res["holdout"] = {"seed": hs, "best_rmse_xy": ho.score(best_params),
                              "baseline_rmse_xy": ho.score(base)}
    elif spec["kind"] == "path":
        res.update({"path": spec["path"], "observer": spec["observer"],
                    "disturbance": spec["disturbance"], "bench_trials": spec["trials"],
                    "seed": args.seed, "best_rmse_lateral": best.value,
                    "baseline_rmse_lateral": baseline_val,
                    "change_pct": 100.0 * (best.value - baseline_val) / baseline_val})
    else:
        res.update({"logs": spec["logs"], "best_neg_loglik": best.value,
                    "baseline_neg_loglik": baseline_val})
    if args.plots:
        from .plots import plot_study

        stem = study_name.replace("/", "_")
        res["plots"] = plot_study(st, Path(args.plots), stem, f"{name}, {cell or 'pose logs'}",
                                  unit, baseline_val)
    out = Path(args.out) if args.out else (Path(args.out_dir) / f"{study_name}.yaml"
                                           if args.out_dir else None)
    if out is not None:
        if spec["kind"] == "cell":
            what = (f"mean RMSE X-Y {best.value:.6f} m (thesis parameters {baseline_val:.6f} m) "
                    f"on {spec['trials']} trials x {args.steps} steps, seed {args.seed}")
            load = ("Load: rover-gcs bench observers --filter-config THIS; "
                    "filters.registry.load_filter_config(THIS).")
        elif spec["kind"] == "path":
            what = (f"mean lateral RMSE {best.value:.6f} m (Table 6.2 parameters "
                    f"{baseline_val:.6f} m) on {spec['trials']} trial(s), seed {args.seed}")
            load = "Load: rover-gcs run --controller THIS (gcs.controllers.load_controller)."
        else:
            what = (f"-loglik {best.value:.4f} nats/frame (defaults {baseline_val:.4f}) on "
                    f"{', '.join(spec['logs'])}")
            load = "Load: filters.registry.load_filter_config(THIS)."
        _write_config(out, name, best_params, [
            f"{name} tuned by `rover-gcs tune` on {cell or 'pose logs'}: study {study_name!r}, "
            f"{len(rows)} trials (TPE)", what, load],
            section="controller" if spec["kind"] == "path" else "filter")
        res["out"] = str(out)
    res["elapsed_s"] = time.perf_counter() - t_start
    if not args.quiet:
        extra = (f"best {best.value:.6f} m vs thesis {baseline_val:.6f} m "
                 f"({res['change_pct']:+.1f} %)" if spec["kind"] != "logs" else
                 f"best {best.value:.4f} vs default {baseline_val:.4f} nats/frame")
        print(f"[{label}] done: {extra}; best {best_params}", flush=True)
    if args.json_dir:
        from rover_common.jsonout import to_json_text

        d = Path(args.json_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{study_name}.json").write_text(to_json_text(res))
    return res


def run(args) -> int:
    from rover_common.jsonout import write_json

    if args.report_from:
        from .report import write_report

        path = write_report(Path(args.report_from), Path(args.report_md))
        print(f"wrote {path}")
        return 0
    _validate(args)
    if not args.filter:
        raise ConfigError("give FILTER (a name, comma-separated names or 'all')")
    if args.path:
        from gcs import controllers as ctl

        if args.filter not in ctl.SEARCH_SPACE:
            raise ConfigError(f"--path tunes a controller: one of {', '.join(ctl.SEARCH_SPACE)}, "
                              f"got {args.filter!r}")
        if args.observer:
            from filters import registry

            try:
                registry.get(args.observer)
            except KeyError as e:
                raise ConfigError(str(e.args[0])) from None
        from mocap_bridge.disturbances import load_disturbance

        if args.disturbance:
            load_disturbance(args.disturbance)
        from gcs.paths import make_path

        try:
            make_path(args.path)
        except (ValueError, KeyError) as e:
            raise ConfigError(f"--path {args.path!r}: {e}") from None
        names, cells = [args.filter], [None]
    else:
        names = _filters(args.filter)
        cells = [None] if args.log else _cells(args.cell)
    jobs = [(n, c) for c in cells for n in names]
    if len(jobs) > 1 and (args.out or args.study):
        raise ConfigError("--out and --study name one study; use --out-dir for several")
    results = [tune_one(args, n, c) for n, c in jobs]
    write_json(args, results[0] if len(results) == 1 else {"studies": results})
    return 0
