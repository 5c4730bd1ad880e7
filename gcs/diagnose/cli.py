"""`rover-gcs diagnose LOG.csv [LOG2.csv ...] [--vehicle PROFILE] [--validate LOGV.csv] [--report DIR] [--with-effects FILE.yaml] [--write-effects FILE.yaml]`.

Fits the nominal model, measures the held-out gap, localises it, fits every catalogue effect,
selects the significant ones and prints a ranked table and one sentence per finding; `--json`
writes the contracts section 8 object, `--report DIR` an HTML report with the residual atlas
and before/after overlays. Several identification logs (runs of one vehicle) are identified on
together, joined with a record gap between runs (`rover_common.pose_log.join_logs`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rover_common.config import ConfigError
from rover_common.pool import add_jobs_argument, n_jobs, process_map  # noqa: F401  (bench uses them)
from rover_common.pose_log import LogFormatError, join_logs, read_pose_log
from rover_model.effects import NO_EFFECTS, Effects, dump_effects, load_effects
from rover_model.vehicle import load_vehicle

from . import core
from .data import prepare_log
from .model import DIAGNOSED, ON_REQUEST


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rover_common.cli import finite_float, int_range

    p.add_argument("log", nargs="+", help="pose log(s) (contracts section 5, or raw DART CSVs) to identify on; "
                                          "several runs of one vehicle are identified on together")
    p.add_argument("--vehicle", default=None,
                   help="vehicle profile name or YAML (default: dcsc_rover; for normalized logs dart_jetracer, "
                        "else gcs/diagnose/dart_guess.yaml)")
    p.add_argument("--validate", default=None, help="held-out log (default: every third 20 s block of LOG)")
    p.add_argument("--report", default=None, help="directory for the HTML/PNG report")
    p.add_argument("--horizon", type=finite_float(0.01, 1e4), default=2.0, help="k-step prediction horizon in s (default 2)")
    p.add_argument("--dt", type=finite_float(1e-4, 10.0), default=None, help="model grid step in s (default 0.05 or the log's)")
    p.add_argument("--effects", default=None, help="comma list of effects to test (default: every catalogue entry but "
                        "the on-request ones: " + ", ".join(ON_REQUEST) + ")")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="bootstrap seed")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--with-effects", metavar="FILE.yaml", default=None,
                   help="effects YAML (rover-sitl --effects format) held in the model: the diagnosis looks for what "
                        "is left beyond them (default: none)")
    p.add_argument("--write-effects", metavar="FILE.yaml", default=None,
                   help="write the selected effects (with those of --with-effects) there, in the format "
                        "rover-sitl --effects and rover-gcs simulate --effects take (default: none)")
    add_jobs_argument(p)


DART_GUESS = Path(__file__).with_name("dart_guess.yaml")


def _vehicle(name, units: str):
    if name:
        return load_vehicle(name)
    if units == "normalized":
        try:
            return load_vehicle("dart_jetracer")
        except ConfigError:
            return load_vehicle(DART_GUESS)  # the diagnosis's own starting guesses
    return load_vehicle("dcsc_rover")


def _read(path: str):
    """A contract pose log, or a raw DART CSV (recognised by its Vicon columns)."""
    try:
        return read_pose_log(path)
    except LogFormatError:
        try:
            with open(path, encoding="utf-8") as fh:
                head = fh.readline()
        except OSError:
            raise
        if "vicon x" in head:
            from gcs.importers import dart_pose_log
            return dart_pose_log(path)
        raise


MEASURED_DRIVE_LABEL = "the drive measured from the identification log's poses and commands"


def measured_drive(logs: list, base, held: set, blocks=None) -> tuple[dict, str | None]:
    """The longitudinal force balance on the identification logs (`gcs.importers.drive`) as
    catalogue entries for `core.Options.measured`, with the reason when there are none: only for
    normalized commands (the balance's dead band grid), and not where `held` (effect names)
    holds part of the drive already. With `blocks` (a log diagnosed on its own: `logs` its one
    log, `blocks` its identification blocks, `core.split_blocks`) only their samples count, so
    the measurement does not see the held-out blocks. ({}, None) for PWM logs, where it does not
    apply."""
    from gcs.importers import DRIVE_EFFECTS, drive, drive_effects

    if base.input_units != "normalized":
        return {}, None
    if held & set(DRIVE_EFFECTS):
        return {}, "not tried: --with-effects holds " + ", ".join(sorted(held & set(DRIVE_EFFECTS)))
    d = drive(logs, base.m, None if blocks is None else [blocks])
    if "error" in d:
        return {}, f"not measured ({d['error']})"
    return drive_effects(d), None


def run(args: argparse.Namespace) -> int:
    from rover_common.jsonout import write_json

    try:
        logs = [_read(p) for p in args.log]
        log = join_logs(logs)
        name = " + ".join(args.log)
        val = _read(args.validate) if args.validate else None
        if val is not None and val.units != log.units:
            print(f"diagnose: {args.validate} has {val.units} commands, {name} has {log.units}",
                  file=sys.stderr)
            return 2
        base = _vehicle(args.vehicle, log.units)
        if base.input_units != log.units:
            print(f"diagnose: profile '{base.name}' expects {base.input_units} commands but "
                  f"{name} has {log.units}", file=sys.stderr)
            return 2
        effects = tuple(core.Options().effects)
        if args.effects:
            effects = tuple(s.strip() for s in args.effects.split(",") if s.strip())
            bad = [e for e in effects if e not in DIAGNOSED]
            if bad:
                print(f"diagnose: unknown effect '{bad[0]}' (known: {', '.join(DIAGNOSED)})", file=sys.stderr)
                return 2
        held = load_effects(args.with_effects)
        if args.write_effects:   # before the fit: a bad output path fails at once
            Path(args.write_effects).parent.mkdir(parents=True, exist_ok=True)
        g = prepare_log(log, args.dt)
        gv = prepare_log(val, args.dt) if val is not None else None
        measured, why_not = (measured_drive(logs, base, set(held.active())) if val is not None else
                             measured_drive([log], base, set(held.active()), core.split_blocks(g)[0]))
    except (LogFormatError, ConfigError, ValueError, OSError) as e:
        print(f"diagnose: {e}", file=sys.stderr)
        return 2
    progress = None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        with process_map(args.jobs, len(effects)) as pmap:
            opts = core.Options(horizon_s=args.horizon, seed=args.seed, effects=effects,
                                fixed=core.fixed_internal({e: held.of(e) for e in held.active()}),
                                measured=measured, measured_label=MEASURED_DRIVE_LABEL)
            res = core.diagnose(g, base, gv, opts, progress, pmap)
    except ValueError as e:
        print(f"diagnose: {e}", file=sys.stderr)
        return 2
    from gcs.importers import geometry, geometry_text

    from .report import ranked_table

    # where the poses put the pose point, beside any marker offset the fit selects
    res["marker_geometry"] = geometry(logs)
    said = core.marker_sentence(res["selected"], res["marker_geometry"], base.l_r)
    if said:
        res["sentences"].append(said)
    if why_not:
        res["measured_drive"] = why_not
        res["sentences"].append(f"The drive from the identification log's poses and commands: {why_not}.")
    print(ranked_table(res))
    print(f"the pose point (the rear axle's no-slip kinematics of {' + '.join(Path(p).name for p in args.log)}): "
          + geometry_text(res["marker_geometry"]))
    print()
    for s in res["sentences"]:
        print("- " + s)
    if args.report:
        from .report import write_report

        path = write_report(res, base, args.report)
        res["report"] = str(path)
        print(f"report: {path}")
    if args.write_effects:
        try:
            path = write_effects(args.write_effects, res, held, args.log, args.with_effects)
        except OSError as e:
            print(f"diagnose: cannot write {args.write_effects}: {e.strerror or e}", file=sys.stderr)
            return 2
        res["effects_written"] = str(path)
        print(f"effects: {path}")
    print(f"elapsed {res['elapsed_s']:.1f} s")
    write_json(args, core.public(res))
    return 0


def model_effects(res: dict, held: Effects = NO_EFFECTS) -> Effects:
    """The effects of the diagnosed model: `held` (`--with-effects`) with the selected ones'
    fitted parameters (contract names) on top."""
    out = held
    for s in res["selected"]:
        out = out.replace(**{k: float(v) for k, v in s["params"].items()})
    return out


def write_effects(path: str | Path, res: dict, held: Effects, log_name, held_name: str | None) -> Path:
    """Write `model_effects` atomically in the `load_effects` format."""
    from rover_common.atomic import write_atomic

    f = res["final"]
    sel = " + ".join(s["effect"] for s in res["selected"]) or "nothing"
    names = " ".join(Path(n).name for n in ([log_name] if isinstance(log_name, (str, Path)) else log_name))
    header = (f"Effects selected by `rover-gcs diagnose {names}`: {sel} (held-out "
              f"{res['baseline'].get('horizon_s', 0):g}-s gap {res['baseline']['gap_xy'] * 100:.2f} cm -> "
              f"{f['gap_xy'] * 100:.2f} cm)"
              + (f";\nheld in the model from {held_name}: {', '.join(held.active()) or 'none'}" if held_name else "")
              + ".\nFor rover-sitl --effects, rover-gcs simulate --effects, rover-gcs diagnose --with-effects.")
    p = Path(path)
    write_atomic(p, dump_effects(model_effects(res, held), header))
    return p
