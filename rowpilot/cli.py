"""The ``rowpilot`` command: one sub-command per service and tool.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their command runs (so
``rowpilot --help`` is quick). A command whose module has not landed yet says so
and exits 2: it never pretends to work.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from dataclasses import dataclass

from rowpilot.services.runtime.service import add_common_arguments

EXIT_NOT_BUILT = 2


@dataclass(frozen=True)
class Command:
    name: str
    module: str
    summary: str
    issue: int


COMMANDS: tuple[Command, ...] = (
    Command("gnss", "rowpilot.services.gnss.main", "GNSS NMEA reader: publishes gnss/fix and gnss/heading", 3),
    Command("compass", "rowpilot.services.compass.main", "compass reader (PNI TCM or NMEA): publishes compass/attitude", 3),
    Command("navigator", "rowpilot.services.navigator.main", "path plans and path tracking: nav/state, nav/steer_request", 5),
    Command("steering", "rowpilot.services.steering.main", "steering controller: steer/command at 50 Hz", 6),
    Command("bridge-can", "rowpilot.bridge.can_bridge", "Zenoh <-> CAN bridge to the wheeled steering ECU (0x005/0x006)", 6),
    Command("bridge-serial", "rowpilot.bridge.serial_bridge", "Zenoh <-> RS232 bridge to the tracked steering controller", 6),
    Command("supervisor", "rowpilot.services.supervisor.main", "mode switching and safety rules: supervisor/mode", 7),
    Command("router", "rowpilot.services.router", "Zenoh router for the vehicle IPC", 2),
    Command("sim", "rowpilot.sim.main", "real-time simulator: emulated devices on ptys and slcan", 4),
    Command("record", "rowpilot.services.recorder.record", "record rowpilot/** into MCAP", 9),
    Command("replay", "rowpilot.services.recorder.replay", "replay an MCAP recording onto Zenoh", 9),
    Command("report", "rowpilot.services.recorder.report", "paper-style report from an MCAP recording", 9),
    Command("monitor", "rowpilot.services.monitor.main", "live terminal dashboard of a vehicle", 9),
    Command("calibrate", "rowpilot.services.steering.calibrate", "wheel-angle sensor calibration procedure", 6),
    Command("bench", "rowpilot.bench.main", "benchmarks (sensors, tracking, steering, safety)", 2),
    Command("demo", "rowpilot.demo.main", "simulated mission on the embedded default", 8),
    Command("up", "rowpilot.services.launcher.main", "launch the services a vehicle config names", 8),
)


def _built(cmd: Command) -> bool:
    try:
        return importlib.util.find_spec(cmd.module) is not None
    except ModuleNotFoundError:
        return False


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rowpilot",
        description="rowpilot: open auto-steering and navigation for farm vehicles.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        built = _built(cmd)
        summary = cmd.summary if built else f"{cmd.summary} [not built yet: issue #{cmd.issue}]"
        p = sub.add_parser(cmd.name, help=summary, description=summary)
        add_common_arguments(p)
        if built:
            importlib.import_module(cmd.module).add_arguments(p)
        p.set_defaults(_command=cmd, _built=built)
    return parser


def _die_with_parent() -> None:
    """Children of ``rowpilot up``/``demo`` ask the kernel for SIGTERM when the
    launcher dies, so a killed launcher leaves no process behind (Linux only)."""
    import os

    parent = os.environ.get("ROWPILOT_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:  # the launcher died before prctl took effect
        sys.exit(0)


def main(argv: list[str] | None = None) -> int:
    _die_with_parent()
    parser = build_parser()
    args = parser.parse_args(argv)
    cmd: Command = args._command
    if not args._built:
        print(f"rowpilot {cmd.name}: not built yet (tracked in issue #{cmd.issue}).", file=sys.stderr)
        return EXIT_NOT_BUILT
    return int(importlib.import_module(cmd.module).run(args))


if __name__ == "__main__":
    sys.exit(main())
