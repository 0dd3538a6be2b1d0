"""``rowpilot monitor``: the live dashboard's asyncio shell, and ``--once --json``.

The monitor is a read-only Zenoh client (docs/design.md, Deployment: the monitoring
role reads everything and may call only supervisor/engage). It therefore does
*not* run as a service: no ``health/monitor`` token, no ``diag/monitor``, which
its credentials would not allow and which would make it look like part of the
vehicle.

Staying current over a slow link: every key class has its own small
``DROP_OLDEST`` inbox; each frame drains every inbox, counts every arrival (for
rates) but decodes only the newest sample per key of the state streams, so a
backlog costs at most one inbox's worth of cheap work and the screen shows the
newest data, never a queue. Event-like streams (alarms, events) are applied in
order because each sample carries a different change.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import logging
import os
import platform
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TextIO

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import ROOT, KeySpace, Signal
from rowpilot.services.monitor import render
from rowpilot.services.monitor.state import EngageOutcome, Fleet, MonitorParams, VehicleSnapshot, engage_outcome
from rowpilot.services.runtime.bus import Bus, Inbox, LivelinessChange, Overflow, Sample, ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.services.runtime.errors import ConfigError, ServiceError
from rowpilot.services.runtime.service import EXIT_CONFIG, resolve_config, setup_logging

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_UNREACHABLE = 1
ONCE_POLL_S = 0.05  # --once: how often the collection loop looks at its inboxes

# High-rate state streams: only the newest sample of each key is shown.
STATE_SIGNALS: tuple[Signal, ...] = (
    Signal.SUPERVISOR_MODE, Signal.GNSS_FIX, Signal.GNSS_HEADING, Signal.COMPASS_ATTITUDE,
    Signal.NAV_STATE, Signal.NAV_STEER_REQUEST, Signal.STEER_COMMAND, Signal.STEER_STATUS,
    Signal.NAV_PLAN,
)
# One sample per change: every sample is applied, in order.
ORDERED_SIGNALS: tuple[Signal, ...] = (Signal.SUPERVISOR_ALARM, Signal.SUPERVISOR_EVENTS, Signal.NAV_EVENTS)


@dataclass(frozen=True)
class FeedParams:
    """Inbox sizes per key class."""

    # 50 Hz streams drawn at ~8 Hz: about 6 samples a frame; more is a backlog.
    state_maxsize: int = 8
    # Alarms and events come in bursts at a trip (one sample per alarm change).
    ordered_maxsize: int = 64
    # diag/<service>: one per service per second.
    diag_maxsize: int = 32
    liveliness_maxsize: int = 256


@dataclass(frozen=True)
class FrameStats:
    """What one :meth:`Feed.drain` did."""

    samples: int  # taken from the inboxes
    decoded: int  # decoded and applied (newest per state key + every ordered sample)
    dropped: int  # dropped by full inboxes since the previous frame (older than what is shown)
    liveliness: int


@dataclass
class _Subscription:
    inbox: Inbox[Sample]
    latest_only: bool
    dropped_seen: int = 0


def _keyexpr(vehicle: str | None, signal: Signal) -> str:
    """One signal of one vehicle (:class:`KeySpace`), or of every vehicle (the
    vehicle chunk a ``*``, which a :class:`KeySpace` cannot hold by design)."""
    return KeySpace(vehicle).key(signal) if vehicle is not None else f"{ROOT}/*/{signal.path}"


class Feed:
    """The monitor's subscriptions, drained once per frame into a :class:`Fleet`."""

    def __init__(self, bus: Bus, vehicle: str | None, params: FeedParams = FeedParams()) -> None:
        self._subs: list[_Subscription] = []
        for sig in STATE_SIGNALS:
            size = 2 if sig is Signal.NAV_PLAN else params.state_maxsize
            self._add(bus, _keyexpr(vehicle, sig), size, latest_only=True)
        for sig in ORDERED_SIGNALS:
            self._add(bus, _keyexpr(vehicle, sig), params.ordered_maxsize, latest_only=False)
        diag = KeySpace(vehicle).diagnostics_all() if vehicle is not None else f"{ROOT}/*/diag/*"
        self._add(bus, diag, params.diag_maxsize, latest_only=True)
        health = KeySpace(vehicle).health_all() if vehicle is not None else f"{ROOT}/*/health/*"
        self._live: Inbox[LivelinessChange] = bus.subscribe_liveliness(health, maxsize=params.liveliness_maxsize)
        self.dropped_total = 0

    def _add(self, bus: Bus, keyexpr: str, maxsize: int, *, latest_only: bool) -> None:
        inbox = bus.subscribe(keyexpr, maxsize=maxsize, overflow=Overflow.DROP_OLDEST)
        self._subs.append(_Subscription(inbox, latest_only))

    def drain(self, fleet: Fleet, now: float) -> FrameStats:
        """Take everything queued; apply the newest per state key and every event."""
        samples = decoded = dropped = 0
        for sub in self._subs:
            newest: dict[str, Sample] = {}
            while (sample := sub.inbox.get_nowait()) is not None:
                samples += 1
                fleet.count(sample.key, sample.received)
                if sample.deleted:
                    continue
                if sub.latest_only:
                    newest[sample.key] = sample
                else:
                    fleet.ingest(sample.key, sample.payload, sample.received)
                    decoded += 1
            for sample in newest.values():
                fleet.ingest(sample.key, sample.payload, sample.received)
                decoded += 1
            dropped += sub.inbox.dropped - sub.dropped_seen
            sub.dropped_seen = sub.inbox.dropped
        changes = 0
        while (change := self._live.get_nowait()) is not None:
            fleet.liveliness(change.key, change.alive, change.received)
            changes += 1
        fleet.advance(now)
        self.dropped_total += dropped
        return FrameStats(samples, decoded, dropped, changes)


# -- command line --------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("monitor")
    g.add_argument("--once", action="store_true",
                   help="collect briefly, print one snapshot and exit (1 if the vehicle is unreachable)")
    g.add_argument("--json", action="store_true", help="with --once: print the snapshot as JSON")
    g.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="with --once: give up after S seconds (default 5)")
    g.add_argument("--refresh-hz", type=float, default=8.0, metavar="HZ",
                   help="dashboard frames per second (default 8)")
    g.add_argument("--read-only", action="store_true", help="no engage/disengage keys")
    g.add_argument("--engage-timeout", type=float, default=2.0, metavar="S",
                   help="how long to wait for the supervisor's reply to an engage request (default 2)")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = resolve_config(args)
    except ConfigError as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    problem = _check_args(args)
    if problem:
        setup_logging(args.log_level)
        log.error("%s", problem)
        return EXIT_CONFIG
    # Without --vehicle the monitor shows every vehicle, unless a config names one.
    vehicle = args.vehicle or (cfg.id if args.config else None)
    try:
        if args.once:
            setup_logging(args.log_level)
            return asyncio.run(run_once(cfg.zenoh, vehicle, args.timeout, as_json=args.json))
        return asyncio.run(run_dashboard(cfg.zenoh, vehicle, args))
    except KeyboardInterrupt:
        return EXIT_OK
    except ConfigError as err:  # the Zenoh JSON5 file, found bad while connecting
        log.error("%s", err)
        return EXIT_CONFIG


def _check_args(args: argparse.Namespace) -> str:
    if args.json and not args.once:
        return "--json needs --once (the dashboard is for a terminal)"
    if not args.timeout > 0.0:
        return "--timeout must be > 0"
    if not 0.0 < args.refresh_hz <= 30.0:
        return "--refresh-hz must be in (0, 30]"
    if not args.engage_timeout > 0.0:
        return "--engage-timeout must be > 0"
    if not args.once and not sys.stdout.isatty():
        return "the dashboard needs a terminal; use --once --json for scripts"
    return ""


async def connect_within(settings: ZenohSettings, timeout_s: float) -> ZenohBus | None:
    """Join Zenoh, retrying until the router answers or ``timeout_s`` passes."""
    try:
        return await asyncio.wait_for(ZenohBus.connect(settings), timeout_s)
    except TimeoutError:
        return None
    except ConfigError:
        raise
    except ServiceError as err:
        log.error("%s", err)
        return None


# -- --once ------------------------------------------------------------------------------


async def run_once(settings: ZenohSettings, vehicle: str | None, timeout_s: float, *, as_json: bool,
                   out: TextIO | None = None, err: TextIO | None = None,
                   params: MonitorParams = MonitorParams()) -> int:
    """One snapshot: collect until every vehicle seen is complete (mode, fix, nav
    state, settled token list) or ``timeout_s``; print it; exit 1 if unreachable."""
    out = out or sys.stdout
    err = err or sys.stderr
    deadline = time.monotonic() + timeout_s
    endpoints = ", ".join(settings.connect) or "(no endpoint)"
    who = f"vehicle {vehicle} unreachable" if vehicle else "no vehicle reachable"
    bus = await connect_within(settings, timeout_s)
    if bus is None:
        err.write(f"rowpilot monitor: {who}: cannot join Zenoh at {endpoints} "
                  f"within {timeout_s:g} s\n")
        return EXIT_UNREACHABLE
    try:
        feed = Feed(bus, vehicle)
        fleet = Fleet(params, time.monotonic(), vehicle)
        while True:
            now = time.monotonic()
            feed.drain(fleet, now)
            if fleet.complete(now) or now >= deadline:
                break
            await asyncio.sleep(min(ONCE_POLL_S, max(0.0, deadline - now)))
    finally:
        bus.close()
    seen = [snap for snap in fleet.seen() if snap.reachable(now)]
    if not seen:
        err.write(f"rowpilot monitor: {who}: nothing received within {timeout_s:g} s "
                  f"via {endpoints}\n")
        return EXIT_UNREACHABLE
    if as_json:
        doc = seen[0].to_json(now) if vehicle else [snap.to_json(now) for snap in seen]
        out.write(json.dumps(doc) + "\n")
    else:
        out.write(render.render_text(seen[0], 120, 48, now=now, view=render.DashboardView(endpoint=endpoints),
                                     fleet=seen))
    return EXIT_OK


# -- the dashboard ---------------------------------------------------------------------


class _Stop(Exception):
    """Unwinds the dashboard's task group (q, SIGINT, SIGTERM)."""


@dataclass
class _Ui:
    """The dashboard's own state (keys, selection, engage requests)."""

    endpoint: str
    vehicle: str | None  # the detail vehicle; None until one is seen (all-vehicles mode)
    keys_allowed: bool
    connected: bool = False
    denied: bool = False
    pending: m.Mode | None = None
    last: EngageOutcome | None = None

    def view(self, drops: int, log_lines: tuple[str, ...]) -> render.DashboardView:
        note = "read-only" if not self.keys_allowed else (
            "not permitted for this session" if self.denied else "")
        return render.DashboardView(endpoint=self.endpoint, connected=self.connected, interactive=True,
                                    keys_enabled=self.keys_allowed and not self.denied and self.connected,
                                    keys_note=note, engage_pending=self.pending, last_engage=self.last,
                                    inbox_drops=drops, log_lines=log_lines)


class _RecentLog(logging.Handler):
    """Keeps the last few log lines for the dashboard (a full-screen display
    cannot share the terminal with a log stream)."""

    def __init__(self, lines: collections.deque[str]) -> None:
        super().__init__(logging.WARNING)
        self._lines = lines
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self._lines.append(self.format(record))


@contextlib.contextmanager
def _cbreak(stream: TextIO) -> Iterator[int | None]:
    """Single keys without Enter and without echo, restored on exit; None when
    the stream is not a terminal (no keys then)."""
    if not stream.isatty():
        yield None
        return
    import termios
    import tty

    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield fd
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _select(fleet: Fleet, ui: _Ui) -> VehicleSnapshot | None:
    """The detail vehicle: --vehicle, else the one picked with Tab, else the first seen."""
    seen = fleet.seen()
    if ui.vehicle is not None and ui.vehicle in fleet.vehicles:
        return fleet.vehicles[ui.vehicle]
    if seen:
        ui.vehicle = seen[0].vehicle
        return seen[0]
    return None


def _next_vehicle(fleet: Fleet, ui: _Ui) -> None:
    names = [s.vehicle for s in fleet.seen()]
    if len(names) > 1 and fleet.only is None:
        i = names.index(ui.vehicle) if ui.vehicle in names else -1
        ui.vehicle = names[(i + 1) % len(names)]


async def request_mode(bus: Bus, vehicle: str, mode: m.Mode, timeout_s: float, supervisor_alive: bool,
                       requester: str) -> EngageOutcome:
    """Ask supervisor/engage for ``mode``; an unanswered query is reported, not raised."""
    key = KeySpace(vehicle).key(Signal.SUPERVISOR_ENGAGE)
    payload = m.encode(m.EngageRequest(mode=mode, requester=requester))
    try:
        replies = await bus.query(key, payload, timeout_s)
    except (ServiceError, TimeoutError) as err:
        log.warning("engage query on %s failed: %s", key, err)
        replies = []
    return engage_outcome(mode, replies, supervisor_alive, time.monotonic())


async def run_dashboard(settings: ZenohSettings, vehicle: str | None, args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    log_lines: collections.deque[str] = collections.deque(maxlen=4)
    logging.basicConfig(level=getattr(logging, args.log_level, logging.INFO), handlers=[_RecentLog(log_lines)],
                        force=True)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    ui = _Ui(endpoint=", ".join(settings.connect), vehicle=vehicle, keys_allowed=not args.read_only)
    fleet = Fleet(MonitorParams(), time.monotonic(), vehicle)
    requests: Inbox[m.Mode] = Inbox(1, Overflow.DROP_NEWEST, "engage")
    redraw = asyncio.Event()
    period_s = 1.0 / args.refresh_hz
    feed: Feed | None = None

    def on_key(char: str) -> None:
        if char in "qQ":
            stop.set()
        elif char in "\tn":
            _next_vehicle(fleet, ui)
        elif char in "ed" and ui.keys_allowed and not ui.denied and ui.pending is None and ui.connected:
            ui.pending = m.Mode.AUTO if char == "e" else m.Mode.MANUAL
            requests.push(ui.pending)
        redraw.set()

    with _cbreak(sys.stdin) as fd, Live(console=Console(), screen=True, auto_refresh=False) as live:

        def draw() -> None:
            now = time.monotonic()
            if feed is not None:
                feed.drain(fleet, now)
            snap = _select(fleet, ui)
            view = ui.view(feed.dropped_total if feed else 0, tuple(log_lines))
            live.update(render.render_dashboard(snap, now, view, fleet.seen()), refresh=True)

        def on_stdin() -> None:
            assert fd is not None
            for char in os.read(fd, 64).decode(errors="ignore"):
                on_key(char)

        if fd is not None:
            loop.add_reader(fd, on_stdin)
        try:
            bus = await _connect_drawing(settings, draw, stop, period_s)
            if bus is None:
                return EXIT_OK
            ui.connected = True
            try:
                feed = Feed(bus, vehicle)
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(_frames(draw, redraw, period_s))
                    tg.create_task(_requests(bus, fleet, ui, requests, redraw, args.engage_timeout))
                    tg.create_task(_wait_stop(stop))
            except* _Stop:
                pass
            finally:
                bus.close()
        finally:
            if fd is not None:
                loop.remove_reader(fd)
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    return EXIT_OK


async def _connect_drawing(settings: ZenohSettings, draw: Callable[[], None], stop: asyncio.Event,
                           period_s: float) -> ZenohBus | None:
    """Connect (retrying) while the screen says so; None if stopped first."""
    connect = asyncio.ensure_future(ZenohBus.connect(settings))
    try:
        while not connect.done():
            draw()
            if stop.is_set():
                return None
            await asyncio.wait({connect}, timeout=period_s)
        return connect.result()
    finally:
        if not connect.done():
            connect.cancel()


async def _frames(draw: Callable[[], None], redraw: asyncio.Event, period_s: float) -> None:
    while True:
        draw()
        # asyncio.timeout, not wait_for: Python 3.11's wait_for swallows a
        # cancellation that coincides with the event being set (a 'q' press sets
        # both), which would leave this loop running after the group unwound.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(period_s):
                await redraw.wait()
        redraw.clear()


async def _requests(bus: Bus, fleet: Fleet, ui: _Ui, requests: Inbox[m.Mode], redraw: asyncio.Event,
                    timeout_s: float) -> None:
    requester = f"monitor@{platform.node() or 'unknown'}"
    async for mode in requests:
        snap = _select(fleet, ui)
        if snap is None:
            ui.pending = None
            continue
        alive = snap.services_alive().get("supervisor", False)
        outcome = await request_mode(bus, snap.vehicle, mode, timeout_s, alive, requester)
        ui.last = outcome
        ui.denied = ui.denied or outcome.probably_denied
        ui.pending = None
        redraw.set()


async def _wait_stop(stop: asyncio.Event) -> None:
    await stop.wait()
    raise _Stop
