"""`rover-gcs results --from DIR [-o docs/RESULTS.md] [--run]`: the results page, generated.

`docs/RESULTS.md` is never edited by hand: every figure in it comes from a benchmark's `--json`
output in DIR (`<bench>.json`), and the page is stamped with the commit and the machine the
benchmarks ran on: `--run` writes `machine.json` before the first benchmark and
`<bench>.stamp.json` before each one (a section whose stamp differs from the page's says so);
without them, the machine at render time. `--run` first runs every benchmark of `RUNS` into DIR, one after the
other, each as its own `rover-gcs bench` process (`make results` does exactly this).
A figure quoted anywhere else in the docs goes stale; the docs link here instead.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

from rover_common.jsonout import to_json_text

# name -> extra arguments of `rover-gcs bench NAME` in a `--run`; the benches' own defaults are
# the measured configuration (their --help shows them), plots go under DIR.
RUNS: dict[str, tuple[str, ...]] = {
    "observers": ("--plots", "{dir}/plots_observers"),
    "speed": (),
    "tracking": ("--plots", "{dir}/plots_tracking"),
    "kernel": (),
    "sitl": (),
    "mocap": (),
    "sysid": (),
    "diagnose": (),
    "dart": (),
    "dart_same_day": ("--logs", "../shared/data/real/dart/91_free_driving_16_sept_2024__car_1_Datarecording_09_16_2024_10_12_05.csv",
                      "data/dart/92_free_driving_16_sept_2024__car_1_Datarecording_09_16_2024_10_27_02.csv"),
    "latency": (),
    "fleet": (),
}
BENCH_OF = {"dart_same_day": "dart"}
"""A run whose name is not its benchmark's: the benchmark it runs (paths in its arguments are
relative to the repository root, where every benchmark runs)."""
RUN_TEXT = {"dart_same_day": "the same benchmark on two free-driving runs of one day (the shared free "
                             "log and data/dart/), a same-regime pair"}
"""What such a run measures, in place of its benchmark's description."""
ROOT = Path(__file__).resolve().parents[1]
MAX_ROWS = 60


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--from", dest="src", required=True, metavar="DIR",
                   help="directory of <bench>.json files (and machine.json)")
    p.add_argument("-o", "--output", default=None, metavar="FILE",
                   help="write the page here (default: print it)")
    p.add_argument("--run", action="store_true",
                   help="first run every benchmark (" + ", ".join(RUNS) + ") with --json into DIR")
    p.add_argument("--only", default=None, metavar="NAMES",
                   help="with --run: comma list of benchmarks to run (default: all)")


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return ""


def machine_stamp() -> dict:
    """Commit, CPU and load of this machine now (for the page's header)."""
    import numpy
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))
    return {"commit": _git("rev-parse", "HEAD") or "unknown", "dirty": dirty,
            "utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "nproc": os.cpu_count(), "cpu_model": cpu,
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "python": platform.python_version(), "numpy": numpy.__version__,
            "scipy": scipy.__version__, "platform": platform.platform()}


def run_benches(d: Path, names: list[str]) -> int:
    """Run the benchmarks into `d`; returns the number that failed. The page's stamp
    (`machine.json`) is renewed when every benchmark runs or when there is none yet."""
    from rover_common.procs import command

    d.mkdir(parents=True, exist_ok=True)
    if set(names) >= set(RUNS) or not (d / "machine.json").exists():
        (d / "machine.json").write_text(to_json_text(machine_stamp()) + "\n", encoding="utf-8")
    failed = 0
    for name in names:
        stamp = machine_stamp()
        (d / f"{name}.stamp.json").write_text(to_json_text(stamp) + "\n", encoding="utf-8")
        extra = [a.format(dir=d) for a in RUNS[name]]
        bench = BENCH_OF.get(name, name)
        argv = command("rover-gcs", "bench", bench, "--json", str(d / f"{name}.json"), *extra)
        print(f"results: rover-gcs bench {bench} {' '.join(extra)}", flush=True)
        with open(d / f"{name}.out", "w", encoding="utf-8") as out:
            rc = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT).returncode
        (d / f"{name}.stamp.json").write_text(to_json_text({**stamp, "exit_code": rc}) + "\n",
                                              encoding="utf-8")
        if rc != 0:
            failed += 1
            print(f"results: bench {name} exited {rc} (see {d / (name + '.out')})", file=sys.stderr)
    return failed


def _num(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    if v is None:
        return "-"
    s = str(v)
    return s if len(s) <= 80 else s[:77] + "..."


def _flatten(o: Any, prefix: str = "", depth: int = 3) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    if isinstance(o, dict):
        for k, v in o.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, (dict, list)) and depth > 0:
                rows += _flatten(v, key, depth - 1)
            elif not isinstance(v, (dict, list)):
                rows.append((key, _num(v)))
    elif isinstance(o, list) and len(o) <= 12 and all(not isinstance(v, (dict, list)) for v in o):
        rows.append((prefix, ", ".join(_num(v) for v in o)))
    return rows


def _records(name: str, recs: list) -> list[str]:
    """A list of flat records as a table (scalar fields only); transposed (one row per field)
    when the records have more fields than there are records and more than ten."""
    cols: list[str] = []
    for r in recs:
        cols += [k for k, v in r.items() if k not in cols and not isinstance(v, (dict, list))]
    out = [f"`{name}`:", ""]
    if len(cols) > 10 and len(cols) > len(recs) and "" in cols:
        out += ["| | " + " | ".join(_num(r.get("")) for r in recs) + " |", "|---|" + "---|" * len(recs)]
        out += [f"| {c} | " + " | ".join(_num(r.get(c)) for r in recs) + " |" for c in cols if c][:MAX_ROWS]
        return out + [""]
    out += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(_num(r.get(c)) for c in cols) + " |" for r in recs[:MAX_ROWS]]
    return out + [""]


def _findings(res: dict) -> list[str]:
    out = []
    for f in res.get("findings") or []:
        if isinstance(f, dict):
            ok = f.get("reproduced", f.get("holds"))
            tag = "" if ok is None else ("[holds] " if ok else "[does NOT hold] ")
            text = f.get("text") or f.get("finding") or ""
            detail = f.get("detail") or ("" if ok else f.get("reason", ""))
            out.append(f"- {tag}{text}" + (f": {detail}" if detail else ""))
    return (["Findings:", ""] + out + [""]) if out else []


def _is_records(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(r, dict) for r in v)


def _is_table(v: Any) -> bool:
    """A mapping of row name -> flat mapping (e.g. per-parameter or per-preset results)."""
    return (isinstance(v, dict) and len(v) >= 2 and all(isinstance(r, dict) for r in v.values())
            and all(not isinstance(x, (dict, list)) for r in v.values() for x in r.values()))


def _generic(res: dict) -> list[str]:
    out = _findings(res)
    scalars: dict = {}
    for k, v in res.items():
        if k == "findings":
            continue
        if _is_records(v):
            out += _records(k, v)
        elif _is_table(v):
            out += _records(k, [{"": name, **row} for name, row in v.items()])
        elif isinstance(v, dict) and any(_is_table(x) for x in v.values()):
            for kk, vv in v.items():
                if _is_table(vv):
                    out += _records(f"{k}.{kk}", [{"": name, **row} for name, row in vv.items()])
                else:
                    scalars[f"{k}.{kk}"] = vv
        else:
            scalars[k] = v
    flat = {k: v for k, v in scalars.items() if isinstance(v, dict) and v
            and all(not isinstance(x, (dict, list)) for x in v.values())}
    if len(flat) >= 2:
        out += _records("runs", [{"": k, **v} for k, v in flat.items()])
        scalars = {k: v for k, v in scalars.items() if k not in flat}
    rows = _flatten(scalars)
    out += ["| key | value |", "|---|---|"]
    out += [f"| `{k}` | {v} |" for k, v in rows[:MAX_ROWS]]
    if len(rows) > MAX_ROWS:
        out.append(f"| ... | {len(rows) - MAX_ROWS} more in the JSON |")
    return out


def _tracking(res: dict) -> list[str]:
    from gcs.bench.observers import TITLES

    out = _findings(res)
    sweep = res.get("controller_sweep") or []
    if sweep:
        out += ["Ground-truth feedback, lateral / orientation RMSE against the interpolated path (m, rad); "
                "the thesis's in brackets:", "",
                "| controller | parameter | lateral | orientation | eq. 6.1 x_e to the nearest waypoint |",
                "|---|---|---|---|---|"]
        out += [f"| {r['controller']} | {_num(r['param'])} | {r['rmse_lateral']:.4f} "
                f"({_num(r.get('thesis_rmse_lateral'))}) | {r['rmse_orientation']:.4f} "
                f"({_num(r.get('thesis_rmse_orientation'))}) | {_num(r.get('eq61_nearest_waypoint_rmse_xe'))} |"
                for r in sweep]
        out.append("")
    for part, title in (("framework", "Framework grid (Table 6.2)"),
                        ("improper_q", "Improper prior Q (thesis 6.5)")):
        grid = res.get(part) or {}
        if not grid:
            continue
        names = list(next(iter(next(iter(grid.values())).values())))
        out += [f"{title}: lateral RMSE (estimate RMSE) in m, mean over trials:", "",
                "| controller / disturbance | " + " | ".join(TITLES.get(n, n) for n in names) + " |",
                "|---|" + "---|" * len(names)]
        for c, by_d in grid.items():
            for d, by_n in by_d.items():
                out.append(f"| {c} / {d} | " + " | ".join(
                    f"{by_n[n]['rmse_lateral']:.4f} ({by_n[n]['rmse_estimate_xy']:.4f})" for n in names) + " |")
        out.append("")
    if res.get("waypoint_spacing_study"):
        out += _records("waypoint_spacing_study", res["waypoint_spacing_study"])
    out += [f"Wall {_num(res.get('elapsed_s'))} s."]
    return out


def _observers(res: dict) -> list[str]:
    from gcs.bench.observers import TITLES

    out = [f"{res.get('trials')} trials x {res.get('steps')} steps per cell, seed {res.get('seed')}. "
           "RMSE [X,Y] mean over trials (m); the thesis's value in brackets.", ""]
    sc, th = res["scenarios"], res.get("thesis", {})
    names = list(next(iter(next(iter(sc.values())).values())))
    out.append("| scenario / disturbance | " + " | ".join(TITLES.get(n, n) for n in names) + " |")
    out.append("|---|" + "---|" * len(names))
    for s, by_d in sc.items():
        for d, by_n in by_d.items():
            best = min(v["rmse_xy_mean"] for v in by_n.values())
            cells = []
            for n in names:
                v = by_n[n]["rmse_xy_mean"]
                t = th.get(s, {}).get(d, {}).get(n)
                c = f"{v:.4f}" + (f" ({t['rmse_xy_mean']:.4f})" if t else "")
                cells.append(f"**{c}**" if v == best else c)
            out.append(f"| {s} / {d} | " + " | ".join(cells) + " |")
    out += ["", "Findings of the thesis checked on this run:", ""]
    last = None
    for f in res.get("findings", []):
        line = f"- [{'reproduced' if f['reproduced'] else 'NOT reproduced'}] {f['text']}"
        if not f["reproduced"] and f.get("reason"):
            line += ": " + ("the same reason" if f["reason"] == last else f["reason"])
            last = f["reason"]
        out.append(line)
    ours = res.get("ours_vs_best") or {}
    if ours:
        worst = max(ours.items(), key=lambda kv: kv[1]["ratio_to_best"])
        n_ok = sum(v["within_10pct"] for v in ours.values())
        out += ["", f"Ours against the best filter of each cell: within 10 % in {n_ok}/{len(ours)} "
                    f"cells (worst {worst[1]['ratio_to_best']:.3f}x, {worst[0]})."]
    out += ["", f"Wall {_num(res.get('elapsed_s'))} s, CPU {_num(res.get('cpu_s'))} s, load average "
                f"{_num(res.get('load_average'))}."]
    return out


def _speed(res: dict) -> list[str]:
    out = ["| filter | i | us/step (B=1) | us/trial-step (batched) | CPU us/step |", "|---|---|---|---|---|"]
    for n, v in res["filters"].items():
        out.append(f"| {n} | {v.get('i')} | {_num(v['us_per_step'])} | "
                   f"{_num(v['us_per_trial_step_batched'])} | {_num(v.get('cpu_us_per_step'))} |")
    ref = res.get("reference", {})
    out.append(f"| filterpy EKF | 1 | {_num(ref.get('filterpy_ekf_us_per_step'))} | - | "
               f"{_num(ref.get('filterpy_ekf_cpu_us_per_step'))} |")
    out += ["", "Ratios and targets:", ""]
    out += [f"- `{k}`: {_num(v)}" for k, v in res.get("ratios", {}).items()]
    out += [f"- target `{k}`: {'met' if v else 'NOT met'}" for k, v in res.get("targets", {}).items()]
    out += ["", f"Load average {_num(res.get('load_average'))}, wall {_num(res.get('elapsed_s'))} s."]
    return out


RENDER = {"observers": _observers, "speed": _speed, "tracking": _tracking}


def render(d: Path) -> str:
    """The results page from the JSON files in `d`."""
    from gcs.cli import BENCHES

    mfile = d / "machine.json"
    m = json.loads(mfile.read_text()) if mfile.exists() else machine_stamp()
    files = sorted(d.glob("*.json"), key=lambda p: (list(BENCHES).index(BENCH_OF.get(p.stem, p.stem))
                                                   if BENCH_OF.get(p.stem, p.stem) in BENCHES else 99, p.stem))
    files = [p for p in files if p.name != "machine.json" and not p.name.endswith(".stamp.json")]
    lines = ["# Results", "",
             "<!-- generated by `rover-gcs results` (`make results`); do not edit by hand -->", "",
             f"Generated from the benchmarks' `--json` outputs in `{d}`. Commit `{m['commit'][:12]}`"
             f"{' (with uncommitted changes)' if m.get('dirty') else ''}, {m['utc']}; "
             f"{m['nproc']} x {m['cpu_model']}, load average {', '.join(map(str, m['load_average']))} "
             f"at the start; Python {m['python']}, numpy {m['numpy']}, scipy {m.get('scipy', '?')}.",
             "", "Wall times depend on the load of the machine; ratios measured side by side in one run "
             "do not. Each section names the command that reproduces it; `make results` reruns them all "
             "and regenerates this page.", ""]
    missing = [n for n in RUNS if not (d / f"{n}.json").exists()]
    if missing:
        lines += [f"Not in this run: {', '.join(missing)} (`make results` runs every benchmark).", ""]
    if not files:
        lines.append("(no benchmark results in this directory)")
    for p in files:
        name = p.stem
        try:
            res = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            lines += [f"## {name}", "", f"(unreadable: {e})", ""]
            continue
        bench = BENCH_OF.get(name, name)
        what = RUN_TEXT.get(name) or BENCHES.get(bench, ("", ""))[1]
        extra = " ".join(a for a in RUNS.get(name, ()) if "{dir}" not in a and not a.startswith("--plots"))
        lines += [f"## {name}" + (f": {what}" if what else ""), "",
                  f"`rover-gcs bench {bench}{(' ' + extra) if extra else ''} --json {name}.json`", ""]
        sfile = d / f"{name}.stamp.json"
        if sfile.exists():
            s = json.loads(sfile.read_text())
            other = s.get("commit") != m.get("commit") or s.get("dirty") != m.get("dirty")
            lines += [f"Ran {s.get('utc')}" + (f" on commit `{s['commit'][:12]}`"
                                                 f"{' (with uncommitted changes)' if s.get('dirty') else ''}"
                                                 if other else "")
                      + f", load average {', '.join(map(str, s.get('load_average', [])))} at its start"
                      + (f"; it exited with code {s['exit_code']} (a target it checks was missed, or an "
                         f"error: see `{name}.out`)" if s.get("exit_code") else "") + ".", ""]
        try:
            lines += RENDER.get(name, _generic)(res)
        except (KeyError, TypeError, ValueError, StopIteration):
            lines += _generic(res)
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def run(args: argparse.Namespace) -> int:
    d = Path(args.src)
    if args.run:
        names = list(RUNS) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
        bad = [n for n in names if n not in RUNS]
        if bad:
            print(f"rover-gcs results: error: unknown benchmark '{bad[0]}' (known: {', '.join(RUNS)})",
                  file=sys.stderr)
            return 2
        run_benches(d, names)
    elif not d.is_dir():
        print(f"rover-gcs results: error: no such directory: {d}", file=sys.stderr)
        return 2
    page = render(d)
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(page, encoding="utf-8")
        print(f"wrote {args.output}")
    else:
        print(page, end="")
    return 0
