"""`rover-gcs`: one dispatcher for the live loop and the offline tools (contracts section 8).

Each command lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their command runs, so a broken optional part never stops the
others.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from pathlib import Path
from typing import Any

from rover_common.cli import ArgumentParser
from rover_common.jsonout import to_json_text, write_json  # noqa: F401  (re-exported)

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("gcs.demo", "start SITL + mocap bridge + GCS on loopback and run a tracking trial"),
    "run": ("gcs.live.run_cmd", "drive a vehicle (SITL or real) along a path over MAVLink + Zenoh"),
    "check": ("gcs.live.check_cmd", "report firmware, parameters, stream and mocap rates; moves nothing"),
    "simulate": ("gcs.simulate_cmd", "open-loop run of the RC dynamic model on a command log"),
    "sysid": ("gcs.sysid.cli", "gray-box identification of the RC vehicle model from a pose log"),
    "diagnose": ("gcs.diagnose.cli", "sim-to-real gap diagnosis: where, which effect, how far it shrinks"),
    "import": ("gcs.importers", "convert third-party logs (dart) to the contract pose log"),
    "datasets": ("gcs.datasets_cmd", "generate the thesis chapter-5 synthetic datasets and report them"),
}

BENCHES: dict[str, tuple[str, str]] = {
    "observers": ("gcs.bench.observers", "thesis chapter 5: 3 scenarios x 3 disturbances x all filters"),
    "speed": ("gcs.bench.speed", "microseconds per filter step, ours against filterpy"),
    "tracking": ("gcs.bench.tracking", "thesis chapter 6: controller sweep, framework grid, improper Q"),
    "sitl": ("sitl_rover.bench", "SITL simulated seconds per wall second with default telemetry"),
    "mocap": ("mocap_bridge.bench", "mocap pipeline throughput and added latency"),
    "sysid": ("gcs.sysid.bench", "identify a 200 s, 50 Hz synthetic log"),
    "diagnose": ("gcs.diagnose.bench", "withheld-effect self-check of the diagnosis"),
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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            print(_usage())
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
    args = parser.parse_args(rest)
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a clear message instead of a traceback for expected failures
        from rover_common.config import ConfigError
        from rover_common.pose_log import LogFormatError

        if isinstance(e, (ConfigError, LogFormatError, FileNotFoundError)):
            print(f"rover-gcs {cmd}: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
