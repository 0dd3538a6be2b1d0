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
    "attack": ("rowpilot.bench.attack", "forged, replayed and malformed inputs against a simulated vehicle"),
    "corrections": ("rowpilot.bench.corrections", "RTCM caster -> receiver port latency, reconnect after a caster restart"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module, summary) in BENCHES.items():
        p = sub.add_parser(name, help=summary, description=summary)
        p.add_argument("--json", action="store_true", help="print one JSON document")
        importlib.import_module(module).add_arguments(p)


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
    mod = importlib.import_module(BENCHES[args.bench][0])
    doc = asyncio.run(mod.run(args))
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        printer = getattr(mod, "print_table", None)
        (printer or print_figures)(doc)
    return 0
