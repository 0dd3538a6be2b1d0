"""``rowpilot nudge OFFSET|return``: ask the supervisor to shift the active line (or return to the plan).

    rowpilot nudge 0.05 --vehicle t1 --connect tcp/192.168.1.10:7447   # 5 cm left of the line
    rowpilot nudge -0.1 --vehicle t1                                  # 10 cm right
    rowpilot nudge return --vehicle t1

Queries ``supervisor/nudge`` (docs/planning.md, "Nudge"), prints the reply as
JSON, exits 0 when accepted, 1 when refused or unanswered, 2 for a bad argument.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.errors import ConfigError, ServiceError

EXIT_OK, EXIT_REFUSED, EXIT_USAGE = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("offset", help="metres, + left of the direction of travel (e.g. 0.05), or 'return'")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the supervisor")
    parser.add_argument("--requester", default="rowpilot nudge", help="who asks (logged by the supervisor)")


def parse_request(text: str, requester: str) -> m.NudgeRequest:
    if text.strip().lower() == "return":
        return m.NudgeRequest(action=m.NudgeAction.RETURN, requester=requester)
    try:
        offset = float(text)
    except ValueError as err:
        raise ConfigError(f"nudge: {text!r} is neither a number of metres nor 'return'") from err
    if not math.isfinite(offset) or offset == 0.0:
        raise ConfigError(f"nudge: {text!r}: a finite, non-zero offset in metres is needed")
    return m.NudgeRequest(action=m.NudgeAction.SHIFT, offset_m=offset, requester=requester)


def run(args: argparse.Namespace) -> int:
    from rowpilot.services.runtime.bus import ZenohBus
    from rowpilot.services.runtime.service import resolve_config, setup_logging

    setup_logging(args.log_level)
    try:
        ask = parse_request(args.offset, args.requester)
        if not args.timeout > 0.0:
            raise ConfigError("nudge: --timeout must be > 0")
        cfg = resolve_config(args)
    except ConfigError as err:
        print(f"rowpilot nudge: {err}", file=sys.stderr)
        return EXIT_USAGE

    async def ask_supervisor() -> list[bytes]:
        bus = await asyncio.wait_for(ZenohBus.connect(cfg.zenoh), args.timeout + 5.0)
        try:
            return await bus.query(KeySpace(cfg.id).key(Signal.SUPERVISOR_NUDGE), m.encode(ask), args.timeout)
        finally:
            bus.close()

    try:
        replies = asyncio.run(ask_supervisor())
    except (ServiceError, TimeoutError) as err:
        print(f"rowpilot nudge: no answer: {err or 'timed out'}", file=sys.stderr)
        return EXIT_REFUSED
    if not replies:
        print(f"rowpilot nudge: the supervisor of {cfg.id} did not answer within {args.timeout:g} s", file=sys.stderr)
        return EXIT_REFUSED
    reply = m.decode(replies[0], m.NudgeReply)
    print(json.dumps({"accepted": reply.accepted, "reason": reply.reason, "total_m": reply.total_m}))
    return EXIT_OK if reply.accepted else EXIT_REFUSED
