"""The ``rowpilot`` command: one sub-command per service and tool.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``. The command table (rowpilot/commands.py) is static:
``rowpilot --help`` lists it without importing any command's module, and
``rowpilot NAME ...`` imports NAME's module only (so a vehicle service never
loads the simulator, the dashboard or the recorder's libraries just to parse its
arguments).

Exit codes: 0 done, 2 a usage or configuration error (one line on stderr: what
is wrong and where), 130 interrupted, 1 a crash only (an unexpected exception:
its traceback goes to the log). A command reports its own errors; whatever
escapes it is sorted here: a :class:`ConfigError` is a usage error, anything
else a crash.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from rowpilot.commands import BY_NAME, COMMANDS, Command

__all__ = ["BY_NAME", "COMMANDS", "Command", "EXIT_CRASH", "EXIT_USAGE", "build_parser", "main"]

EXIT_CRASH = 1
EXIT_USAGE = 2  # = services.runtime.service.EXIT_CONFIG
EXIT_INTERRUPTED = 130

log = logging.getLogger("rowpilot")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (argparse's own add the whole
    usage text); ``--help`` still shows the usage."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser(built: tuple[str, ...], table: tuple[Command, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The ``rowpilot`` parser with every command listed; the sub-parsers of the
    commands in ``built`` are complete (their modules imported), the others are
    names and summaries only."""
    parser = _Parser(
        prog="rowpilot",
        description="rowpilot: open auto-steering and navigation for farm vehicles.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in table:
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


def main(argv: list[str] | None = None, *, table: tuple[Command, ...] = COMMANDS) -> int:
    """Run ``rowpilot ARGV``; returns the exit code (``table``: the commands, for tests)."""
    _die_with_parent()
    argv = sys.argv[1:] if argv is None else list(argv)
    # The top level has no option but --help, so the command is the first word.
    names = {c.name for c in table}
    name = argv[0] if argv and argv[0] in names else None
    args = _parser((name,) if name else (), table).parse_args(argv)
    cmd: Command = args._command
    try:
        return int(importlib.import_module(cmd.module).run(args))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - sorted into a usage error or a crash, never a bare traceback
        from rowpilot.services.runtime.errors import ConfigError

        _ensure_logging()
        if isinstance(err, ConfigError):
            log.error("%s: %s", cmd.name, err)
            return EXIT_USAGE
        log.critical("%s: crashed: %s: %s", cmd.name, type(err).__name__, err, exc_info=err)
        return EXIT_CRASH


def _ensure_logging() -> None:
    """The log on stderr if the command had not set it up yet."""
    if not logging.getLogger().handlers:
        from rowpilot.services.runtime.service import setup_logging

        setup_logging("INFO")


if __name__ == "__main__":
    sys.exit(main())
