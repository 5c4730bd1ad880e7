"""`rover-gcs bench dart`: the diagnosis and the identification on the shared DART logs.

For every ordered pair of the logs in `shared/data/real/dart/` (`--logs DIR`) it identifies on
one and validates on the other, the way `rover-gcs diagnose A --validate B` does, and records
the selected effects with their parameters and standard errors, the held-out 2-s-ahead error
before and after them and its shrink, the "unexplained" verdict, the share of the held-out
windows and of their error outside the identification log's regimes, wall and CPU time. Beside the
pairs (and apart from the target lines) it diagnoses each log on its own held-out blocks, the way
`rover-gcs diagnose A` does: the same day and the same regimes on both sides. It then
times `rover-gcs import dart` + `rover-gcs sysid --vehicle dart_jetracer` on each log. It prints
our parameters beside the DART authors' (`dart_authors.yaml`) and the target lines: held-out
shrink >= 50 %, >= 3 documented effects within 30 % of the authors' values, diagnose <= 120 s
and sysid <= 60 s per log. Last, apart from the targets, it scores the authors' own published
model (`dart_reference`: their structure and values) on each log's held-out windows, the ones a
pair validated on that log scores, whole and with each of its terms ablated in turn: how far a
model of this car can go on these windows, and which terms carry it.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

from rover_common.cli import finite_float

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_LOGS = ROOT.parent / "shared" / "data" / "real" / "dart"
AUTHORS = Path(__file__).with_name("dart_authors.yaml")
TARGETS = {"shrink_pct": 50.0, "n_within": 3, "within_rel": 0.30, "diagnose_s": 120.0, "sysid_s": 60.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rover_common.pool import add_jobs_argument

    p.add_argument("--logs", nargs="+", default=[str(DEFAULT_LOGS)], metavar="PATH",
                   help="raw DART CSVs, or directories of them (default: ROOT/../shared/data/real/dart)")
    p.add_argument("--pairs", choices=("all", "rotation"), default="all",
                   help="all ordered pairs (identify on A, validate on B), or the rotation A->B, B->C, C->A "
                        "(default all)")
    p.add_argument("--max-s", type=finite_float(1.0, 1e5), default=None,
                   help="use only the first this many seconds of each log (default: whole logs)")
    p.add_argument("--no-sysid", action="store_true", help="skip the sysid timing")
    p.add_argument("--no-within", action="store_true",
                   help="skip the within-log diagnoses (each log on its own held-out blocks)")
    p.add_argument("--no-joint", action="store_true",
                   help="skip the leave-one-out diagnoses (each log validating the others identified on "
                        "together; with three or more logs)")
    p.add_argument("--no-reference", action="store_true",
                   help="skip the authors' published model on the same held-out windows")
    p.add_argument("--effects", default=None, metavar="LIST",
                   help="comma list of the candidates (default: the diagnosis's, every entry but the "
                        "on-request ones); +NAME adds an entry to the default list")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_jobs_argument(p)


def candidate_list(spec: str | None) -> tuple[str, ...]:
    """The candidates of `--effects` (None: the diagnosis's default); ValueError names an
    unknown entry."""
    from .core import Options
    from .model import DIAGNOSED

    default = tuple(Options().effects)
    if not spec:
        return default
    items = [s.strip() for s in spec.split(",") if s.strip()]
    add = [s[1:] for s in items if s.startswith("+")]
    names = [s for s in items if not s.startswith("+")]
    out = tuple(dict.fromkeys((names or list(default)) + add))
    bad = [e for e in out if e not in DIAGNOSED]
    if bad:
        raise ValueError(f"unknown effect '{bad[0]}' (known: {', '.join(DIAGNOSED)})")
    return out


# ---------------------------------------------------------------- pure parts

AUTHOR_KEYS = {"name", "value", "unit", "param", "measured", "effect", "documented", "note"}
"""The keys of one `values:` entry of `dart_authors.yaml` (`name` and `value` required)."""


def load_authors(path: str | Path = AUTHORS) -> dict:
    """`dart_authors.yaml`; ConfigError naming the entry and key for an unknown or missing key."""
    from rover_common.config import ConfigError, load_yaml

    data = load_yaml(path)
    for i, a in enumerate(data.get("values") or []):
        where = f"{path}: values[{i}]" + (f" ({a['name']})" if isinstance(a, dict) and "name" in a else "")
        if not isinstance(a, dict):
            raise ConfigError(f"{where}: not a mapping")
        unknown = sorted(set(a) - AUTHOR_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(AUTHOR_KEYS))})")
        for k in ("name", "value"):
            if k not in a:
                raise ConfigError(f"{where}: missing key {k!r}")
    return data


def our_values(pair: dict, key: str = "selected") -> dict[str, float]:
    """`EFFECT.PARAM` -> value of the selected effects (`key="candidates"`: of every catalogue
    candidate, each fitted alone) of one pair, plus `nominal.PARAM` of the nominal fit and the
    asymmetric map's smaller/larger limit (`min_limit_rad`, `max_limit_rad`). A nominal
    parameter at a bound of its fit (`nominal_at_bound`) has no value of the data's: left out."""
    bounded = set(pair.get("nominal_at_bound", ()))
    out = {f"nominal.{k}": float(v) for k, v in (pair.get("nominal") or {}).items() if k not in bounded}
    for s in pair.get(key, []):
        for k, v in s["params"].items():
            out[f"{s['effect']}.{k}"] = float(v)
        if s["effect"] == "steering_asymmetric":
            lims = [float(s["params"].get("delta_left_max_rad", 0.0)), float(s["params"].get("delta_right_max_rad", 0.0))]
            out["steering_asymmetric.min_limit_rad"] = min(lims)
            out["steering_asymmetric.max_limit_rad"] = max(lims)
    return out


def compare(authors: list[dict], pairs: list[dict], within: float = TARGETS["within_rel"],
            measured: Optional[dict] = None) -> list[dict]:
    """One row per authors' value and source: our value on each pair where the effect was
    selected (None elsewhere), their median, its relative error and whether it counts as found
    within `within` (selected on at least half of the pairs, median within `within` of the
    authors' value).

    An authors' entry with `measured: NAME` is also compared with `measured[NAME]`, a list of
    values measured outside the diagnosis (per log and stream, `stream_rows`, or one from the
    logs pooled, `geometry_rows`, `drive_rows`; None where none could be measured): a row of
    its own (named "<name>, measured" where the entry also has a diagnosis `param`) that counts
    as found when at least half of them exist and their median is within `within`. Each row
    carries the documented effect it belongs to (the entry's `effect`, else its name), the
    authors' value it compares with (`value`: the entry's name) and whether the issue lists the
    effect (`documented`; `effects_within`)."""
    rows = []
    vals = [our_values(p) for p in pairs]
    cand = [our_values(p, "candidates") for p in pairs]
    measured = measured or {}

    def row(a, name, ours, alone, meas):
        par = None if meas else a.get("param")
        note = a.get("note", "")
        if par and par.startswith("nominal."):
            n_b = sum(par.split(".", 1)[1] in p.get("nominal_at_bound", ()) for p in pairs)
            if n_b:
                note = "; ".join(x for x in (note, f"at a bound of the nominal fit on {n_b} of {len(pairs)} "
                                                    "pairs (left out)") if x)
        got = [x for x in ours if x is not None and math.isfinite(x)]
        med = statistics.median(got) if got else None
        rel = abs(med - a["value"]) / abs(a["value"]) if med is not None and a["value"] else None
        often = bool(ours) and len(got) * 2 >= len(ours)
        return {"name": name, "value": a["name"], "effect": a.get("effect", a["name"]),
                "documented": bool(a.get("documented", True)),
                "authors": a["value"], "unit": a.get("unit", ""), "param": par, "measured": meas,
                "ours_per_pair": ours, "selected_in": len(got), "pairs": len(ours), "ours_median": med,
                "rel_error": rel, "fitted_alone_median": statistics.median(alone) if alone else None,
                "within": bool((par or meas) and often and rel is not None and rel <= within),
                "note": note}

    for a in authors:
        par, meas = a.get("param"), a.get("measured")
        has_meas = meas is not None and meas in measured
        if par or not has_meas:
            ours = [v.get(par) if par else None for v in vals]
            alone = [x for x in (v.get(par) if par else None for v in cand) if x is not None and math.isfinite(x)]
            rows.append(row(a, a["name"], ours, alone, None))
        if has_meas:
            rows.append(row(a, f"{a['name']}, measured" if par else a["name"], list(measured[meas]), [], meas))
    return rows


def effects_within(comparison: list[dict]) -> tuple[list[str], list[str]]:
    """The documented effects (rows grouped by `effect`; those the issue lists, `documented`)
    each of whose authors' values is within on at least one of its rows (the diagnosis's or a
    measurement's), and those some but not all of whose values are (each with its values
    within, for a person)."""
    groups: dict[str, dict[str, list[dict]]] = {}
    for c in comparison:
        if c.get("documented", True):
            groups.setdefault(c.get("effect", c["name"]), {}).setdefault(c.get("value", c["name"]), []).append(c)
    full, part = [], []
    for name, values in groups.items():
        ok = [v for v, rows in values.items() if any(c["within"] for c in rows)]
        if ok and len(ok) == len(values):
            full.append(name)
        elif ok:
            part.append(f"{name} ({len(ok)} of its {len(values)} values: {', '.join(ok)})")
    return full, part


MEASURED_TEXT = {"stream_lag": "measured from the on-board streams, per log and stream",
                 "marker_ahead": "measured from the poses, the logs pooled (gcs.ident.marker_geometry)",
                 "marker_yaw_offset": "measured from the poses, the logs pooled (gcs.ident.marker_geometry)",
                 **{k: "measured from the poses and commands, the logs pooled (gcs.ident.drive_force)"
                    for k in ("drive_deadband", "drive_lag", "drive_gain", "drive_coulomb", "drive_v_free")}}
"""How a `measured` entry's values were obtained, for the tables and findings."""


def _measure_rows(logs: dict, measure) -> dict:
    """`measure` (a list of PoseLogs -> dict) per log ({"log", ...} each) and for the logs pooled
    (one car, one Vicon object)."""
    return {"per_log": [{"log": name, **measure([lg])} for name, lg in logs.items()],
            "pooled": {"log": "+".join(logs), **measure(list(logs.values()))}}


def _measure_table(rows: dict, text) -> str:
    rows = rows["per_log"] + [rows["pooled"]]
    w = max(len(r["log"]) for r in rows) + 2
    return "\n".join(f"  {r['log']:<{w}}" + text(r) for r in rows)


def geometry_rows(logs: dict) -> dict:
    """Where the Vicon point sits ahead of the rear axle and its heading offset
    (`gcs.importers.geometry`) for `logs` (name -> PoseLog): per log (the `MarkerGeometry`
    fields or an `error` each) and from the logs pooled."""
    from gcs.importers import geometry

    return _measure_rows(logs, geometry)


def geometry_measured(geo: dict) -> dict:
    """`compare`'s measured values of the pooled geometry."""
    g = geo["pooled"]
    return {"marker_ahead": [g.get("ahead_m")], "marker_yaw_offset": [g.get("yaw_offset_rad")]}


def drive_rows(logs: dict) -> dict:
    """The throttle's dead band and lag and the longitudinal forces (`gcs.importers.drive`) for
    `logs` (name -> PoseLog): per log (the `DriveForce` fields or an `error` each: one log rarely
    separates every term) and from the logs pooled."""
    from gcs.importers import drive

    return _measure_rows(logs, drive)


def drive_measured(drv: dict) -> dict:
    """`compare`'s measured values of the pooled drive force."""
    g = drv["pooled"]
    return {"drive_deadband": [g.get("deadband")], "drive_lag": [g.get("lag_s")], "drive_gain": [g.get("gain_n")],
            "drive_coulomb": [g.get("coulomb_n")], "drive_v_free": [g.get("v_free_mps")]}


def stream_rows(name: str, lg) -> list[dict]:
    """How far each on-board stream of the DART log `lg` (a PoseLog named `name`) lags its
    Vicon pose (`gcs.ident.stream_lag`, as `rover-gcs import dart` prints it): one row per
    stream, `lag_s` None with an `error` where it could not be estimated."""
    from gcs.importers import stream_lags

    return [{"log": name, "stream": k, **({"lag_s": None, **v} if "error" in v else v)}
            for k, v in stream_lags(lg).items()]


def _stream_table(rows: list[dict]) -> str:
    from gcs.importers import lag_text

    w = max((len(r["log"]) for r in rows), default=0) + 2
    return "\n".join(f"  {r['log']:<{w}}" + lag_text(r["stream"], r) for r in rows)


WITHIN_TEXT = "within-log held-out shrink (each log's own held-out blocks; not a target)"
JOINT_TEXT = ("leave-one-out held-out shrink (identified on the other logs together, validated on "
              "this one; not the target's pair protocol)")


def within_summary(within: list[dict], comparison: list[dict] = (), text: str = WITHIN_TEXT) -> dict:
    """The within-log (or leave-one-out) diagnoses in one line: {"text", "detail",
    "median_shrink_pct", "documented_within"} (not a target: the issue's targets are on pairs
    of logs of other days); `comparison`: `compare` of those runs."""
    sh = [w["shrink_pct"] for w in within if w.get("shrink_pct") is not None]
    med = statistics.median(sh) if sh else float("nan")
    def label(w):
        v = w.get("validate", "(own blocks)")
        return w["ident"] if v == "(own blocks)" else f"{w['ident']} -> {v}"
    per = ", ".join(f"{label(w)} {w['shrink_pct']:.0f} % ({w['before_rmse_xy'] * 100:.1f} -> "
                    f"{w['after_rmse_xy'] * 100:.1f} cm: " + (" + ".join(s["effect"] for s in w["selected"]) or "nothing") + ")"
                    for w in within if w.get("shrink_pct") is not None)
    return {"text": text,
            "detail": f"median {med:.0f} % (per log: {per or 'none'})", "median_shrink_pct": med,
            "documented_within": effects_within(comparison)[0]}


COVERED_TEXT = ("held-out shrink where the identification log drove (the pairs' windows inside its operating "
                "points, `coverage`; not a target)")


def covered_summary(pairs: list[dict]) -> Optional[dict]:
    """The pairs' shrink on their covered held-out windows in one line: {"text", "detail",
    "median_shrink_pct"}; None when no pair has covered windows."""
    rows = [p for p in pairs if p.get("covered_shrink_pct") is not None]
    if not rows:
        return None
    med = statistics.median(p["covered_shrink_pct"] for p in rows)
    per = ", ".join(f"{p['ident']}->{p['validate']} {p['covered_shrink_pct']:.0f} % on "
                    f"{(1 - p['outside_ident_window_share']) * 100:.0f} % of its windows" for p in rows)
    return {"text": COVERED_TEXT, "detail": f"median {med:.0f} % (per pair: {per})", "median_shrink_pct": med}


def verdicts(pairs: list[dict], comparison: list[dict], sysid: list[dict], targets: dict = TARGETS) -> list[dict]:
    """The target lines as findings: {"text", "holds", "detail"}."""
    out = []
    sh = [p["shrink_pct"] for p in pairs if p.get("shrink_pct") is not None]
    med = statistics.median(sh) if sh else float("nan")
    per = ", ".join(f"{p['ident']}->{p['validate']} {p['shrink_pct']:.0f} %" for p in pairs
                    if p.get("shrink_pct") is not None)
    out.append({"text": f"held-out shrink >= {targets['shrink_pct']:g} %",
                "holds": bool(sh) and med >= targets["shrink_pct"],
                "detail": f"median {med:.0f} % (per pair: {per or 'none'})"})
    full, part = effects_within(comparison)
    def listed(rows):
        return "; ".join(f"{c['name']} ({c['param'] or MEASURED_TEXT.get(c.get('measured'), 'measured')}: ours "
                         f"{c['ours_median']:.4g}, authors {c['authors']:g}, {c['rel_error'] * 100:.0f} %)" for c in rows)
    ok = [c for c in comparison if c["within"] and c.get("documented", True)]
    other = [c for c in comparison if c["within"] and not c.get("documented", True)]
    out.append({"text": f">= {targets['n_within']} documented effects within {targets['within_rel'] * 100:g} % "
                        f"of the authors' values",
                "holds": len(full) >= targets["n_within"],
                "detail": f"{len(full)} with every value within: {', '.join(full) or 'none'}"
                          + (f"; partly: {'; '.join(part)}" if part else "") + f". Values within: {listed(ok) or 'none'}"
                          + (f". Also within, of values the issue does not list among the documented effects "
                             f"(not counted): {listed(other)}" if other else "")})
    by_log: dict[str, float] = {}
    for p in pairs:
        by_log[p["ident"]] = max(by_log.get(p["ident"], 0.0), p["wall_s"])
    if by_log:
        worst = max(by_log.values())
        out.append({"text": f"diagnose <= {targets['diagnose_s']:g} s per log",
                    "holds": worst <= targets["diagnose_s"],
                    "detail": f"slowest {worst:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in by_log.items()) + ")"})
    if sysid:
        worst = max(s["wall_s"] for s in sysid)
        out.append({"text": f"sysid <= {targets['sysid_s']:g} s per log", "holds": worst <= targets["sysid_s"],
                    "detail": f"slowest {worst:.0f} s (" + ", ".join(f"{s['log']} {s['wall_s']:.0f} s" for s in sysid) + ")"})
    return out


def pair_list(names: list[str], mode: str) -> list[tuple[str, str]]:
    """Ordered (identify, validate) pairs: all of them, or each log validated on the next."""
    if mode == "rotation":
        n = len(names)
        return [(names[i], names[(i + 1) % n]) for i in range(n)] if n > 2 else [(names[0], names[1])]
    return [(a, b) for a in names for b in names if a != b]


def _kind(stem: str) -> Optional[str]:
    return next((v for k, v in SHORT.items() if k in stem), None)


def short_name(path: str | Path) -> str:
    """`81_throttle_ramps_..._steering_025_ramp.csv` -> `throttle`, `91_free_driving_...` -> `free`,
    `steering_identification_...` -> `steering` (the first key of `SHORT` in the name); with
    another log of the same kind beside it, the recording's time is added (`free@10:27:02`)."""
    path = Path(path)
    kind = _kind(path.stem)
    if kind is None:
        return path.stem[:16]
    when = re.search(r"_\d\d_\d\d_\d{4}_(\d\d)_(\d\d)_(\d\d)", path.stem)   # _MM_DD_YYYY_hh_mm_ss
    if when and sum(1 for q in path.parent.glob("*.csv") if _kind(q.stem) == kind) > 1:
        return f"{kind}@{':'.join(when.groups())}"
    return kind


SHORT = {"throttle_ramps": "throttle", "free_driving": "free", "steering_identification": "steering"}


# ---------------------------------------------------------------- measurement

def reference_log(path: Path, params) -> dict:
    """The authors' published model (`dart_reference`) on all of one log's held-out windows,
    whole and with each term ablated, and all its values in our integrator
    (`catalogue_rmse_xy`, `dart_reference.score_catalogue`), timed."""
    from . import dart_reference as R
    from .cli import _read, _vehicle
    from .data import prepare_log

    w0 = time.perf_counter()
    lg = _read(str(path))
    g = prepare_log(lg, None)
    r = R.score_log(g, params)
    ours = R.score_catalogue(g, _vehicle(None, lg.units), params)
    return {"log": short_name(path), **r, "catalogue_rmse_xy": ours["rmse_xy"],
            "catalogue_rmse_yaw": ours["rmse_yaw"], "wall_s": time.perf_counter() - w0}


def reference_params(authors: dict):
    """The authors' whole model from `dart_authors.yaml`'s `model:` (unknown or missing keys are
    errors naming them)."""
    from rover_common.config import ConfigError, from_mapping

    from .dart_reference import ReferenceParams

    try:
        return from_mapping(ReferenceParams, authors.get("model"))
    except (ConfigError, ValueError) as e:
        raise ConfigError(f"{AUTHORS}: model: {e}") from None


REFERENCE_TEXT = ("the authors' published model on the same held-out windows (fitted by them on their "
                  "own data; not a target)")


def reference_summary(rows: list[dict]) -> Optional[dict]:
    """One line: the authors' model's error per log and the shrink it has over our nominal
    model on each pair (median), and that of their values held as catalogue entries in our
    integrator where those were scored; `rows` from `reference_rows`."""
    if not rows:
        return None

    def shrinks(key: str) -> tuple[float, str]:
        got = [r for r in rows if r.get(key) is not None]
        med = statistics.median([r[key] for r in got]) if got else float("nan")
        return med, ", ".join(f"{r['ident']}->{r['log']} {r[key]:.0f} %" for r in got) or "none"

    med, pairs = shrinks("authors_model_shrink_pct")
    per = ", ".join(dict.fromkeys(f"{r['log']} {r['authors_model_rmse_xy'] * 100:.1f} cm" for r in rows))
    ours = ", ".join(dict.fromkeys(f"{r['log']} {r['catalogue_whole_rmse_xy'] * 100:.1f} cm" for r in rows
                                   if r.get("catalogue_whole_rmse_xy") is not None))
    if ours:
        per += f" (all its values in our integrator, nothing fitted: {ours})"
    out = {"text": REFERENCE_TEXT, "median_shrink_pct": med,
           "detail": f"{per}; its shrink over our nominal model, median {med:.0f} % (per pair: {pairs})"}
    if any(r.get("catalogue_shrink_pct") is not None for r in rows):
        cmed, cpairs = shrinks("catalogue_shrink_pct")
        out["catalogue_median_shrink_pct"] = cmed
        out["detail"] += f"; {CATALOGUE_TEXT}: median {cmed:.0f} % (per pair: {cpairs})"
    return out


CATALOGUE_TEXT = ("their values held as our catalogue entries (dart_reference.catalogue_effects), our nominal "
                  "refitted around them on the identification log")


def reference_rows(refs: list[dict], pairs: list[dict], held: list[dict] = ()) -> list[dict]:
    """One row per pair validated on a log the authors' model was scored on: its held-out
    error beside our nominal and final errors there, its shrink over our nominal, and the error
    and shrink of our model with the authors' values held (`held`: `diagnose_pair` runs with
    `catalogue_effects` and no candidates; None where not run), and of all the authors' values in
    our integrator (`catalogue_whole_rmse_xy`, nothing fitted). One row with `ident` None for a
    log no pair validated on."""
    rows = []
    for r in refs:
        on = [p for p in pairs if p["validate"] == r["log"]] or [None]
        for p in on:
            before = p["before_rmse_xy"] if p else None
            h = next((x["before_rmse_xy"] for x in held
                      if p and x["ident"] == p["ident"] and x["validate"] == r["log"]), None)
            rows.append({"log": r["log"], "ident": p["ident"] if p else None,
                         "authors_model_rmse_xy": r["rmse_xy"],
                         "catalogue_whole_rmse_xy": r.get("catalogue_rmse_xy"), "ours_nominal_rmse_xy": before,
                         "ours_final_rmse_xy": p["after_rmse_xy"] if p else None,
                         "authors_model_shrink_pct": 100.0 * (1.0 - r["rmse_xy"] / before) if before else None,
                         "catalogue_rmse_xy": h,
                         "catalogue_shrink_pct": 100.0 * (1.0 - h / before) if before and h is not None else None})
    return rows


def reference_ablations(refs: list[dict]) -> list[dict]:
    """One row per ablated term: what it does and the authors' model's error (m) on each log
    without it."""
    from .dart_reference import ABLATIONS

    return [{"term": name, "what": text, **{r["log"]: r["ablations"][name]["rmse_xy"] for r in refs}}
            for name, (text, _) in ABLATIONS.items() if all(name in r["ablations"] for r in refs)] if refs else []


def _reference_table(refs: list[dict], rows: list[dict], ablations: list[dict]) -> str:
    """The printed reference table, from `reference_rows` and `reference_ablations`."""
    logs = [r["log"] for r in refs]
    w = max([12] + [len(n) + 2 for n in logs])
    head = f"{'':<44}" + "".join(f"{n:>{w}}" for n in logs)
    lines = [head, "-" * len(head),
             f"{'authors model (cm)':<44}" + "".join(f"{r['rmse_xy'] * 100:>{w}.1f}" for r in refs),
             f"{'all their values in our integrator (cm)':<44}"
             + "".join(f"{r['catalogue_rmse_xy'] * 100:>{w}.1f}" for r in refs)]
    for a in sorted({r["ident"] for r in rows if r["ident"] is not None}):
        cells = []
        for log in logs:
            r = next((x for x in rows if x["ident"] == a and x["log"] == log), None)
            cells.append(f"{r['ours_nominal_rmse_xy'] * 100:>6.1f}/{r['ours_final_rmse_xy'] * 100:<5.1f}"
                         if r else "-")
        lines.append(f"{'ours from ' + a + ', nominal/final (cm)':<44}" + "".join(f"{c:>{w}}" for c in cells))
        held = [next((f"{x['catalogue_rmse_xy'] * 100:.1f}" for x in rows if x["ident"] == a and x["log"] == log
                      and x.get("catalogue_rmse_xy") is not None), "-") for log in logs]
        if any(c != "-" for c in held):
            name = "  with the authors' values held (cm)"
            lines.append(f"{name:<44}" + "".join(f"{c:>{w}}" for c in held))
    lines.append("without one term of the authors' model (cm):")
    for ab in ablations:
        lines.append(f"  {ab['term']:<42}" + "".join(f"{ab[log] * 100:>{w}.1f}" for log in logs))
        lines.append(f"    {ab['what']}")
    return "\n".join(lines)


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def log_paths(specs: list[str]) -> list[Path]:
    """The DART CSVs of `--logs`: files as given, directories' `*.csv` sorted; each once."""
    out: list[Path] = []
    for spec in specs:
        p = Path(spec)
        for q in (sorted(p.glob("*.csv")) if p.is_dir() else [p] if p.is_file() else []):
            if q.resolve() not in {x.resolve() for x in out}:
                out.append(q)
    return out


def _truncate(path: Path, max_s: float | None, tmp: Path) -> Path:
    """The first `max_s` seconds of a DART CSV (by its Vicon clock) in `tmp`, or a link there to
    the file itself: the run's logs then sit in one directory, where `short_name` tells two of
    one kind apart."""
    out = tmp / path.name
    if max_s is None:
        out.symlink_to(path.resolve())
        return out
    import csv

    with open(path, encoding="utf-8", newline="") as fi, open(out, "w", encoding="utf-8", newline="") as fo:
        r, w = csv.reader(fi), csv.writer(fo)
        head = next(r)
        w.writerow(head)
        it = head.index("vicon time")
        t0 = None
        for row in r:
            try:
                t = float(row[it])
            except (ValueError, IndexError):
                w.writerow(row)
                continue
            t0 = t if t0 is None else t0
            if t - t0 > max_s:
                break
            w.writerow(row)
    return out


def diagnose_pair(a, b: Optional[Path], jobs, effects: tuple[str, ...] | None = None,
                  held: Optional[dict] = None) -> dict:
    """`rover-gcs diagnose A --validate B` (b None: `rover-gcs diagnose A`, every third block of A
    held out; `a` a list: `rover-gcs diagnose A1 A2 ... --validate B`, the runs identified on
    together), in-process: the same reading, joining, profile and core calls; `effects` the
    candidates (None: the diagnosis's), `held` {effect: contract parameters} held in the model
    (`--with-effects`)."""
    from rover_common.pool import process_map
    from rover_common.pose_log import join_logs

    from . import core
    from .cli import MEASURED_DRIVE_LABEL, _read, _vehicle, measured_drive
    from .data import prepare_log

    w0, c0 = time.perf_counter(), _cpu()
    idents = list(a) if isinstance(a, (list, tuple)) else [a]
    reads = [_read(str(x)) for x in idents]
    log, val = join_logs(reads), (_read(str(b)) if b is not None else None)
    base = _vehicle(None, log.units)
    effects = tuple(core.Options().effects if effects is None else effects)
    g, gv = prepare_log(log, None), (prepare_log(val, None) if val is not None else None)
    measured, why_not = (measured_drive(reads, base, set(held or {})) if val is not None else
                         measured_drive([log], base, set(held or {}), core.split_blocks(g)[0]))
    opts = core.Options(effects=effects, fixed=core.fixed_internal(held or {}), measured=measured,
                        measured_label=MEASURED_DRIVE_LABEL)
    with process_map(jobs, len(effects)) as pmap:
        res = core.diagnose(g, base, gv, opts, None, pmap)
    wall, cpu = time.perf_counter() - w0, _cpu() - c0
    nom = res["nominal"]["params"]
    cov = res["where"]["coverage"]["joint"]
    unexpl = [s for s in res["sentences"] if s.startswith("Unexplained") or "nothing left" in s.lower()
              or s.startswith("No catalogue effect")]
    return {"ident": "+".join(short_name(x) for x in idents), "validate": short_name(b) if b is not None else "(own blocks)",
            "selected": [{"effect": s["effect"], "params": s["params"], "stderr": s.get("stderr", {}),
                          "measured": bool(s.get("measured"))} for s in res["selected"]],
            "candidates": [{"effect": c["effect"], "params": c["params"], "shrink_pct": c["shrink_pct"],
                            "p_value": c["p_value"], "significant": c["significant"]} for c in res["candidates"]],
            "nominal": {k: nom[k] for k in ("tau_delta", "K_delta", "tau_omega") if k in nom},
            "nominal_at_bound": list(res["nominal"].get("at_bound", [])),
            "before_rmse_xy": res["baseline"]["rmse_xy"], "after_rmse_xy": res["final"]["rmse_xy"],
            "before_gap_xy": res["baseline"]["gap_xy"], "after_gap_xy": res["final"]["gap_xy"],
            "shrink_pct": res["final"]["shrink_pct"], "shrink_raw_pct": res["final"]["shrink_raw_pct"],
            "unexplained": bool(res["unexplained"]["unexplained"]),
            # the nominal model's held-out error outside the identification data's regimes
            "outside_ident_window_share": cov["window_share"], "outside_ident_error_share": cov["error_share"],
            # the shrink on the held-out windows the identification log's operating points cover
            "covered_shrink_pct": res["final"]["covered"]["shrink_pct"],
            "nothing_left": bool(res["unexplained"]["nothing_left"]),
            "verdict": unexpl[-1] if unexpl else (res["sentences"][-1] if res["sentences"] else ""),
            "measured": res["measured"], "measured_drive": why_not,
            "sentences": res["sentences"], "wall_s": wall, "cpu_s": cpu}


def sysid_log(path, tmp: Path, validate=()) -> dict:
    """`rover-gcs import dart` then `rover-gcs sysid --vehicle dart_jetracer` on one log (or
    several together: `path` a list), validated on each of `validate`, in-process, timed:
    {"log", "exit_code", "wall_s", "cpu_s", "verdict", "kstep_xy" (the fit's 1-s-ahead error,
    m), "validation": [{"log", "kstep_xy", "free_run_xy"}]}."""
    import json

    from gcs.importers import dart_to_pose_log
    from gcs.sysid import cli as sysid_cli

    paths = list(path) if isinstance(path, (list, tuple)) else [path]
    w0, c0 = time.perf_counter(), _cpu()

    def pose_of(p: Path) -> Path:
        out = tmp / "pose" / (p.stem + ".pose.csv")   # apart from the logs, whose kinds short_name counts
        if not out.exists():
            out.parent.mkdir(exist_ok=True)
            dart_to_pose_log(p, out)
        return out
    poses = [pose_of(Path(p)) for p in paths]
    vals = [pose_of(Path(v)) for v in validate]
    name = "+".join(short_name(p) for p in paths)
    out = tmp / (name + ".sysid.json")
    p = argparse.ArgumentParser()
    sysid_cli.add_arguments(p)
    p.add_argument("--json", default=None)
    args = p.parse_args([*map(str, poses), "--vehicle", "dart_jetracer", "--json", str(out)]
                        + [a for v in vals for a in ("--validate", str(v))])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = sysid_cli.run(args)
    wall, cpu = time.perf_counter() - w0, _cpu() - c0
    verdict = next((ln[len("verdict: "):] for ln in buf.getvalue().splitlines() if ln.startswith("verdict: ")), "")
    obj = json.loads(out.read_text()) if rc == 0 and out.exists() else {}
    by_pose = {str(pose_of(Path(v))): short_name(v) for v in validate}
    return {"log": name, "exit_code": rc, "wall_s": wall, "cpu_s": cpu, "verdict": verdict,
            "kstep_xy": (obj.get("kstep") or {}).get("rmse_xy"),
            "validation": [{"log": by_pose.get(v.get("log"), v.get("log")), "kstep_xy": v["kstep"]["rmse_xy"],
                            "free_run_xy": v["free_run"]["rmse_xy"]} for v in obj.get("validation_all", [])]}


SYSID_TEXT = ("sysid's nominal model, 1-s-ahead error on each log identified on another and on the "
              "others together (not a target)")


def sysid_transfer(single: list[dict], joint: list[dict]) -> list[dict]:
    """One row per validated log: the 1-s-ahead error (m) of the nominal model identified on
    each other log alone and on the others together."""
    rows = []
    logs = [s["log"] for s in single]
    for log in logs:
        row = {"validate": log}
        for s in single:
            v = next((x for x in s["validation"] if x["log"] == log), None)
            if v is not None:
                row[f"from_{s['log']}"] = v["kstep_xy"]
        j = next((x for r in joint for x in r["validation"] if x["log"] == log), None)
        row["from_the_others"] = j["kstep_xy"] if j else None
        rows.append(row)
    return rows


def _table(comparison: list[dict], pair_names: list[str]) -> str:
    head = (f"{'authors value':<34}{'authors':>9}  {'ours (median)':>13}{'rel':>7}  {'sel':>5}{'alone':>9}"
            f"  param [selected value per pair]")
    lines = [head, "-" * len(head)]
    for c in comparison:
        med = "-" if c["ours_median"] is None else f"{c['ours_median']:.4g}"
        rel = "-" if c["rel_error"] is None else f"{c['rel_error'] * 100:.0f} %"
        per = ", ".join("-" if v is None else f"{v:.3g}" for v in c["ours_per_pair"])
        alone = "-" if c["fitted_alone_median"] is None else f"{c['fitted_alone_median']:.4g}"
        what = c["param"] or (f"(measured: {c['measured']}, {MEASURED_TEXT.get(c['measured'], '')})"
                              if c.get("measured") else "(no catalogue parameter)")
        lines.append(f"{c['name']:<34}{c['authors']:>9.4g}  {med:>13}{rel:>7}  {c['selected_in']}/{c['pairs']:<3}{alone:>9}"
                     f"  {what}" + (f" [{per}]" if c["param"] or c.get("measured") else ""))
    return "\n".join(lines)


def _selected_text(r: dict, fmt: str = ".3g") -> str:
    return "; ".join(f"{s['effect']} " + ", ".join(f"{k}={v:{fmt}}" for k, v in s["params"].items())
                     for s in r["selected"]) or "nothing"


def _print_row(r: dict, label: str) -> None:
    print(f"{label:<25}" + ("\n" + " " * 25 if len(label) >= 25 else "") + f"{_selected_text(r):<70}{r['before_rmse_xy'] * 100:>7.1f}cm"
          f"{r['after_rmse_xy'] * 100:>7.1f}cm{r['shrink_pct']:>7.0f}%{r['wall_s']:>6.0f}s{r['cpu_s']:>6.0f}s")
    print(f"{'':<25}{r['verdict']}")


def _flat(rows: list[dict]) -> list[dict]:
    """The JSON rows: without the sentences and candidates, with the selection as one string."""
    return [{**{k: v for k, v in r.items() if k not in ("sentences", "candidates")},
             "selected_effects": _selected_text(r, ".4g")} for r in rows]


def run(args: argparse.Namespace) -> int:
    from rover_common.config import ConfigError
    from rover_common.jsonout import write_json
    from rover_common.pool import n_jobs
    from rover_common.progress import Progress

    from .dart_reference import catalogue_effects

    logs = log_paths(args.logs)
    if len(logs) < 2:
        print(f"bench dart: --logs {' '.join(args.logs)}: needs at least two DART CSVs (files, or "
              f"directories of them)", file=sys.stderr)
        return 2
    if len({p.name for p in logs}) < len(logs):
        print("bench dart: --logs: two logs share a file name", file=sys.stderr)
        return 2
    try:
        effects = candidate_list(args.effects)
    except ValueError as e:
        print(f"bench dart: --effects: {e}", file=sys.stderr)
        return 2
    authors = load_authors()
    try:
        ref_params = None if args.no_reference else reference_params(authors)
    except ConfigError as e:
        print(f"bench dart: {e}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="bench_dart_") as td:
        tmp = Path(td)
        logs = [_truncate(p, args.max_s, tmp) for p in logs]
        pairs_ab = pair_list([str(p) for p in logs], args.pairs)
        from gcs.importers import dart_pose_log

        read = {short_name(p): dart_pose_log(p) for p in logs}   # once for the three measurements
        streams = [r for name, lg in read.items() for r in stream_rows(name, lg)]
        geo = geometry_rows(read)
        drv = drive_rows(read)
        joint_runs = [] if args.no_joint or len(logs) < 3 else \
            [([q for q in logs if q != p], p) for p in logs]
        n = len(pairs_ab) + (0 if args.no_sysid else len(logs) * (2 if len(logs) >= 3 else 1)) \
            + (0 if args.no_within else len(logs)) \
            + len(joint_runs) + (0 if args.no_reference else len(logs) + len(pairs_ab))
        prog = Progress(n, "dart", quiet=args.quiet)
        pairs, sysid = [], []
        failed = []
        # the pairs, then (unless --no-within) each log on its own held-out blocks (b None),
        # then (unless --no-joint) each log validating the others identified on together
        runs = [(Path(a), Path(b), "pair") for a, b in pairs_ab] \
            + ([] if args.no_within else [(p, None, "within") for p in logs]) \
            + [(a, b, "joint") for a, b in joint_runs]
        within, joint = [], []
        for a, b, kind in runs:
            a_name = "+".join(short_name(x) for x in a) if kind == "joint" else short_name(a)
            label = f"{a_name} -> {short_name(b)}" if b is not None else f"{a_name} on its own blocks"
            w0 = time.perf_counter()
            try:
                r = diagnose_pair(a, b, args.jobs, effects)
            except ValueError as e:   # what `rover-gcs diagnose` reports as a one-line error (exit 2)
                import traceback

                tb = traceback.extract_tb(e.__traceback__)[-1]
                failed.append({"ident": a_name, "validate": short_name(b) if b is not None else "(own blocks)",
                               "error": str(e), "where": f"{Path(tb.filename).name}:{tb.lineno} {tb.name}",
                               "wall_s": time.perf_counter() - w0})
                prog.step(f"diagnose {label}: FAILED: {e}")
                continue
            {"pair": pairs, "within": within, "joint": joint}[kind].append(r)
            prog.step(f"diagnose {label}: shrink {r['shrink_pct']:.0f} %, {r['wall_s']:.0f} s")
        sysid_joint = []
        if not args.no_sysid:
            for p in logs:
                r = sysid_log(p, tmp, [q for q in logs if q != p])
                sysid.append(r)
                prog.step(f"sysid {r['log']}: {r['wall_s']:.0f} s")
            if len(logs) >= 3:
                for p in logs:
                    r = sysid_log([q for q in logs if q != p], tmp, [p])
                    sysid_joint.append(r)
                    prog.step(f"sysid {r['log']} together -> {short_name(p)}: {r['wall_s']:.0f} s")
        refs = []
        if ref_params is not None:
            for p in logs:
                r = reference_log(p, ref_params)
                refs.append(r)
                prog.step(f"authors' model on {r['log']}: {r['rmse_xy'] * 100:.1f} cm, {r['wall_s']:.0f} s")
        # the authors' values in our integrator: does the catalogue hold their structure?
        held_effects = catalogue_effects(ref_params) if ref_params is not None else None
        held_runs = []
        for a, b in pairs_ab if held_effects is not None else ():
            label = f"{short_name(a)} -> {short_name(b)}"
            try:
                r = diagnose_pair(Path(a), Path(b), args.jobs, (), held_effects)
            except ValueError as e:
                prog.step(f"the authors' values held, {label}: FAILED: {e}")
                continue
            held_runs.append(r)
            prog.step(f"the authors' values held, {label}: {r['before_rmse_xy'] * 100:.1f} cm, {r['wall_s']:.0f} s")
    measured = {"stream_lag": [r["lag_s"] for r in streams]} if streams else {}
    measured.update(geometry_measured(geo))
    measured.update(drive_measured(drv))
    comparison = compare(authors["values"], pairs, measured=measured)
    findings = verdicts(pairs, comparison, sysid)
    if failed:
        findings.insert(0, {"text": "every pair diagnosed", "holds": False,
                            "detail": f"{len(failed)} of {len(pairs_ab)} failed: "
                                      + "; ".join(f"{f['ident']}->{f['validate']}: {f['error']}" for f in failed)})
    print(f"{'identify -> validate':<25}{'selected effects (contract parameters)':<70}{'before':>9}{'after':>9}"
          f"{'shrink':>8}{'wall':>7}{'cpu':>7}")
    for r in pairs:
        _print_row(r, r["ident"] + " -> " + r["validate"])
        print(f"{'':<25}outside the identification log's speed/steering/throttle operating points: "
              f"{r['outside_ident_window_share'] * 100:.0f} % of the held-out windows, "
              f"{r['outside_ident_error_share'] * 100:.0f} % of the nominal model's squared error")
    for r in within:
        _print_row(r, r["ident"] + " (own blocks)")
    for r in joint:
        _print_row(r, r["ident"] + " -> " + r["validate"])
    for f in failed:
        print(f"{f['ident'] + ' -> ' + f['validate']:<25}FAILED after {f['wall_s']:.0f} s: {f['error']} ({f['where']})")
    for s in sysid + sysid_joint:
        print(f"sysid {s['log']}: {s['wall_s']:.1f} s wall, {s['cpu_s']:.1f} s CPU (exit {s['exit_code']}); {s['verdict']}")
    transfer = sysid_transfer(sysid, sysid_joint) if sysid else []
    if transfer:
        print(f"{SYSID_TEXT} (cm):")
        cols = [f"from_{s['log']}" for s in sysid] + ["from_the_others"]
        print(f"  {'validate':<10}" + "".join(f"{c:>20}" for c in cols))
        for r in transfer:
            print(f"  {r['validate']:<10}" + "".join(f"{r[c] * 100:>20.1f}" if r.get(c) is not None else f"{'-':>20}"
                                                    for c in cols))
    print()
    print(_table(comparison, [f"{r['ident']}->{r['validate']}" for r in pairs]))
    print("(ours: median over the pairs that selected the effect; sel: pairs that selected it; alone: median "
          "of the effect fitted alone as a candidate, selected or not)")
    print()
    within_cmp = compare(authors["values"], within, measured=measured) if within else []
    if within_cmp:
        print("within-log runs (each log on its own held-out blocks):")
        print(_table(within_cmp, [r["ident"] for r in within]))
        print()
    joint_cmp = compare(authors["values"], joint, measured=measured) if joint else []
    if joint_cmp:
        print("leave-one-out runs (identified on the other logs together):")
        print(_table(joint_cmp, [f"{r['ident']}->{r['validate']}" for r in joint]))
        print()
    if streams:
        print("on-board streams behind the Vicon pose (rows as logged, the 10 Hz hold included; "
              "measured from the streams, not by the diagnosis):")
        print(_stream_table(streams))
        print()
    print("the Vicon point from the poses (the rear axle's no-slip kinematics; the lateral offset is "
          "not observable this way):")
    from gcs.importers import drive_text, geometry_text

    print(_measure_table(geo, geometry_text))
    print()
    print("the drive from the poses and commands (the longitudinal force balance, at the profile's mass):")
    print(_measure_table(drv, drive_text))
    print()
    ref_rows, ref_abl = reference_rows(refs, pairs, held_runs), reference_ablations(refs)
    ref_sum = reference_summary(ref_rows)
    if refs:
        print("the DART authors' published model (their structure and values, fitted on their own data) on "
              "the same held-out windows, beside ours:")
        print(_reference_table(refs, ref_rows, ref_abl))
        print()
    for f in findings:
        print(f"{f['text']}: {'met' if f['holds'] else 'NOT met'} ({f['detail']})")
    ws = within_summary(within, within_cmp) if within else None
    if ws:
        ok = ws["documented_within"]
        print(f"{ws['text']}: {ws['detail']}; documented effects within "
              f"{TARGETS['within_rel'] * 100:g} % of the authors' values there: {len(ok)}"
              + (f" ({', '.join(ok)})" if ok else ""))
    js = within_summary(joint, joint_cmp, JOINT_TEXT) if joint else None
    if js:
        ok = js["documented_within"]
        print(f"{js['text']}: {js['detail']}; documented effects within "
              f"{TARGETS['within_rel'] * 100:g} % of the authors' values there: {len(ok)}"
              + (f" ({', '.join(ok)})" if ok else ""))
    cs = covered_summary(pairs)
    if cs:
        print(f"{cs['text']}: {cs['detail']}")
    if ref_sum:
        print(f"{ref_sum['text']}: {ref_sum['detail']}")
    load = [round(x, 2) for x in os.getloadavg()]
    print(f"jobs {n_jobs(args.jobs)}, load average {', '.join(map(str, load))}")
    flat_pairs, flat_within, flat_joint = _flat(pairs), _flat(within), _flat(joint)
    # the covered shrink is a finding to read, not a target (no "holds"; the exit code is the targets')
    write_json(args, {"findings": findings + ([{"text": cs["text"], "detail": cs["detail"]}] if cs else []),
                      "pairs": flat_pairs,
                      "within": flat_within, "within_summary": ws,
                      "joint": flat_joint, "joint_summary": js, "covered_summary": cs,
                      "reference": [{k: v for k, v in r.items() if k != "ablations"} for r in refs],
                      "reference_rows": ref_rows, "reference_ablations": ref_abl,
                      "reference_summary": ref_sum,
                      "catalogue_effects": [{"effect": e, "param": k, "value": v}
                                            for e, ps in (held_effects or {}).items() for k, v in ps.items()],
                      "authors_vs_ours": [{k: v for k, v in c.items() if k != "ours_per_pair"} for c in comparison],
                      "authors_vs_ours_within": [{k: v for k, v in c.items() if k != "ours_per_pair"}
                                                 for c in within_cmp],
                      "authors_vs_ours_joint": [{k: v for k, v in c.items() if k != "ours_per_pair"}
                                                for c in joint_cmp],
                      "candidates": [{"ident": r["ident"], "validate": r["validate"], **{k: c[k] for k in
                                      ("effect", "shrink_pct", "p_value", "significant")}}
                                     for r in pairs for c in r["candidates"]],
                      "stream_lags": streams, "marker_geometry": geo, "drive_force": drv,
                      "failed": failed, "sysid": sysid, "sysid_joint": sysid_joint, "sysid_transfer": transfer, "targets": TARGETS, "effects": list(effects),
                      "jobs": n_jobs(args.jobs), "load_average": load,
                      "max_s": args.max_s, "pair_mode": args.pairs,
                      "sources": {"authors": str(AUTHORS.relative_to(ROOT)), "logs": [p.name for p in logs]}})
    return 0 if all(f["holds"] for f in findings) else 1
