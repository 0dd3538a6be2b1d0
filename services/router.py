"""``rowpilot router``: a Zenoh router for the vehicle IPC (zenoh-python in router mode).

zenohd is not installable everywhere; a Python process in router mode routes just
the same (no plugins). Services run as clients of it (docs/design.md, Zenoh facts).
"""

from __future__ import annotations

import argparse
import asyncio

from rowpilot.services.runtime.config import VehicleConfig, ZenohMode, replace_section
from rowpilot.services.runtime.service import ServiceContext, run_service


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.set_defaults(router_defaults=True)


async def _main(ctx: ServiceContext) -> None:
    await asyncio.Event().wait()  # route until stopped


def run(args: argparse.Namespace) -> int:
    def as_router(cfg: VehicleConfig) -> VehicleConfig:
        z = cfg.zenoh
        # Listen where told (else the JSON5 file's, else DEFAULT_ROUTER_ENDPOINT:
        # zenoh_session); a router connects only where told to (another router).
        connect = tuple(args.connect) if args.connect else ()
        mode = ZenohMode(args.zenoh_mode) if args.zenoh_mode else ZenohMode.ROUTER
        return replace_section(cfg, zenoh=replace_section(z, mode=mode, connect=connect))

    return run_service("router", args, _main, adjust=as_router)
