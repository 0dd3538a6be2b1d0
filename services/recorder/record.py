"""``rowpilot record [--out FILE.mcap] [KEYEXPR]``: every sample under a key
expression, with its Zenoh timestamp, into an MCAP file.

The recorder is an ordinary service (``health/recorder``, ``diag/recorder``) that
subscribes to ``KEYEXPR`` (default ``rowpilot/<vehicle>/**``) and appends each
sample in receipt order through :class:`~services.recorder.mcapio.RecordingWriter`.
Every ``--flush-interval`` (0.5 s) the chunk in progress goes to the OS and is
then fsynced from a worker thread, so a SIGKILL loses at most that interval and
a power cut little more. SIGINT/SIGTERM write the queued samples and the footer.
Delete samples are not recorded (rowpilot publishes none); they are counted.
Beside the raw channels it writes Foxglove channels (a map fix with the GST
covariance, the plan as GeoJSON, the frame transform in local metres:
services/recorder/foxglove.py) unless ``--no-foxglove``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from rowpilot.services.recorder import foxglove
from rowpilot.services.recorder.mcapio import DEFAULT_CHUNK_SIZE, RecordingWriter
from rowpilot.services.runtime.bus import Inbox, Overflow, Sample
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)

SERVICE = "recorder"
DEFAULT_FLUSH_INTERVAL_S = 0.5
# The promise is "a kill loses at most the last second": the interval must stay under it.
MAX_FLUSH_INTERVAL_S = 1.0
MIN_FLUSH_INTERVAL_S = 0.05
# A recorder rides out a slow disk (an SD card's fsync can stall) rather than drop:
# about a minute of a full vehicle's traffic (~1000 samples/s).
INBOX_DEPTH = 65536


@dataclass(frozen=True)
class RecordOptions:
    out: Path
    keyexpr: str
    overwrite: bool = False
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    chunk_size: int = DEFAULT_CHUNK_SIZE
    foxglove: bool = True  # derived Foxglove channels beside the raw ones


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("keyexpr", nargs="?", metavar="KEYEXPR",
                        help="Zenoh key expression to record (default: rowpilot/<vehicle>/**)")
    parser.add_argument("--out", metavar="FILE.mcap",
                        help="output file (default: rowpilot-<vehicle>-<UTC time>.mcap here)")
    parser.add_argument("--force", action="store_true", help="overwrite the output file if it exists")
    parser.add_argument("--flush-interval", type=float, default=DEFAULT_FLUSH_INTERVAL_S, metavar="S",
                        help=f"seconds between flushes to disk, at most {MAX_FLUSH_INTERVAL_S} "
                             f"(default {DEFAULT_FLUSH_INTERVAL_S})")
    parser.add_argument("--no-foxglove", action="store_true",
                        help="only the raw rowpilot channels (no foxglove.LocationFix / GeoJSON / FrameTransform)")


def default_output(vehicle: str, now_s: float) -> Path:
    stamp = datetime.datetime.fromtimestamp(now_s, tz=datetime.timezone.utc)
    return Path(f"rowpilot-{vehicle}-{stamp:%Y%m%dT%H%M%SZ}.mcap")


def options_from_args(args: argparse.Namespace, vehicle: str, now_s: float) -> RecordOptions:
    """Validated options; raises ConfigError naming the bad option."""
    keyexpr = args.keyexpr or f"rowpilot/{vehicle}/**"
    _check_keyexpr(keyexpr)
    if not MIN_FLUSH_INTERVAL_S <= args.flush_interval <= MAX_FLUSH_INTERVAL_S:
        raise ConfigError(f"--flush-interval must be within [{MIN_FLUSH_INTERVAL_S}, "
                          f"{MAX_FLUSH_INTERVAL_S}] s, got {args.flush_interval}")
    out = Path(args.out) if args.out else default_output(vehicle, now_s)
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (use --force to overwrite it)")
    return RecordOptions(out=out, keyexpr=keyexpr, overwrite=args.force,
                         flush_interval_s=args.flush_interval, foxglove=not getattr(args, "no_foxglove", False))


def _check_keyexpr(keyexpr: str) -> None:
    import zenoh

    try:
        zenoh.KeyExpr(keyexpr)
    except zenoh.ZError as err:
        raise ConfigError(f"KEYEXPR {keyexpr!r} is not a valid Zenoh key expression: "
                          f"{str(err).split(' at ')[0]}") from err


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        cfg = resolve_config(args)
        opts = options_from_args(args, cfg.id, time.time())
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_CONFIG
    return run_service(SERVICE, args, functools.partial(record, opts), config=cfg)


async def record(opts: RecordOptions, ctx: ServiceContext) -> None:
    """The recorder's main: runs until cancelled (a signal), then finishes the file."""
    inbox = ctx.bus.subscribe(opts.keyexpr, maxsize=INBOX_DEPTH, overflow=Overflow.DROP_NEWEST)
    fox = foxglove.FoxgloveChannels() if opts.foxglove else None
    with RecordingWriter(opts.out, vehicle=ctx.config.id, keyexpr=opts.keyexpr, start_time_s=ctx.clock(),
                         chunk_size=opts.chunk_size, overwrite=opts.overwrite) as writer:
        log.info("recording %s into %s", opts.keyexpr, opts.out)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(_write_samples(inbox, writer, ctx, fox), name="recorder-write")
                tg.create_task(_flush_periodically(inbox, writer, ctx, opts.flush_interval_s),
                               name="recorder-flush")
        finally:
            # Stopping: what already arrived still goes into the file, before the footer.
            while (sample := inbox.get_nowait()) is not None:
                _write(writer, sample, ctx, fox)
            log.info("%s: %d samples, %d payload bytes, %d dropped", opts.out, writer.samples,
                     writer.payload_bytes, inbox.dropped)


async def _write_samples(inbox: Inbox[Sample], writer: RecordingWriter, ctx: ServiceContext,
                         fox: foxglove.FoxgloveChannels | None = None) -> None:
    async for sample in inbox:
        _write(writer, sample, ctx, fox)


def _write(writer: RecordingWriter, sample: Sample, ctx: ServiceContext,
           fox: foxglove.FoxgloveChannels | None = None) -> None:
    if sample.deleted:
        ctx.diag.count("deletes_skipped")
        return
    writer.add(sample.key, sample.payload, received_s=sample.received, hlc_s=sample.timestamp)
    ctx.diag.tick("samples", sample.received)
    if fox is not None:
        for d in fox.derive(sample.key, sample.payload):
            writer.add_derived(d.topic, d.schema, foxglove.schema(d.schema), d.payload,
                               log_time_s=sample.timestamp if sample.timestamp is not None else sample.received,
                               received_s=sample.received)
        ctx.diag.counters["foxglove_messages"] = fox.written


async def _flush_periodically(inbox: Inbox[Sample], writer: RecordingWriter, ctx: ServiceContext,
                              interval_s: float) -> None:
    reported_drops = 0
    while True:
        await asyncio.sleep(interval_s)
        writer.flush()  # on the loop: the writer is not thread-safe; this is one os.write
        await asyncio.to_thread(writer.sync)  # fsync off the loop: it can stall on SD cards
        ctx.diag.counters["samples"] = writer.samples
        ctx.diag.counters["payload_bytes"] = writer.payload_bytes
        ctx.diag.set_drops(inbox.name, inbox.dropped)
        if inbox.dropped > reported_drops:
            log.warning("dropped %d samples so far: the disk does not keep up", inbox.dropped)
            reported_drops = inbox.dropped
