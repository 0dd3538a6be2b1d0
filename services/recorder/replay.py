"""``rowpilot replay FILE.mcap``: republish a recording onto Zenoh with its
original timing, or faster.

Payload bytes go out unchanged, on the recorded keys (optionally under another
vehicle id: ``--remap-vehicle``), in file order, which is the order the recorder
received them. Timing follows the recorder's receipt times (``publish_time``:
one clock for the whole file; HLC times come from several publishers' clocks).
The schedule is drift-free: message *i* is due ``(t_i - t_0) / speed`` after the
start, measured from the start rather than from the previous message, so
sleeping late once does not delay everything after it. ``--speed 0`` sends as
fast as possible.

To run the navigator against a field day, replay the sensors only, e.g.
``--only 'rowpilot/*/gnss/**' --only 'rowpilot/*/compass/**'`` (or
``--exclude 'rowpilot/*/nav/**'``), so the replayed nav/* does not fight the
live navigator's. The replayer is a service (``health/replay``); unless
``--vehicle``/``--config`` says otherwise it runs under the replayed vehicle id.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import ROOT, keyexpr_intersects, validate_vehicle_id
from rowpilot.services.recorder.mcapio import RecordingError, RecordingReader, read_metadata
from rowpilot.services.runtime.bus import Publisher, ZenohBus
from rowpilot.services.runtime.config import VehicleConfig
from rowpilot.services.runtime.errors import ConfigError, ServiceError
from rowpilot.services.runtime.service import (EXIT_CONFIG, EXIT_FATAL, EXIT_OK, ServiceContext, resolve_config, serve,
                                      setup_logging)

log = logging.getLogger(__name__)

SERVICE = "replay"
# When running behind schedule (or at --speed 0), yield to the loop this often so
# signals and diagnostics are still served.
YIELD_EVERY = 256


@dataclass(frozen=True)
class ReplayOptions:
    path: Path
    speed: float = 1.0
    remap_vehicle: str | None = None
    only: tuple[str, ...] = ()
    exclude: tuple[str, ...] = ()


LINGER_S = 1.0


class ReplaySchedule:
    """When each message is due, in seconds after the replay started (drift-free).

    ``recorded_ns``: the message's recorded receipt time. Due times never go
    backwards (a wall-clock step at the recorder would otherwise reorder nothing
    but stall), and at speed 0 everything is due at once.
    """

    def __init__(self, speed: float) -> None:
        if speed < 0:
            raise ValueError("speed must be >= 0")
        self.speed = speed
        self._first_ns: int | None = None
        self._last_due_s = 0.0

    def due_s(self, recorded_ns: int) -> float:
        if self._first_ns is None:
            self._first_ns = recorded_ns
        if self.speed == 0:
            return 0.0
        due = (recorded_ns - self._first_ns) / 1e9 / self.speed
        self._last_due_s = max(self._last_due_s, due)
        return self._last_due_s


def remap_key(key: str, vehicle: str | None) -> str:
    """``rowpilot/<old>/...`` -> ``rowpilot/<vehicle>/...`` (other keys unchanged)."""
    if vehicle is None:
        return key
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return key
    parts[1] = vehicle
    return "/".join(parts)


def selected(key: str, only: tuple[str, ...], exclude: tuple[str, ...]) -> bool:
    """Whether a recorded key is replayed (filters match the recorded key)."""
    if only and not any(keyexpr_intersects(expr, key) for expr in only):
        return False
    return not any(keyexpr_intersects(expr, key) for expr in exclude)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording to replay")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="time factor: 1 = original timing (default), 2 = twice as fast, "
                             "0 = as fast as possible")
    parser.add_argument("--remap-vehicle", metavar="ID", default=None,
                        help="publish under this vehicle id instead of the recorded one")
    parser.add_argument("--only", metavar="KEYEXPR", action="append", default=[],
                        help="replay only recorded keys matching this (repeatable)")
    parser.add_argument("--exclude", metavar="KEYEXPR", action="append", default=[],
                        help="do not replay recorded keys matching this (repeatable)")


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """Validated options; raises ConfigError naming the bad option."""
    path = Path(args.file)
    if not path.is_file():
        raise ConfigError(f"{path}: no such recording")
    if not args.speed >= 0:  # refuses NaN too
        raise ConfigError(f"--speed must be >= 0, got {args.speed}")
    if args.remap_vehicle is not None:
        try:
            validate_vehicle_id(args.remap_vehicle)
        except InvalidKeyError as err:
            raise ConfigError(f"--remap-vehicle: {err}") from err
    return ReplayOptions(path=path, speed=args.speed, remap_vehicle=args.remap_vehicle,
                         only=tuple(args.only), exclude=tuple(args.exclude))


def _identity_args(args: argparse.Namespace, opts: ReplayOptions,
                   metadata: dict[str, str]) -> argparse.Namespace:
    """Run under the replayed vehicle's id unless the command line names one."""
    if args.vehicle is not None or args.config is not None:
        return args
    vehicle = opts.remap_vehicle or metadata.get("vehicle")
    return argparse.Namespace(**{**vars(args), "vehicle": vehicle}) if vehicle else args


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        opts = options_from_args(args)
        metadata = read_metadata(opts.path)  # refuses a file that is not a recording, up front
        cfg = resolve_config(_identity_args(args, opts, metadata))
    except (ConfigError, RecordingError) as err:
        log.error("%s", err)
        return EXIT_CONFIG
    try:
        return asyncio.run(_serve(cfg, opts))
    except KeyboardInterrupt:  # Ctrl-C while connecting
        return EXIT_OK


async def _serve(cfg: VehicleConfig, opts: ReplayOptions) -> int:
    """``run_service`` with the blocking bus (same runner, token, diagnostics, signals)."""
    try:
        bus = await ZenohBus.connect(cfg.zenoh)
    except ServiceError as err:
        log.error("%s: %s", SERVICE, err)
        return EXIT_FATAL
    try:
        return await serve(SERVICE, cfg, functools.partial(replay, opts), bus=bus)
    finally:
        bus.close()


async def replay(opts: ReplayOptions, ctx: ServiceContext) -> None:
    """Publish the recording once, on schedule; returns when it is done."""
    loop = asyncio.get_running_loop()
    schedule = ReplaySchedule(opts.speed)
    reader = RecordingReader(opts.path)
    publishers: dict[str, Publisher] = {}
    sent = 0
    start = loop.time()
    log.info("replaying %s at speed %s", opts.path, opts.speed or "max")
    try:
        for msg in reader:
            if not selected(msg.key, opts.only, opts.exclude):
                continue
            delay = start + schedule.due_s(msg.publish_time_ns) - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif sent % YIELD_EVERY == 0:
                await asyncio.sleep(0)
            key = remap_key(msg.key, opts.remap_vehicle)
            pub = publishers.get(key)
            if pub is None:
                # A replay at --speed 0 is one long burst: wait for slow subscribers, never drop.
                pub = publishers[key] = ctx.bus.publisher(key, block=True)
            pub.put(msg.payload)
            sent += 1
            ctx.diag.tick("replayed", ctx.clock())
        # put() returns once a sample is queued, not delivered: closing the session at
        # once could drop the tail of a fast replay. Let the transmit queues drain.
        await asyncio.sleep(LINGER_S)
    finally:
        for pub in publishers.values():
            pub.undeclare()
    ctx.diag.counters["replayed"] = sent
    tail = " (the recording ends in an incomplete record)" if reader.truncated else ""
    log.info("replayed %d samples in %.1f s%s", sent, loop.time() - start, tail)
