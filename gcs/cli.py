"""`rover-gcs`: one dispatcher for the live loop and the offline tools (contracts section 8).

Each command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their command runs, so a broken optional part never stops the
others.
"""
from __future__ import annotations

import importlib
import os
import sys

# idle OpenBLAS threads sleep at once instead of spinning (read when numpy loads, and
# inherited by the worker processes): a spinning pool takes the cores from the other
# workers and processes, and the thread count, so every result, stays the same
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")

from rover_common.cli import ArgumentParser  # noqa: E402
from rover_common.jsonout import to_json_text, write_json  # noqa: F401,E402  (re-exported)

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("gcs.demo", "start SITL + mocap bridge + GCS on loopback and run a tracking trial"),
    "run": ("gcs.live.run_cmd", "drive a vehicle (SITL or real) along a path over MAVLink + Zenoh"),
    "check": ("gcs.live.check_cmd", "report firmware, parameters, stream and mocap rates; moves nothing"),
    "simulate": ("gcs.simulate_cmd", "open-loop run of the RC dynamic model on a command log"),
    "sysid": ("gcs.sysid.cli", "gray-box identification of the RC vehicle model from a pose log"),
    "diagnose": ("gcs.diagnose.cli", "sim-to-real gap diagnosis: where, which effect, how far it shrinks"),
    "import": ("gcs.importers", "convert third-party logs (dart) to the contract pose log"),
    "datasets": ("gcs.datasets_cmd", "generate the thesis chapter-5 synthetic datasets and report them"),
    "results": ("gcs.results_cmd", "render docs/RESULTS.md from the benchmarks' --json outputs (--run: run them first)"),
    "tune": ("gcs.tune.cli", "Bayesian optimisation (Optuna TPE) of filter hyperparameters on a cell or logs"),
}

BENCHES: dict[str, tuple[str, str]] = {
    "observers": ("gcs.bench.observers", "thesis chapter 5: 3 scenarios x 3 disturbances x all filters"),
    "speed": ("gcs.bench.speed", "microseconds per filter step, ours against filterpy"),
    "kernel": ("gcs.bench.kernel", "ns per vehicle-step of the RC model, numpy vs compiled kernel"),
    "tracking": ("gcs.bench.tracking", "thesis chapter 6: controller sweep, framework grid, improper Q"),
    "sitl": ("sitl_rover.bench", "SITL simulated seconds per wall second with default telemetry"),
    "mocap": ("mocap_bridge.bench", "mocap pipeline throughput and added latency"),
    "sysid": ("gcs.sysid.bench", "identify a 200 s, 50 Hz synthetic log"),
    "diagnose": ("gcs.diagnose.bench", "withheld-effect self-check of the diagnosis"),
    "dart": ("gcs.diagnose.bench_dart", "diagnose and sysid on the shared DART logs, beside the authors' values"),
    "latency": ("gcs.live.bench_latency", "mocap-frame-to-override latency on loopback"),
    "fleet": ("gcs.live.bench_fleet", "one GCS driving many SITL rovers at 10 Hz"),
}


def _load(table: dict[str, tuple[str, str]], name: str):
    modname = table[name][0]
    try:
        return importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name and (e.name == modname or modname.startswith(e.name + ".")):
            raise SystemExit(f"rover-gcs: '{name}' is not available in this build ({modname} missing)")
        raise


def _usage() -> str:
    lines = ["usage: rover-gcs COMMAND [options]   (rover-gcs COMMAND --help for its options)", "",
             "commands:"]
    lines += [f"  {k:<10} {v[1]}" for k, v in COMMANDS.items()]
    lines += [f"  {'bench':<10} benchmarks: rover-gcs bench NAME", "", "benchmarks:"]
    lines += [f"  {k:<10} {v[1]}" for k, v in BENCHES.items()]
    return "\n".join(lines)


def _bench_usage() -> str:
    lines = ["usage: rover-gcs bench NAME [options]   (rover-gcs bench NAME --help for its options)", "",
             "Runs one benchmark; every one prints the thesis's or the target's figures beside ours and",
             "takes --json PATH (`rover-gcs results` renders those into docs/RESULTS.md).", "",
             "benchmarks:"]
    lines += [f"  {k:<10} {v[1]}" for k, v in BENCHES.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--version"]:
        from rover_common.version import package_version

        print(f"rover-gcs {package_version()}")
        return 0
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            print(_bench_usage())
            return 0 if rest else 2
        table, name, rest, prog = BENCHES, rest[0], rest[1:], f"rover-gcs bench {rest[0]}"
    else:
        table, name, prog = COMMANDS, cmd, f"rover-gcs {cmd}"
    if name not in table:
        print(f"rover-gcs: unknown {'benchmark' if table is BENCHES else 'command'} '{name}'\n",
              file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    mod = _load(table, name)
    parser = ArgumentParser(prog=prog, description=table[name][1])
    parser.add_argument("--json", metavar="PATH", help="write the result object as JSON here")
    mod.add_arguments(parser)
    try:
        args = parser.parse_args(rest)
    except SystemExit as e:  # argparse's usage error (exit 2) or --help (exit 0): main returns it
        return int(e.code or 0)
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SystemExit:
        raise
    except BaseException as e:  # noqa: BLE001 - every failure is one line, never a traceback
        print(f"{prog}: error: {error_line(e)}", file=sys.stderr, flush=True)
        if os.environ.get("ROVER_GCS_TRACEBACK"):
            import traceback

            traceback.print_exc()
        return 2


def error_line(e: BaseException) -> str:
    """One line saying what went wrong with the input, for any exception a command raises.

    Input errors (a missing, unreadable or non-UTF-8 file, a directory given as a file, a
    malformed log or config, too little data, a log whose time span would not fit in memory)
    are named as such; anything else is reported with its type so a bug is still recognisable.
    Set ROVER_GCS_TRACEBACK=1 to also print the traceback."""
    from rover_common.config import ConfigError
    from rover_common.pose_log import LogFormatError

    def first(msg: str) -> str:
        lines = [ln.strip() for ln in str(msg).strip().splitlines() if ln.strip()]
        return lines[0][:300] if lines else ""

    if isinstance(e, (ConfigError, LogFormatError)):
        return first(e) or type(e).__name__
    if isinstance(e, UnicodeDecodeError):
        where = f" at byte {e.start}" if e.start is not None else ""
        return f"input is not UTF-8 text{where} ({e.encoding}: {first(e.reason)})"
    if isinstance(e, IsADirectoryError):
        return f"{e.filename}: is a directory, expected a file"
    if isinstance(e, FileNotFoundError):
        return f"{e.filename}: no such file" if e.filename else first(e)
    if isinstance(e, PermissionError):
        return f"{e.filename}: permission denied"
    if isinstance(e, OSError):
        return f"{e.filename + ': ' if e.filename else ''}{e.strerror or first(e)}"
    if isinstance(e, MemoryError):
        return "out of memory (a log whose time span is far larger than its rows?)"
    if isinstance(e, KeyError) and e.args and isinstance(e.args[0], str) and " " in e.args[0]:
        return first(e.args[0])   # registries raise KeyError("unknown filter 'x' (available: ...)")
    if isinstance(e, (ValueError, ArithmeticError, KeyError, IndexError, TypeError, RecursionError)):
        msg = first(e)
        return f"{msg} ({type(e).__name__})" if msg else type(e).__name__
    return f"{type(e).__name__}: {first(e)}"


if __name__ == "__main__":
    sys.exit(main())
