"""`rover-gcs bench diagnose`: the diagnosis's withheld-effect self-check.

Generates logs from our model (`synth.generate`: random manoeuvre, mocap noise, outliers and
short packet losses) with each catalogue effect at a random magnitude, with random pairs, and
with none; runs the diagnosis blind on each (held-out blocks of the same log); prints the
confusion matrix (true class x top-1 selected), the shrink, the effect-parameter error, the
false-positive rate on "none" and the pair recovery; `--json` writes everything. With
`--logs DIR` it scores labelled logs of another simulator instead (each `X.csv` with an `X.json`
holding `{"effects": {EFFECT: {PARAM: value}}}`, as `tests/indep_sim.py` writes them).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from rover_model.effects import EFFECT_PARAMS
from rover_model.vehicle import load_vehicle

from . import core, synth
from .data import prepare
from .model import DIAGNOSED
from rover_common.cli import add_flag, finite_float, int_range

TARGETS = {"top1_single": 0.90, "fp_none": 0.05, "shrink_when_correct_pct": 60.0, "pair_both": 0.70}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--per-class", type=int_range(0, 1000), default=1, help="logs per single-effect class (default 1)")
    p.add_argument("--none", type=int_range(0, 1000), default=None, help="logs without effect (default 2*per-class)")
    p.add_argument("--pairs", type=int_range(0, 1000), default=2, help="logs with two random effects (default 2)")
    add_flag(p, "--duration-s", "--duration", type=finite_float(1.0, 1e5), default=90.0,
             help="log length in s (default 90)")
    p.add_argument("--vehicle", default="dcsc_rover", help="vehicle profile (default dcsc_rover)")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=1)
    p.add_argument("--effects", default=None, help="comma list: only these single-effect classes")
    p.add_argument("--logs", default=None, metavar="DIR",
                   help="instead of generating logs: diagnose every DIR/*.csv pose log that has a DIR/<name>.json "
                        "with its true effects ({\"effects\": {EFFECT: {PARAM: value}}}, e.g. the sets of "
                        "tests/indep_sim.py, an independent simulator) and score them the same way")
    p.add_argument("--timing", action="store_true",
                   help="only the speed benchmark: one 200 s log (latency + steering offset) through the whole catalogue")
    from .cli import add_jobs_argument

    add_jobs_argument(p)


def _param_error(true: dict, found: dict) -> float:
    """Largest relative error over the effect's parameters (absolute/scale for signed ones)."""
    errs = []
    for k, tv in true.items():
        fv = found.get(k, 0.0)
        if k == "left_m":
            continue  # small by construction; reported in the JSON
        errs.append(abs(fv - tv) / max(abs(tv), 1e-9))
    return max(errs) if errs else float("nan")


def run_case(classes: tuple[str, ...], rng: np.random.Generator, params, duration: float, pmap=map) -> dict:
    eff = synth.random_effects(classes, rng)
    log = synth.generate(params, eff, duration, rng)
    g = prepare(log.t, log.pose, log.u, "pwm", source="synthetic")
    return score_case(g, params, {c: eff.of(c) for c in classes}, int(rng.integers(1 << 30)), pmap)


def score_case(g, params, true_p: dict[str, dict[str, float]], seed: int, pmap=map) -> dict:
    """Diagnose one prepared log blind and score it against its true effects."""
    classes = tuple(true_p)
    t0 = time.perf_counter()
    res = core.diagnose(g, params, opts=core.Options(seed=seed), pmap=pmap)
    el = time.perf_counter() - t0
    sel = [s["effect"] for s in res["selected"]]
    perr = {}
    for c in classes:
        found = next((s["params"] for s in res["selected"] if s["effect"] == c), None)
        if found is None:
            found = next(cc["params"] for cc in res["candidates"] if cc["effect"] == c)
        perr[c] = _param_error(true_p[c], found)
    return {"true": list(classes), "true_params": true_p, "selected": sel,
            "selected_params": {s["effect"]: s["params"] for s in res["selected"]},
            "top1": sel[0] if sel else "none", "shrink_pct": res["final"]["shrink_pct"],
            "shrink_raw_pct": res["final"].get("shrink_raw_pct"),
            "baseline_rmse_xy": res["baseline"]["rmse_xy"], "final_rmse_xy": res["final"]["rmse_xy"],
            "kstep_floor_xy": res["baseline"].get("kstep_floor_xy"),
            "noise_floor_xy": res["baseline"].get("noise_floor_xy"),
            "param_rel_error": perr, "elapsed_s": el,
            "candidates": [{k: c[k] for k in ("effect", "shrink_pct", "p_value", "significant")}
                           for c in res["candidates"]]}


def summarise(cases: list[dict]) -> dict:
    singles = [c for c in cases if len(c["true"]) == 1]
    nones = [c for c in cases if not c["true"]]
    pairs = [c for c in cases if len(c["true"]) == 2]
    correct = [c for c in singles if c["top1"] == c["true"][0]]
    shr = [c["shrink_pct"] for c in correct]
    shr_raw = [c["shrink_raw_pct"] for c in correct]
    pe = [c["param_rel_error"][c["true"][0]] for c in correct]
    return {
        "n_logs": len(cases),
        "top1_single": len(correct) / len(singles) if singles else None,
        "fp_none": (sum(1 for c in nones if c["selected"]) / len(nones)) if nones else None,
        "shrink_when_correct_pct": {"median": float(np.median(shr)), "min": float(np.min(shr)),
                                    "mean": float(np.mean(shr)),
                                    "at_least_target": float(np.mean(np.asarray(shr) >= TARGETS["shrink_when_correct_pct"]))}
        if shr else None,
        "shrink_raw_when_correct_pct": {"median": float(np.median(shr_raw)), "min": float(np.min(shr_raw)),
                                        "mean": float(np.mean(shr_raw)),
                                        "at_least_target": float(np.mean(np.asarray(shr_raw) >= TARGETS["shrink_when_correct_pct"]))}
        if shr_raw else None,
        "param_rel_error_when_correct": {"median": float(np.median(pe)), "max": float(np.max(pe)),
                                         "within_third": float(np.mean(np.asarray(pe) <= 1 / 3))} if pe else None,
        "pair_both": (sum(1 for c in pairs if set(c["true"]) <= set(c["selected"])) / len(pairs)) if pairs else None,
        "pair_any": (sum(1 for c in pairs if set(c["true"]) & set(c["selected"])) / len(pairs)) if pairs else None,
        "elapsed_per_log_s": float(np.mean([c["elapsed_s"] for c in cases])) if cases else None,
    }


def confusion(cases: list[dict]) -> tuple[list[str], list[str], list[list[int]]]:
    rows = [e for e in EFFECT_PARAMS] + ["none"]
    cols = rows
    mat = [[0] * len(cols) for _ in rows]
    for c in cases:
        if len(c["true"]) > 1:
            continue
        r = rows.index(c["true"][0] if c["true"] else "none")
        mat[r][cols.index(c["top1"])] += 1
    return rows, cols, mat


def print_confusion(rows, cols, mat, out=sys.stdout) -> None:
    ab = {e: "".join(w[0] for w in e.split("_"))[:3] for e in cols}
    ab["none"] = "0"
    print("confusion (rows: true effect, columns: top-1 selected)", file=out)
    print(f"{'':<24}" + "".join(f"{ab[c]:>5}" for c in cols), file=out)
    for r, row in zip(rows, mat):
        if sum(row) == 0:
            continue
        print(f"{r:<24}" + "".join(f"{v:>5}" for v in row), file=out)
    print("  " + ", ".join(f"{ab[c]}={c}" for c in cols), file=out)


def _print_case(i: int, n: int, c: dict, name: str = "") -> None:
    tp = ", ".join(f"{k}={v:.3g}" for e in c["true_params"].values() for k, v in e.items())
    sp = ", ".join(f"{k}={v:.3g}" for e in c["selected_params"].values() for k, v in e.items())
    ok = set(c["true"]) == set(c["selected"])
    print(f"[{i + 1}/{n}] {name}true={'+'.join(c['true']) or 'none':<42} selected="
          f"{'+'.join(c['selected']) or 'none':<42} {'OK ' if ok else 'MISS'} shrink {c['shrink_pct']:5.1f} % "
          f"(raw {c['shrink_raw_pct']:5.1f} %; gap {c['baseline_rmse_xy'] * 100:.2f} -> {c['final_rmse_xy'] * 100:.2f} cm, "
          f"floor {c['kstep_floor_xy'] * 100:.2f} cm) "
          f"({c['elapsed_s']:.0f} s)  [{tp}] -> [{sp}]", flush=True)


def report(cases: list[dict], t_all: float) -> dict:
    """Print the confusion matrix and the summary against the targets; returns the summary."""
    rows, cols, mat = confusion(cases)
    print()
    print_confusion(rows, cols, mat)
    s = summarise(cases)
    print()
    def f(v, pct=True):
        return "n/a" if v is None else (f"{100 * v:.0f} %" if pct else f"{v:.1f}")
    print(f"top-1 correct (single effects): {f(s['top1_single'])}   target >= 90 %")
    print(f"false positives on none:        {f(s['fp_none'])}   target <= 5 %")
    if s["shrink_when_correct_pct"]:
        a, r = s["shrink_when_correct_pct"], s["shrink_raw_when_correct_pct"]
        print(f"shrink when correct (model-attributable gap, headline): median {a['median']:.0f} %, "
              f"min {a['min']:.0f} %, {100 * a['at_least_target']:.0f} % of cases >= 60 %   target >= 60 %")
        print(f"shrink when correct (raw rmse, noise included):        median {r['median']:.0f} %, "
              f"min {r['min']:.0f} %, {100 * r['at_least_target']:.0f} % of cases >= 60 %")
    if s["param_rel_error_when_correct"]:
        pe = s["param_rel_error_when_correct"]
        print(f"effect parameter error:         median {100 * pe['median']:.0f} %, max {100 * pe['max']:.0f} %, "
              f"{100 * pe['within_third']:.0f} % within a third")
    print(f"pairs, both effects found:      {f(s['pair_both'])}   target >= 70 % (at least one: {f(s['pair_any'])})")
    print(f"time per log: {s['elapsed_per_log_s']:.1f} s; total {time.perf_counter() - t_all:.0f} s")
    return s


def _labelled(args, params, t_all: float, pmap) -> int:
    """`--logs DIR`: score labelled logs of another simulator."""
    import json
    from pathlib import Path

    from rover_common.jsonout import write_json
    from rover_common.pose_log import LogFormatError, read_pose_log

    from .data import prepare_log

    d = Path(args.logs)
    files = sorted(f for f in d.glob("*.csv") if f.with_suffix(".json").is_file())
    if not files:
        print(f"bench diagnose: no *.csv with a matching .json of true effects in {d}", file=sys.stderr)
        return 2
    print(f"bench diagnose: {len(files)} labelled logs from {d}", flush=True)
    cases = []
    for i, f in enumerate(files):
        try:
            truth = json.loads(f.with_suffix(".json").read_text())
            true_p = {e: {k: float(v) for k, v in ps.items()} for e, ps in truth.get("effects", {}).items()}
            bad = [e for e in true_p if e not in EFFECT_PARAMS]
            if bad:
                raise ValueError(f"unknown effect '{bad[0]}'")
            g = prepare_log(read_pose_log(f))
            c = score_case(g, params, true_p, args.seed + i, pmap)
        except (ValueError, KeyError, AttributeError, LogFormatError, json.JSONDecodeError) as exc:
            print(f"[{i + 1}/{len(files)}] {f.name}: skipped: {exc}", flush=True)
            continue
        c["log"] = str(f)
        cases.append(c)
        _print_case(i, len(files), c, f"{f.stem} ")
    s = report(cases, t_all)
    rows, cols, mat = confusion(cases)
    write_json(args, {"summary": s, "targets": TARGETS, "confusion": {"rows": rows, "cols": cols, "matrix": mat},
                      "cases": cases, "setup": {"logs": str(d), "vehicle": args.vehicle},
                      "elapsed_s": time.perf_counter() - t_all})
    return 0


TIMING_TARGET_S = 20.0
"""Wall time target of `--timing` (the 200 s log through the whole diagnosis, s)."""


def _timing(args, params, pmap) -> int:
    from rover_common.jsonout import write_json

    from .cli import n_jobs

    rng = np.random.default_rng(args.seed)
    eff = synth.random_effects(("latency", "steering_offset"), rng)
    log = synth.generate(params, eff, 200.0, rng)
    t0 = time.perf_counter()
    g = prepare(log.t, log.pose, log.u, "pwm", source="synthetic-200s")
    res = core.diagnose(g, params, progress=lambda s_: print("  " + s_, flush=True), pmap=pmap)
    el = time.perf_counter() - t0
    sel = [s_["effect"] for s_ in res["selected"]]
    print(f"200 s log at 50 Hz ({len(log.t)} rows), {len(res['candidates'])} candidates + forward selection: "
          f"{el:.1f} s wall with {n_jobs(args.jobs)} worker process(es) ; selected {'+'.join(sel) or 'none'} "
          f"(true: latency {eff.delay_s:.3f} s, steering_offset {eff.offset_rad:.3f} rad)")
    from rover_common.progress import target_line, target_met
    print(target_line("bench diagnose --timing wall time", el, TIMING_TARGET_S, "s",
                      higher_is_better=False))
    write_json(args, {"elapsed_s": el, "jobs": n_jobs(args.jobs), "target_s": TIMING_TARGET_S,
                      "target_met": target_met(el, TIMING_TARGET_S, higher_is_better=False), "rows": int(len(log.t)), "selected": sel,
                      "true": {"delay_s": eff.delay_s, "offset_rad": eff.offset_rad},
                      "final": res["final"], "baseline": res["baseline"]})
    return 0


def run(args: argparse.Namespace) -> int:
    from .cli import process_map

    with process_map(args.jobs) as pmap:
        return _run(args, pmap)


def _run(args: argparse.Namespace, pmap) -> int:
    from rover_common.jsonout import write_json

    t_all = time.perf_counter()
    params = load_vehicle(args.vehicle)
    if args.timing:
        return _timing(args, params, pmap)
    if args.logs:
        return _labelled(args, params, t_all, pmap)
    rng = np.random.default_rng(args.seed)
    names = list(DIAGNOSED) if not args.effects else [s.strip() for s in args.effects.split(",")]
    bad = [n for n in names if n not in DIAGNOSED]
    if bad:
        print(f"bench diagnose: unknown effect '{bad[0]}' (known: {', '.join(DIAGNOSED)})", file=sys.stderr)
        return 2
    classes: list[tuple[str, ...]] = []
    for _ in range(args.per_class):
        classes += [(n,) for n in names]
    classes += [()] * (2 * args.per_class if args.none is None else args.none)
    all_names = list(DIAGNOSED)
    for _ in range(args.pairs):
        a, b = rng.choice(len(all_names), size=2, replace=False)
        classes.append((all_names[a], all_names[b]))
    print(f"bench diagnose: {len(classes)} logs of {args.duration_s:g} s "
          f"({args.per_class}/effect, {classes.count(())} none, {args.pairs} pairs)", flush=True)
    cases = []
    for i, cl in enumerate(classes):
        c = run_case(cl, np.random.default_rng(rng.integers(1 << 62)), params, args.duration_s, pmap)
        cases.append(c)
        _print_case(i, len(classes), c)
    s = report(cases, t_all)
    rows, cols, mat = confusion(cases)
    write_json(args, {"summary": s, "targets": TARGETS, "confusion": {"rows": rows, "cols": cols, "matrix": mat},
                      "cases": cases, "setup": {"duration_s": args.duration_s, "vehicle": args.vehicle,
                                                "seed": args.seed, "effect_ranges": synth.EFFECT_RANGES,
                                                "disturbance": "noise var U(1e-6,1e-5) m^2/rad^2, 0.5 % outliers "
                                                               "var 1e-2, loss 1 %/10 Hz sample for 0.3 s, 50 Hz",
                                                "nominal_spread": 0.1},
                      "elapsed_s": time.perf_counter() - t_all})
    return 0
