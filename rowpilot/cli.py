"""The ``rowpilot`` command: one sub-command per service and tool.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``. The command table (rowpilot/commands.py) is static:
``rowpilot --help`` lists it without importing any command's module, and
``rowpilot NAME ...`` imports NAME's module only (so a vehicle service never
loads the simulator, the dashboard or the recorder's libraries just to parse its
arguments).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from rowpilot.commands import BY_NAME, COMMANDS, Command

__all__ = ["BY_NAME", "COMMANDS", "Command", "build_parser", "main"]


def _parser(built: tuple[str, ...]) -> argparse.ArgumentParser:
    """The ``rowpilot`` parser with every command listed; the sub-parsers of the
    commands in ``built`` are complete (their modules imported), the others are
    names and summaries only."""
    parser = argparse.ArgumentParser(
        prog="rowpilot",
        description="rowpilot: open auto-steering and navigation for farm vehicles.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.summary, description=cmd.summary)
        p.set_defaults(_command=cmd)
        if cmd.name in built:
            from rowpilot.services.runtime.service import add_common_arguments

            add_common_arguments(p)
            importlib.import_module(cmd.module).add_arguments(p)
    return parser


def build_parser(names: tuple[str, ...] | None = None) -> argparse.ArgumentParser:
    """The parser with the commands in ``names`` (default: all of them) complete.
    Building all imports every command's module: for tests and tools that check
    command lines, not for starting a service (``main`` builds only its own)."""
    return _parser(tuple(BY_NAME) if names is None else names)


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
    argv = sys.argv[1:] if argv is None else list(argv)
    # The top level has no option but --help, so the command is the first word.
    name = argv[0] if argv and argv[0] in BY_NAME else None
    args = _parser((name,) if name else ()).parse_args(argv)
    cmd: Command = args._command
    return int(importlib.import_module(cmd.module).run(args))


if __name__ == "__main__":
    sys.exit(main())
