"""``rowpilot bridge-can``: Zenoh <-> CAN bridge to the wheeled steering ECU.

Sends frame 0x005 at 50 Hz from ``steer/command`` and decodes 0x006 into
``steer/status`` (docs/protocol-can.md), through python-can with the interface,
channel and bitrate from the config or ``--can-interface``, ``--can-channel``,
``--bitrate`` (socketcan, slcan, pcan, kvaser, virtual, ...; 500 kbit/s default).
The decisions are :mod:`bridge.core`'s; docs/bridges.md has the rules.

Threads and the loop: python-can has no asyncio receive, so one reader thread per
connection blocks in ``bus.recv`` and hands every frame (with its receipt stamp) to
the loop with ``call_soon_threadsafe``, nothing else. Everything else runs on the
loop: the 50 Hz transmit on a drift-free grid, ``supervisor/mode`` and
``steer/command`` handling, and the local torque trip, which sends its manual frame
from the very callback that decoded the 0x006 (not at the next tick).

Adapter loss: any exception from ``send`` or ``recv`` (python-can's CanError, the
serial errors of a vanished slcan adapter, OS errors), a bus-off error frame or a
controller state of ERROR ends the connection: the bus is shut down, ``steer/status``
says ``link_ok=False`` with the reason in ``alarm`` (every 100 ms), and the bridge
reopens with backoff. After a reconnect it sends manual until a new engagement and
a command received after the reconnect (never a set-point from before the outage).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import secrets
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can

from rowpilot.bridge.core import Backoff, BusCondition, HeldAlarm, PeriodMeter, classify_error_frame
from rowpilot.bridge.realtime import apply_realtime_priority, sleep_until
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import CanCodecError, MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.steering_can import ECU_TIMEOUT_S, ECU_TO_HOST_ID, HOST_TO_ECU_ID, EcuStatus, counter_step, decode_ecu_status
from rowpilot.protocol.steering_gate import (
    Decision,
    GateParams,
    SteeringGate,
    can_frame_data,
    link_down_status,
    steer_status_from_ecu,
)
from rowpilot.services.runtime.bus import Inbox, Overflow, Sample
from rowpilot.services.runtime.schedule import Schedule
from rowpilot.services.runtime.config import CanConfig, VehicleConfig, replace_section
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.errors import ConfigError, DeviceError
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)

SERVICE = "bridge-can"
RECV_TIMEOUT_S = 0.05  # how long the reader blocks before looking at its stop flag
# A send that cannot leave in 50 ms has failed (a quarter of the ECU's 200 ms).
SEND_TIMEOUT_S = 0.05
# Consecutive failed sends that mean the adapter is lost. Not 1: pyserial (slcan)
# raises a write timeout even after a complete write when the thread was descheduled
# for longer than the timeout around os.write (seen on a loaded 2-core machine). A
# vanished adapter also fails recv, which ends the link at once.
MAX_SEND_FAILURES = 3
# slcan's own serial read timeout: how often its reader wakes with nothing to read.
# A frame still wakes it at once; python-can's 1 ms default costs 1000 wake-ups a second.
SLCAN_READ_TIMEOUT_S = 0.01
# No 0x006 for the ECU's own timeout: the ECU (or its wiring) is gone although the
# adapter is fine; steer/status says so rather than going quiet.
ECU_SILENCE_S = ECU_TIMEOUT_S
DOWN_STATUS_PERIOD_S = 0.1  # link_ok=False steer/status rate while down (2x the 200 ms deadline)
HOUSEKEEPING_PERIOD_S = 1.0  # controller-state poll, diagnostics export, log flush
# The backoff restarts from its initial delay only after the link has held this long,
# so an adapter that fails right after every open is not hammered at 10 Hz.
STABLE_LINK_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can-interface", metavar="NAME",
                        help="python-can interface: socketcan, slcan, pcan, kvaser, virtual, ... (overrides the config)")
    parser.add_argument("--can-channel", metavar="CHANNEL",
                        help="channel: can0, /dev/ttyACM0 (slcan), PCAN_USBBUS1, ... (overrides the config)")
    parser.add_argument("--bitrate", type=int, metavar="BIT/S", help="CAN bit rate (default 500000)")
    parser.add_argument("--can-log", metavar="FILE", help="append every frame to FILE in candump format")
    parser.add_argument("--realtime-priority", type=int, metavar="N",
                        help="run SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE; 0 = normal)")


def with_overrides(cfg: VehicleConfig, args: argparse.Namespace) -> VehicleConfig:
    """The config with the CLI's CAN options applied and checked."""
    c = cfg.can
    c = replace_section(
        c,
        interface=args.can_interface or c.interface,
        channel=args.can_channel or c.channel,
        bitrate=args.bitrate if args.bitrate is not None else c.bitrate,
        log_file=args.can_log if args.can_log is not None else c.log_file,
        realtime_priority=args.realtime_priority if args.realtime_priority is not None else c.realtime_priority,
    )
    if c.interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise ConfigError(f"can.interface = {c.interface!r} is not a python-can interface (known: {known})")
    if not 10_000 <= c.bitrate <= 1_000_000:
        raise ConfigError(f"--bitrate {c.bitrate} must be between 10 kbit/s and 1 Mbit/s")
    if not 0 <= c.realtime_priority <= 99:
        raise ConfigError(f"--realtime-priority {c.realtime_priority} must be 0..99")
    return replace_section(cfg, can=c)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = with_overrides(resolve_config(args, default_kind=m.VehicleKind.WHEELED,
                                            only_kind=m.VehicleKind.WHEELED), args)
        key = load_or_create_grant_key(cfg.security.grant_key_file)
    except ConfigError as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    setup_logging(args.log_level)
    apply_realtime_priority(cfg.can.realtime_priority, SERVICE)  # before any thread starts: they inherit it
    return run_service(SERVICE, args, functools.partial(main, key=key), default_kind=m.VehicleKind.WHEELED,
                       config=cfg)


async def main(ctx: ServiceContext, key: bytes) -> None:
    await CanBridge(ctx, key).run()


# -- python-can, off the loop ----------------------------------------------------------


def open_bus(c: CanConfig) -> can.BusABC:
    """Open the configured bus (blocking: run it in a thread). Raises DeviceError."""
    try:
        if c.interface == "slcan":
            # python-can's slcan sleeps 2 s after opening by default (adapters that reset
            # on open); the config says how long this adapter needs.
            return can.Bus(interface="slcan", channel=c.channel, bitrate=c.bitrate,
                           sleep_after_open=c.slcan_sleep_after_open_s, timeout=SLCAN_READ_TIMEOUT_S)
        return can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate)
    except Exception as err:  # noqa: BLE001 - CanError, serial and OS errors, ValueError: all "cannot open"
        raise DeviceError(f"cannot open CAN {c.interface} {c.channel}: {err}") from err


def shutdown_bus(bus: can.BusABC) -> None:
    """Shut a bus down, whatever state its device is in (blocking)."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - the device may be gone; nothing to recover
        log.debug("CAN bus shutdown failed", exc_info=True)
        # python-can's slcan writes "C" before closing its port, so a vanished adapter
        # makes shutdown() raise with the port still open: close it, or every
        # reconnect would leak a descriptor.
        port = getattr(bus, "serialPortOrig", None)
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001
                log.debug("closing the slcan port failed", exc_info=True)


FrameHandler = Callable[[can.Message, float], None]
FailureHandler = Callable[[str], None]


def read_frames(bus: can.BusABC, stop: threading.Event, loop: asyncio.AbstractEventLoop,
                on_frame: FrameHandler, on_failure: FailureHandler) -> None:
    """Reader thread: block in recv, hand each frame (and its receipt stamp) to the loop.

    Any exception from recv is the adapter failing; it is handed over once and the
    thread ends. Nothing here touches the bridge's state.
    """
    while not stop.is_set():
        try:
            msg = bus.recv(timeout=RECV_TIMEOUT_S)
        except Exception as err:  # noqa: BLE001 - any recv failure means the adapter is lost
            if not stop.is_set():
                _hand_over(loop, on_failure, f"receive failed: {_describe(err)}")
            return
        if msg is not None and not _hand_over(loop, on_frame, msg, time.monotonic()):
            return


def _describe(err: BaseException) -> str:
    """The error and its causes (python-can wraps the serial/OS error that says why)."""
    parts = [str(err) or type(err).__name__]
    cause = err.__cause__
    while cause is not None and len(parts) < 4:
        parts.append(str(cause) or type(cause).__name__)
        cause = cause.__cause__
    return ": ".join(parts)


def _hand_over(loop: asyncio.AbstractEventLoop, fn: Callable[..., None], *args: object) -> bool:
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:  # loop closed: shutting down
        return False
    return True


def _log_channel_label(channel: str) -> str:
    """candump's channel column must be one word (an slcan path like /dev/pts/3 is not)."""
    return channel if re.fullmatch(r"[A-Za-z0-9_.\-]+", channel) else "can0"


# -- the bridge ------------------------------------------------------------------------------


@dataclass
class _Link:
    """One open connection."""

    bus: can.BusABC
    generation: int
    stop: threading.Event
    reader: threading.Thread
    failure: str | None = None
    send_failures: int = 0  # consecutive


class CanBridge:
    def __init__(self, ctx: ServiceContext, key: bytes) -> None:
        self.ctx = ctx
        self.cfg = ctx.config.can
        if ctx.config.kind is not m.VehicleKind.WHEELED:
            log.warning("bridge-can: vehicle %s is %s; only wheeled steer/command is sent",
                        ctx.config.id, ctx.config.kind.value)
        # Grants are signed with the vehicle's key and answer this bridge's own
        # challenges (protocol/grant.py): a nonce from the OS's random source per status.
        self.gate = SteeringGate(GateParams(kind=m.VehicleKind.WHEELED, command_timeout_s=self.cfg.command_timeout_s),
                                 key, ctx.config.id, lambda: secrets.randbits(63))
        self.torque_threshold_mv = ctx.config.supervisor.torque_threshold_mv
        self.period_s = 1.0 / self.cfg.rate_hz
        self.meter = PeriodMeter()
        self.status_pub = ctx.bus.publisher(ctx.keys.key(Signal.STEER_STATUS))
        self._link: _Link | None = None
        self._generation = 0
        self._sent_auto = False
        self._last_status: EcuStatus | None = None
        self._last_status_at = 0.0
        self._last_down_publish = -1.0
        self._bus_alarm = HeldAlarm()
        self._trip_alarm = HeldAlarm()
        self._skipped_ticks = 0
        self._writer: can.io.CanutilsLogWriter | None = None

    # -- tasks ------------------------------------------------------------------------

    async def run(self) -> None:
        keys = self.ctx.keys
        modes = self.ctx.bus.subscribe(keys.key(Signal.SUPERVISOR_MODE), maxsize=8, overflow=Overflow.DROP_OLDEST)
        commands = self.ctx.bus.subscribe(keys.key(Signal.STEER_COMMAND), maxsize=8, overflow=Overflow.DROP_OLDEST)
        if self.cfg.log_file:
            self._writer = can.io.CanutilsLogWriter(self.cfg.log_file, channel=_log_channel_label(self.cfg.channel),
                                                    append=True)
            log.info("bridge-can: logging every frame to %s (candump format)", self.cfg.log_file)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._consume(modes, "supervisor/mode", self._on_mode))
                tg.create_task(self._consume(commands, "steer/command", self._on_command))
                tg.create_task(self._keep_link())
        finally:
            if self._writer is not None:
                self._writer.stop()

    async def _consume(self, inbox: Inbox[Sample], stream: str, handle: Callable[[Sample], None]) -> None:
        async for sample in inbox:
            if sample.deleted:
                continue
            try:
                handle(sample)
            except MessageDecodeError as err:
                self.ctx.diag.decode_error(stream, err, self.ctx.clock(), log)
                continue
            self.ctx.diag.tick(stream, sample.received)
            self.ctx.diag.set_drops(stream, inbox.dropped)
            self._revoke_at_once()

    def _on_mode(self, sample: Sample) -> None:
        self.gate.on_mode(m.decode(sample.payload, m.SupervisorMode, sample.key), sample.received)

    def _on_command(self, sample: Sample) -> None:
        self.gate.on_command(m.decode(sample.payload, m.SteerCommand, sample.key), sample.received)

    def _revoke_at_once(self) -> None:
        """An input that ends auto (supervisor manual, steering manual) is on the bus
        now, not at the next tick."""
        if self._sent_auto and self._link is not None:
            decision = self.gate.decide(self.ctx.clock())
            if not decision.auto:
                self._transmit(decision)
                self.ctx.diag.count("early_manual_frames")

    # -- connection ---------------------------------------------------------------------

    async def _keep_link(self) -> None:
        backoff = Backoff(self.cfg.reconnect_initial_s, self.cfg.reconnect_max_s)
        reason = "not connected yet"
        while True:
            bus = await self._connect(backoff, reason)
            up_since = time.monotonic()
            try:
                reason = await self._serve(bus)
            finally:
                await asyncio.to_thread(shutdown_bus, bus)
            self.gate.link_lost()
            self._sent_auto = False
            self.ctx.diag.count("link_losses")
            self.ctx.diag.status = "link_down"
            log.warning("bridge-can: CAN link lost: %s; reconnecting", reason)
            if time.monotonic() - up_since >= STABLE_LINK_S:
                backoff.reset()
            await self._wait_down(backoff.next_delay(), reason)

    async def _connect(self, backoff: Backoff, reason: str) -> can.BusABC:
        warned = False
        while True:
            self._publish_down(reason, force=True)
            try:
                bus = await asyncio.to_thread(open_bus, self.cfg)
            except DeviceError as err:
                reason = str(err)
                if not warned:
                    log.warning("bridge-can: %s; retrying with backoff", err)
                    warned = True
                await self._wait_down(backoff.next_delay(), reason)
                continue
            log.info("bridge-can: CAN %s %s open at %d bit/s", self.cfg.interface, self.cfg.channel, self.cfg.bitrate)
            return bus

    async def _wait_down(self, delay_s: float, reason: str) -> None:
        """Wait while down, saying so on steer/status every DOWN_STATUS_PERIOD_S."""
        end = time.monotonic() + delay_s
        while True:
            self._publish_down(reason)
            remaining = end - time.monotonic()
            if remaining <= 0.0:
                return
            await asyncio.sleep(min(remaining, DOWN_STATUS_PERIOD_S))

    def _publish_down(self, reason: str, force: bool = False) -> None:
        now = self.ctx.clock()
        if force or now - self._last_down_publish >= DOWN_STATUS_PERIOD_S * 0.9:
            self.status_pub.send(link_down_status(now, reason, self.gate.challenge(now)))
            self._last_down_publish = now

    async def _serve(self, bus: can.BusABC) -> str:
        """Transmit on the 50 Hz grid until the link fails; returns why."""
        loop = asyncio.get_running_loop()
        self._generation += 1
        gen = self._generation
        stop = threading.Event()
        reader = threading.Thread(
            target=read_frames,
            args=(bus, stop, loop, functools.partial(self._on_frame, gen), functools.partial(self._on_failure, gen)),
            name="can-reader", daemon=True)
        link = _Link(bus, gen, stop, reader)
        now = self.ctx.clock()
        self.gate.link_restored(now)
        self._link = link
        self._sent_auto = False
        self._last_status_at = now  # the ECU gets ECU_SILENCE_S to speak up
        self._last_status = None
        self._bus_alarm.clear()
        self.ctx.diag.status = "ok"
        self.ctx.diag.count("link_connects")
        self.meter.restart()
        reader.start()
        try:
            await self._transmit_loop(link, loop)
            return link.failure or "stopped"
        finally:
            if link.failure is None:
                # Leaving on shutdown with the adapter still fine: tell the ECU now
                # rather than letting it time out.
                self._transmit(Decision(auto=False))
            self._link = None
            stop.set()
            await asyncio.to_thread(reader.join, 1.0)

    async def _transmit_loop(self, link: _Link, loop: asyncio.AbstractEventLoop) -> None:
        schedule = Schedule(self.period_s, loop.time())
        next_housekeeping = loop.time() + HOUSEKEEPING_PERIOD_S
        while link.failure is None:
            await sleep_until(loop, schedule.deadline)
            if link.failure is not None:
                return
            tick = loop.time()
            self.meter.mark(tick)
            now = self.ctx.clock()
            self._transmit(self.gate.decide(now))
            schedule.advance(loop.time())
            self._skipped_ticks = schedule.skipped
            self._check_ecu_silence(now)
            if tick >= next_housekeeping:
                next_housekeeping = tick + HOUSEKEEPING_PERIOD_S
                self._housekeeping(link, now)

    def _on_failure(self, generation: int, reason: str) -> None:
        link = self._link
        if link is not None and link.generation == generation:
            self._fail(link, reason)

    def _fail(self, link: _Link, reason: str) -> None:
        if link.failure is None:
            link.failure = reason

    # -- transmit --------------------------------------------------------------------------

    def _transmit(self, decision: Decision) -> None:
        link = self._link
        if link is None or link.failure is not None:
            return
        msg = can.Message(arbitration_id=HOST_TO_ECU_ID, is_extended_id=False, data=can_frame_data(decision),
                          timestamp=time.time(), is_rx=False)
        try:
            link.bus.send(msg, timeout=SEND_TIMEOUT_S)
        except Exception as err:  # noqa: BLE001 - any send failure counts towards "adapter lost"
            link.send_failures += 1
            self.ctx.diag.count("send_failures")
            log.debug("bridge-can: send failed: %s", _describe(err))
            if link.send_failures >= MAX_SEND_FAILURES:
                self._fail(link, f"{link.send_failures} sends failed in a row: {_describe(err)}")
            # The frame may be on the wire: a later revocation must still send manual.
            self._sent_auto = self._sent_auto or decision.auto
            return
        link.send_failures = 0
        self._sent_auto = decision.auto
        self.ctx.diag.count("frames_tx_auto" if decision.auto else "frames_tx_manual")
        if not decision.auto and decision.reason is not None:
            self.ctx.diag.count(f"manual_{decision.reason.value}")
        if self._writer is not None:
            self._writer.on_message_received(msg)

    # -- receive ------------------------------------------------------------------------------

    def _on_frame(self, generation: int, msg: can.Message, received: float) -> None:
        link = self._link
        if link is None or link.generation != generation or link.failure is not None:
            return  # a frame from a connection already given up
        if self._writer is not None:
            self._writer.on_message_received(msg)
        if msg.is_error_frame:
            self._on_error_frame(link, msg, received)
            return
        if msg.arbitration_id != ECU_TO_HOST_ID or msg.is_extended_id or msg.is_remote_frame:
            self.ctx.diag.count("frames_rx_other")
            return
        try:
            status = decode_ecu_status(bytes(msg.data))
        except CanCodecError as err:
            self.ctx.diag.decode_error("can/0x006", err, received, log)
            return
        self._local_trip(status, received)
        self._track_counter(status)
        self._last_status = status
        self._last_status_at = received
        self.status_pub.send(steer_status_from_ecu(status, received, self._alarm_text(received),
                                                   self.gate.challenge(received)))
        self.ctx.diag.tick("steer/status", received)

    def _local_trip(self, status: EcuStatus, received: float) -> None:
        """Second line of defence: an override in the status ends auto from this
        callback, latched until a new engagement (docs/bridges.md)."""
        trip = self.gate.on_ecu_status(status, self.torque_threshold_mv)
        if trip is None or not (trip.grant_dropped or self._sent_auto):
            return
        reason = trip.reason
        self._transmit(self.gate.decide(self.ctx.clock()))
        self.ctx.diag.count("local_trips")
        self._trip_alarm.raise_(f"bridge tripped: {reason}", received)
        log.warning("bridge-can: %s: manual sent, auto latched until a new engagement", reason)

    def _track_counter(self, status: EcuStatus) -> None:
        previous = self._last_status
        if previous is None:
            return
        step = counter_step(previous.counter, status.counter)
        if step == 0:
            self.ctx.diag.count("status_counter_frozen")
        elif step > 1:
            self.ctx.diag.count("status_frames_lost", step - 1)

    def _on_error_frame(self, link: _Link, msg: can.Message, received: float) -> None:
        condition = classify_error_frame(msg.arbitration_id, bytes(msg.data))
        self.ctx.diag.count(f"can_{condition.value}")
        if condition is BusCondition.BUS_OFF:
            self._fail(link, "CAN controller is bus-off")
        elif condition in (BusCondition.PASSIVE, BusCondition.WARNING, BusCondition.ERROR):
            self._raise_bus_alarm(f"CAN {condition.value}", received)

    def _raise_bus_alarm(self, text: str, now: float) -> None:
        if self._bus_alarm.text(now) != text:
            log.warning("bridge-can: %s", text)
        self._bus_alarm.raise_(text, now)

    def _alarm_text(self, now: float) -> str:
        return "; ".join(t for t in (self._bus_alarm.text(now), self._trip_alarm.text(now)) if t)

    def _check_ecu_silence(self, now: float) -> None:
        age = now - self._last_status_at
        if age > ECU_SILENCE_S:
            self._publish_down(f"no 0x006 from the ECU for {age * 1000.0:.0f} ms")
            self.ctx.diag.status = "ecu_silent"
        elif self.ctx.diag.status == "ecu_silent":
            self.ctx.diag.status = "ok"

    # -- once a second ---------------------------------------------------------------------------

    def _housekeeping(self, link: _Link, now: float) -> None:
        try:
            state = link.bus.state
        except Exception:  # noqa: BLE001 - an interface without a readable state
            state = can.BusState.ACTIVE
        if state is can.BusState.ERROR:
            self._fail(link, "CAN controller state is ERROR (bus-off)")
        elif state is can.BusState.PASSIVE:
            self._raise_bus_alarm("CAN error_passive", now)
        self._export_diagnostics()
        if self._writer is not None:
            self._writer.file.flush()

    def _export_diagnostics(self) -> None:
        counters = self.ctx.diag.counters
        stats = self.meter.stats()
        if stats.n:
            for name in ("p1", "p50", "p99", "min", "max"):
                counters[f"tx_period_{name}_us"] = round(getattr(stats, f"{name}_ms") * 1000.0)
        counters["tx_skipped_ticks"] = self._skipped_ticks
        counters.update(self.gate.counters())
