"""``rowpilot bench <name> [--json]``: every benchmark behind one command.

Each benchmark module exposes ``add_arguments(parser)`` and
``async run(args) -> dict`` (the JSON document); this module prints the figures
as a table, or the JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import logging
import sys

BENCHES = {
    "runtime": ("rowpilot.bench.runtime", "Zenoh hop latency and liveliness loss on SIGKILL"),
    "sensors": ("rowpilot.bench.sensors", "GNSS sentence-to-publish latency and parse throughput"),
    "tracking": ("rowpilot.bench.tracking", "path tracking of every controller in the lockstep simulator"),
    "steering": ("rowpilot.bench.steering", "ECU step responses and the bridge's 50 Hz transmit jitter"),
    "safety": ("rowpilot.bench.safety", "trip-to-manual latencies"),
    "sim": ("rowpilot.bench.sim", "lockstep simulator speed"),
    "footprint": ("rowpilot.bench.footprint", "import time and RSS of each service"),
    "plan": ("rowpilot.bench.plan", "coverage planner on the benchmark shapes against the baseline, 100 ha timing"),
    "curve": ("rowpilot.bench.curve", "tracking an AB curve (25 m radius) and its offset passes at 8 km/h (lockstep)"),
    "attack": ("rowpilot.bench.attack", "forged, replayed and malformed inputs against a simulated vehicle"),
    "corrections": ("rowpilot.bench.corrections", "RTCM caster -> receiver port latency, reconnect after a caster restart"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Only the chosen benchmark's module is imported (in run): each needs its own
    # extras (plan: shapely, tracking: numpy), and one missing must not stop the others.
    listing = "; ".join(f"{name}: {summary}" for name, (_module, summary) in BENCHES.items())
    parser.add_argument("bench", metavar="BENCH", choices=sorted(BENCHES), help=f"one of: {listing}")
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, help="the benchmark's own options (BENCH --help)")


def _bench_parser(name: str, module) -> argparse.ArgumentParser:
    summary = BENCHES[name][1]
    p = argparse.ArgumentParser(prog=f"rowpilot bench {name}", description=summary)
    p.add_argument("--json", action="store_true", help="print one JSON document")
    module.add_arguments(p)
    return p


def print_figures(doc: dict, indent: str = "") -> None:
    for key, value in doc.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            print_figures(value, indent + "  ")
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            print(f"{indent}{key}:")
            for item in value:
                print(f"{indent}  - " + ", ".join(f"{k}={v}" for k, v in item.items()))
        else:
            print(f"{indent}{key}: {value}")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    try:
        mod = importlib.import_module(BENCHES[args.bench][0])
    except ModuleNotFoundError as err:
        print(f"rowpilot bench {args.bench}: needs {err.name}, which is not installed "
              f"(pip install \"rowpilot[all]\")", file=sys.stderr)
        return 2
    bench_args = _bench_parser(args.bench, mod).parse_args(args.bench_args)
    doc = asyncio.run(mod.run(bench_args))
    args = bench_args
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        printer = getattr(mod, "print_table", None)
        (printer or print_figures)(doc)
    return 0
