"""``rowpilot up --config FILE``: start the services a vehicle config names.

Each service named in ``[launch] services`` runs as its own process with the same
config; one that dies is restarted with backoff and logged (the supervisor keeps
the vehicle in manual meanwhile: it trips on the lost liveliness token, and auto
needs a new engage request). SIGTERM/SIGINT stop everything and exit 0.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from pathlib import Path

from rowpilot.commands import COMMANDS
from rowpilot.services.launcher.core import RestartPolicy
from rowpilot.services.launcher.procs import ChildSpec, Supervisor
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import EXIT_CONFIG, EXIT_OK, resolve_config, setup_logging

log = logging.getLogger(__name__)
SERVICES = {c.name for c in COMMANDS} - {"up", "demo", "bench", "report", "replay", "monitor", "calibrate"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-dir", type=Path, default=None, help="one log file per service (default: stderr)")
    parser.add_argument("--restart-max-s", type=float, default=30.0, help="longest restart backoff")


def specs_for(config_path: str, services: tuple[str, ...], args: argparse.Namespace) -> list[ChildSpec]:
    unknown = [s for s in services if s not in SERVICES]
    if unknown:
        raise ConfigError(f"{config_path}: launch.services names unknown service(s) {', '.join(unknown)}"
                          f" (known: {', '.join(sorted(SERVICES))})")
    common: list[str] = ["--config", config_path]
    if args.vehicle is not None:
        common += ["--vehicle", args.vehicle]
    for ep in args.connect or []:
        common += ["--connect", ep]
    common += ["--log-level", args.log_level]
    out = []
    for name in services:
        extra: list[str] = []
        if name == "router":
            for ep in args.listen or []:
                extra += ["--listen", ep]
        log_file = args.log_dir / f"{name}.log" if args.log_dir else None
        out.append(ChildSpec(name=name, argv=(name, *common, *extra), log_file=log_file))
    return out


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    if not args.config:
        log.error("rowpilot up needs --config FILE (a vehicle TOML naming [launch] services)")
        return EXIT_CONFIG
    try:
        for option, value in (("--zenoh-config", args.zenoh_config), ("--zenoh-mode", args.zenoh_mode)):
            if value is not None:
                raise ConfigError(f"{option} is not passed on: the router and the services need "
                                  "different Zenoh configs")
        cfg = resolve_config(args)  # the vehicle id and the endpoints checked once, here
        if not cfg.launch.services:
            raise ConfigError(f"{args.config}: [launch] services is empty: nothing to start")
        specs = specs_for(args.config, cfg.launch.services, args)
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_CONFIG
    return asyncio.run(_up(specs, RestartPolicy(max_s=args.restart_max_s)))


async def _up(specs: list[ChildSpec], policy: RestartPolicy) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    sup = Supervisor(specs, policy)
    log.info("up: starting %s", ", ".join(s.name for s in specs))
    try:
        async with asyncio.TaskGroup() as tg:
            keepers = [tg.create_task(sup.keep(c)) for c in sup.children]
            await stop.wait()
            log.info("up: stopping all services")
            await sup.stop_all()
            for k in keepers:
                k.cancel()
    except* asyncio.CancelledError:
        pass
    return EXIT_OK
