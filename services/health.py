"""``python -m services.health``: is one rowpilot service alive? For compose
healthchecks and the systemd health timer (deploy/).

    python -m services.health --vehicle ID --service NAME --connect EP [--timeout S]

Exit 0 when the service's liveliness token ``rowpilot/<vehicle>/health/<service>``
(declared by the service runner while the process lives) is present, 1 when it is
not seen within the timeout or the router cannot be reached, 2 on bad arguments or
configuration.

A token alone proves the process and its Zenoh session are alive, not that its
asyncio loop still turns: Zenoh's own threads keep the token (and the link lease)
alive while the loop is stuck (docs/design.md, Zenoh facts). ``--require-diag`` also
waits for one ``diag/<service>`` report, which the runner publishes from the loop
once a second, so a hung service fails the check too.

Deliberately independent of the ``rowpilot`` command (no sub-command machinery):
it only needs the key space and the bus.
"""

from __future__ import annotations

import argparse
import asyncio
import enum
import logging
import sys
import time
from dataclasses import dataclass

from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import KeySpace, validate_chunk
from rowpilot.services.runtime.bus import Inbox, LivelinessChange, Sample, ZenohBus
from rowpilot.services.runtime.config import DEFAULT_ROUTER_ENDPOINT, ZenohMode, ZenohSettings, load_vehicle_config
from rowpilot.services.runtime.errors import ConfigError, TransportError

log = logging.getLogger("rowpilot.health")

EXIT_HEALTHY = 0
EXIT_UNHEALTHY = 1
EXIT_USAGE = 2
DEFAULT_TIMEOUT_S = 3.0


class Verdict(enum.Enum):
    HEALTHY = "healthy"
    UNREACHABLE = "router unreachable or login refused"
    NO_TOKEN = "no liveliness token"
    NO_DIAGNOSTICS = "no diagnostics report"


@dataclass(frozen=True)
class HealthQuery:
    vehicle: str
    service: str
    zenoh: ZenohSettings
    timeout_s: float = DEFAULT_TIMEOUT_S
    require_diag: bool = False


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.health",
        description="Exit 0 if rowpilot/<vehicle>/health/<service> is present, 1 otherwise.",
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--vehicle", metavar="ID", help="vehicle id")
    who.add_argument("--config", metavar="FILE", help="vehicle config (TOML) to take the id from")
    p.add_argument("--service", metavar="NAME", required=True, help="service name, e.g. gnss or router")
    p.add_argument("--connect", metavar="ENDPOINT", default=None,
                   help=f"router endpoint (default: the config's, else {DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 config (credentials, TLS); --connect overrides its endpoints")
    p.add_argument("--timeout", metavar="S", type=float, default=DEFAULT_TIMEOUT_S,
                   help=f"give up after this many seconds (default {DEFAULT_TIMEOUT_S})")
    p.add_argument("--require-diag", action="store_true",
                   help="also wait for a diag/<service> report (the service's loop is turning)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def query_from_args(args: argparse.Namespace) -> HealthQuery:
    """Raises :class:`ConfigError` for an unreadable config or a bad name."""
    connect = (args.connect,) if args.connect else (DEFAULT_ROUTER_ENDPOINT,)
    if args.config:
        cfg = load_vehicle_config(args.config)
        vehicle = cfg.id
        if not args.connect and cfg.zenoh.connect:
            connect = cfg.zenoh.connect
    else:
        vehicle = args.vehicle
    if not args.timeout > 0.0:
        raise ConfigError(f"--timeout {args.timeout} must be positive")
    try:
        KeySpace(vehicle)
        validate_chunk(args.service, "service name")
    except InvalidKeyError as err:
        raise ConfigError(str(err)) from err
    settings = ZenohSettings(mode=ZenohMode.CLIENT, connect=connect, config_file=args.zenoh_config or "")
    return HealthQuery(vehicle, args.service, settings, args.timeout, args.require_diag)


async def check(query: HealthQuery) -> Verdict:
    """Look for the token (and a diagnostics report) before the deadline.

    Raises :class:`ConfigError` if the Zenoh config file cannot be used."""
    deadline = time.monotonic() + query.timeout_s
    try:
        # A client retries until the router answers; the deadline bounds that too.
        bus = await asyncio.wait_for(ZenohBus.connect(query.zenoh, retry_max_s=0.5), query.timeout_s)
    except (asyncio.TimeoutError, TransportError):
        return Verdict.UNREACHABLE
    try:
        keys = KeySpace(query.vehicle)
        tokens = bus.subscribe_liveliness(keys.health(query.service))
        reports = bus.subscribe(keys.diagnostics(query.service), maxsize=1) if query.require_diag else None
        if not await _wait_alive(tokens, deadline):
            return Verdict.NO_TOKEN
        if reports is not None and not await _wait_one(reports, deadline):
            return Verdict.NO_DIAGNOSTICS
        return Verdict.HEALTHY
    finally:
        bus.close()


async def _wait_alive(tokens: Inbox[LivelinessChange], deadline: float) -> bool:
    # history=True on the liveliness subscriber: a token already declared arrives first.
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        try:
            change = await asyncio.wait_for(tokens.get(), remaining)
        except asyncio.TimeoutError:
            return False
        if change.alive:
            return True


async def _wait_one(inbox: Inbox[Sample], deadline: float) -> bool:
    try:
        await asyncio.wait_for(inbox.get(), max(deadline - time.monotonic(), 0.0))
    except asyncio.TimeoutError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        query = query_from_args(args)
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_USAGE
    try:
        verdict = asyncio.run(check(query))
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_USAGE
    if verdict is Verdict.HEALTHY:
        return EXIT_HEALTHY
    log.warning("%s/%s unhealthy: %s within %.1f s", query.vehicle, query.service, verdict.value,
                query.timeout_s)
    return EXIT_UNHEALTHY


if __name__ == "__main__":
    sys.exit(main())
