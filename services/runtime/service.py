"""The service runner: what every ``rowpilot <service>`` shares.

``run_service`` loads the config, joins Zenoh (retrying until the router
answers), declares the liveliness token ``rowpilot/<vehicle>/health/<service>``,
publishes diagnostics once a second, and runs the service's ``main`` inside one
``asyncio.TaskGroup``. SIGINT/SIGTERM end it cleanly (token undeclared, session
closed, exit 0); an exception escaping ``main`` is logged with its cause and the
process exits 1. A config that cannot work (the vehicle TOML, an option, the Zenoh
config, a Zenoh session that cannot open) is one line on stderr and exit 2,
before anything starts.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from dataclasses import dataclass
from typing import Awaitable, Callable, TypeVar

import msgspec

from rowpilot.protocol import messages
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import KeySpace
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime import config as cfgmod
from rowpilot.services.runtime.clock import monotonic
from rowpilot.services.runtime.bus import Bus, Sample, ZenohBus
from rowpilot.services.runtime.config import VehicleConfig, ZenohMode, replace_section
from rowpilot.services.runtime.diagnostics import Diagnostics
from rowpilot.services.runtime.errors import ConfigError, ServiceError

log = logging.getLogger(__name__)
_service_log = logging.getLogger("services")
M = TypeVar("M", bound=msgspec.Struct)

EXIT_OK = 0
EXIT_FATAL = 1
EXIT_CONFIG = 2
DIAG_PERIOD_S = 1.0


@dataclass(frozen=True)
class ServiceContext:
    """What a service's ``main`` is given."""

    name: str
    config: VehicleConfig
    keys: KeySpace
    bus: Bus
    diag: Diagnostics
    # Deadlines, ages and periods: monotonic (runtime/clock.py). Message stamps are
    # put on the wall clock by the bus's publishers, never here.
    clock: Callable[[], float] = monotonic

    def decode(self, sample: Sample, msg_type: type[M], stream: str) -> M | None:
        """A received sample as ``msg_type``, counted on ``stream``; a payload that
        does not decode is counted and logged (rate-limited) and gives None."""
        try:
            msg = messages.decode(sample.payload, msg_type, sample.key)
        except MessageDecodeError as err:
            self.diag.decode_error(stream, err, self.clock(), _service_log)
            return None
        self.diag.tick(stream, sample.received)
        return msg


ServiceMain = Callable[[ServiceContext], Awaitable[None]]


class _StopRequested(Exception):
    """Raised inside the task group to unwind it on a signal or a finished main."""


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Options every service sub-command takes."""
    g = parser.add_argument_group("vehicle and Zenoh")
    g.add_argument("--config", metavar="FILE", help="vehicle config (TOML, see deploy/vehicles/)")
    g.add_argument("--vehicle", metavar="ID", help="vehicle id (overrides the config's)")
    g.add_argument("--connect", metavar="ENDPOINT", action="append", default=None,
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; overrides the config)")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", default=None,
                   help="Zenoh endpoint to listen on (repeatable; overrides the config)")
    g.add_argument("--zenoh-mode", choices=[m.value for m in ZenohMode], default=None,
                   help="Zenoh session mode (default: the config's, else client)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 config (TLS, auth); endpoints above still override it")
    g.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def resolve_config(args: argparse.Namespace, *, default_kind: VehicleKind = VehicleKind.TRACKED,
                   default_vehicle: str = "rowpilot1", only_kind: VehicleKind | None = None,
                   kind_overrides: bool = False) -> VehicleConfig:
    """The vehicle config from ``--config`` (or defaults) with CLI overrides applied.

    ``only_kind``: the command serves that kind of vehicle only (a bridge); a
    config of another kind is a ConfigError naming the file and ``vehicle.kind``.
    A ``--vehicle-kind`` (``args.vehicle_kind``) other than the config's kind is a
    contradiction too, unless ``kind_overrides`` (the option replaces the kind).
    Endpoints are checked here, named by their option or key (a typo never waits
    for a router), and so is the Zenoh config, before the caller does anything."""
    from rowpilot.services.runtime.zenoh_session import check_endpoints, zenoh_config

    if args.config:
        cfg = cfgmod.load_vehicle_config(args.config)
        if args.vehicle is not None:  # '' is an invalid id, not "no override"
            cfg = replace_section(cfg, id=cfgmod.default_vehicle_config(args.vehicle).id)
        _check_kind(args, cfg, only_kind, kind_overrides)
        if args.connect is None:
            check_endpoints(list(cfg.zenoh.connect), f"{args.config}: zenoh.connect", listen=False)
        if args.listen is None:
            check_endpoints(list(cfg.zenoh.listen), f"{args.config}: zenoh.listen", listen=True)
    else:
        cfg = cfgmod.default_vehicle_config(default_vehicle if args.vehicle is None else args.vehicle,
                                            default_kind)
    z = cfg.zenoh
    if args.connect is not None:
        check_endpoints(args.connect, "--connect", listen=False)
        z = replace_section(z, connect=tuple(args.connect))
    if args.listen is not None:
        check_endpoints(args.listen, "--listen", listen=True)
        z = replace_section(z, listen=tuple(args.listen))
    if args.zenoh_mode is not None:
        z = replace_section(z, mode=ZenohMode(args.zenoh_mode))
    if args.zenoh_config is not None:
        z = replace_section(z, config_file=args.zenoh_config)
    zenoh_config(z)
    return replace_section(cfg, zenoh=z)


def _check_kind(args: argparse.Namespace, cfg: VehicleConfig, only_kind: VehicleKind | None,
                kind_overrides: bool) -> None:
    command = getattr(getattr(args, "_command", None), "name", None)
    if only_kind is not None and cfg.kind is not only_kind:
        who = f"rowpilot {command}" if command else "this command"
        raise ConfigError(f"{args.config}: vehicle.kind = {cfg.kind.value!r}, but {who} serves "
                          f"{only_kind.value} vehicles only")
    option = getattr(args, "vehicle_kind", None)
    if option and not kind_overrides and option != cfg.kind.value:
        raise ConfigError(f"--vehicle-kind {option} contradicts {args.config}: vehicle.kind = {cfg.kind.value!r}")


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def run_service(name: str, args: argparse.Namespace, main: ServiceMain, *,
                default_kind: VehicleKind = VehicleKind.TRACKED,
                config: VehicleConfig | None = None,
                adjust: Callable[[VehicleConfig], VehicleConfig] | None = None) -> int:
    """Entry point of a service sub-command; returns the process exit code.

    ``adjust`` applies a service's own CLI overrides (``--port``...) to the
    resolved config; a ConfigError it raises exits 2 like any bad config.
    """
    setup_logging(getattr(args, "log_level", "INFO"))
    try:
        cfg = config if config is not None else resolve_config(args, default_kind=default_kind)
        if adjust is not None:
            cfg = adjust(cfg)
        from rowpilot.services.runtime.zenoh_session import zenoh_config

        zenoh_config(cfg.zenoh)  # fail now, not in the connect loop
    except ConfigError as err:
        log.error("%s: %s", name, err)
        return EXIT_CONFIG
    try:
        return asyncio.run(serve(name, cfg, main))
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return EXIT_OK


async def serve(name: str, cfg: VehicleConfig, main: ServiceMain, *, bus: Bus | None = None,
                stop: asyncio.Event | None = None) -> int:
    """Run ``main`` as service ``name`` until it returns, fails or ``stop`` is set."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    installed: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass  # not the main thread (tests): the caller sets `stop` instead
    owns_bus = bus is None
    try:
        if bus is None:
            connect = asyncio.ensure_future(ZenohBus.connect(cfg.zenoh))
            stopper = asyncio.ensure_future(stop.wait())
            await asyncio.wait({connect, stopper}, return_when=asyncio.FIRST_COMPLETED)
            if not connect.done():
                connect.cancel()
                stopper.cancel()
                log.info("%s: stopped before Zenoh connected", name)
                return EXIT_OK
            stopper.cancel()
            try:
                bus = connect.result()
            except ServiceError as err:  # the Zenoh config cannot work (a client waits for its router)
                log.error("%s: %s", name, err)
                return EXIT_CONFIG
        return await _run_connected(name, cfg, main, bus, stop)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        if owns_bus and bus is not None:
            bus.close()


async def _run_connected(name: str, cfg: VehicleConfig, main: ServiceMain, bus: Bus,
                         stop: asyncio.Event) -> int:
    keys = KeySpace(cfg.id)
    ctx = ServiceContext(name=name, config=cfg, keys=keys, bus=bus,
                         diag=Diagnostics(name, monotonic()))
    token = bus.liveliness_token(keys.health(name))
    log.info("%s: running for vehicle %s (%s)", name, cfg.id, cfg.kind.value)

    async def run_main() -> None:
        await main(ctx)
        raise _StopRequested

    async def wait_stop() -> None:
        await stop.wait()
        raise _StopRequested

    code = EXIT_OK
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(run_main(), name=f"{name}-main")
            tg.create_task(_diagnostics_loop(ctx), name=f"{name}-diag")
            tg.create_task(wait_stop(), name=f"{name}-stop")
    except* _StopRequested:
        log.info("%s: stopping", name)
    except* Exception as group:
        for exc in group.exceptions:
            if not isinstance(exc, _StopRequested):
                log.error("%s: fatal error: %s", name, exc, exc_info=exc)
        code = EXIT_FATAL
    finally:
        token.undeclare()
    return code


async def _diagnostics_loop(ctx: ServiceContext) -> None:
    pub = ctx.bus.publisher(ctx.keys.diagnostics(ctx.name))
    try:
        while True:
            await asyncio.sleep(DIAG_PERIOD_S)
            pub.send(ctx.diag.snapshot(ctx.clock()))
    finally:
        pub.undeclare()
