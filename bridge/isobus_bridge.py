"""``rowpilot bridge-isobus``: Zenoh <-> ISOBUS bridge to a steer-ready tractor.

The tractor's own steering controller (a Danfoss PVED-CL or the OEM's) takes ISO
11783-7 guidance: this bridge claims its address (ISO 11783-5), sends the
Guidance System Command (GSC, PGN 44288) every 100 ms on a drift-free grid, and
publishes the steering controller's Guidance Machine Info (GMI, PGN 44032) as
``steer/status``. docs/isobus.md has the messages and the rules; the decisions
are :class:`rowpilot.protocol.isobus_gate.IsobusGate`'s (the other bridges'
SteeringGate plus the machine's exits and reset handshake).

* "Intended to steer" only under a fresh signed supervisor grant bound to this
  bridge's challenge and a fresh signed ``steer/command`` (docs/bridges.md),
  while the machine is heard, accepting and its reset handshake done; "not
  intended" otherwise. A grant or command that goes stale between two GSCs, a
  supervisor or steering manual, a machine exit (operator override, command
  timeout, limit, lockout, not ready) and machine silence put a "not intended"
  on the bus at once (off the grid), latched until a new engagement.
* Nothing at all is sent before the address is claimed, nor after it is lost
  to a lower NAME (the bridge then says so on ``steer/status``, link down).
* The link rules are bridge-can's (python-can, any interface: socketcan,
  slcan, pcan, virtual, ...; ``--can-interface`` / ``--can-channel``): adapter
  loss -> manual, ``link_ok=False``, reconnect with backoff, latch until a new
  engagement, a new address claim and a fresh command.

Threads: python-can's reader thread hands every frame to the loop, nothing else
(as in bridge-can, whose reader, bus opening and shutdown are reused here).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can
import msgspec

from rowpilot.bridge.can_bridge import (
    HOUSEKEEPING_PERIOD_S,
    MAX_SEND_FAILURES,
    SEND_TIMEOUT_S,
    STABLE_LINK_S,
    _describe,
    _log_channel_label,
    open_bus,
    read_frames,
    shutdown_bus,
)
from rowpilot.bridge.core import Backoff, BusCondition, HeldAlarm, PeriodMeter, classify_error_frame
from rowpilot.bridge.realtime import apply_realtime_priority, sleep_until
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import CanCodecError, MessageDecodeError
from rowpilot.protocol.isobus_gate import GscDecision, IsobusGate, gsc_for, steer_status_from_gmi
from rowpilot.protocol.isobus_guidance import (
    GLOBAL_ADDRESS,
    PGN_ADDRESS_CLAIMED,
    PGN_GMI,
    PGN_REQUEST,
    AddressClaimer,
    ClaimState,
    IsoName,
    J1939Frame,
    decode_gmi,
    decode_id,
    gsc_frame,
)
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.steering_gate import link_down_status
from rowpilot.services.runtime.bus import Inbox, Overflow, Sample
from rowpilot.services.runtime.config import CanConfig, IsobusConfig, VehicleConfig, replace_section
from rowpilot.services.runtime.errors import ConfigError, DeviceError
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.schedule import Schedule
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)

SERVICE = "bridge-isobus"
WATCH_PERIOD_S = 0.01  # claim timers, machine silence, revocations between two GSCs
DOWN_STATUS_PERIOD_S = 0.1
# steer/status goes out at 50 Hz, as from the other bridges: each carries a fresh
# challenge, and a grant must answer one younger than 200 ms. Between two GMIs
# (every 80-100 ms) it repeats the latest with the same ``counter`` (the GMIs
# received), so a silent machine shows as a frozen counter at the supervisor.
STATUS_PERIOD_S = 0.02
COUNTER_MODULO = 256


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can-interface", metavar="NAME",
                        help="python-can interface: socketcan, slcan, pcan, kvaser, virtual, ... (overrides the config)")
    parser.add_argument("--can-channel", metavar="CHANNEL",
                        help="channel: can1, /dev/ttyACM0 (slcan), PCAN_USBBUS1, ... (overrides the config)")
    parser.add_argument("--bitrate", type=int, metavar="BIT/S", help="CAN bit rate (ISOBUS: 250000, the default)")
    parser.add_argument("--can-log", metavar="FILE", help="append every frame to FILE in candump format")
    parser.add_argument("--realtime-priority", type=int, metavar="N",
                        help="run SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE; 0 = normal)")


def with_overrides(cfg: VehicleConfig, args: argparse.Namespace) -> VehicleConfig:
    """The config with the CLI's bus options applied and checked (as bridge-can's)."""
    c = cfg.isobus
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
        raise ConfigError(f"isobus.interface = {c.interface!r} is not a python-can interface (known: {known})")
    if not 10_000 <= c.bitrate <= 1_000_000:
        raise ConfigError(f"--bitrate {c.bitrate} must be between 10 kbit/s and 1 Mbit/s")
    if not 0 <= c.realtime_priority <= 99:
        raise ConfigError(f"--realtime-priority {c.realtime_priority} must be 0..99")
    return replace_section(cfg, isobus=c)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = with_overrides(resolve_config(args, default_kind=m.VehicleKind.ISOBUS,
                                            only_kind=m.VehicleKind.ISOBUS), args)
        key = load_or_create_grant_key(cfg.security.grant_key_file)
    except ConfigError as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    setup_logging(args.log_level)
    apply_realtime_priority(cfg.isobus.realtime_priority, SERVICE)
    return run_service(SERVICE, args, functools.partial(main, key=key), default_kind=m.VehicleKind.ISOBUS,
                       config=cfg)


async def main(ctx: ServiceContext, key: bytes) -> None:
    await IsobusBridge(ctx, key).run()


def bus_config(c: IsobusConfig) -> CanConfig:
    """What bridge-can's ``open_bus`` needs, from the ``[isobus]`` section."""
    return CanConfig(interface=c.interface, channel=c.channel, bitrate=c.bitrate,
                     slcan_sleep_after_open_s=c.slcan_sleep_after_open_s)


def bridge_name(c: IsobusConfig) -> IsoName:
    return IsoName(identity_number=c.name_identity, manufacturer_code=c.name_manufacturer,
                   ecu_instance=c.name_ecu_instance, function_instance=c.name_function_instance,
                   device_class=1, self_configurable=c.self_configurable)


@dataclass
class _Link:
    bus: can.BusABC
    generation: int
    stop: threading.Event
    reader: threading.Thread
    failure: str | None = None
    send_failures: int = 0


class IsobusBridge:
    def __init__(self, ctx: ServiceContext, key: bytes) -> None:
        self.ctx = ctx
        self.cfg = ctx.config.isobus
        if ctx.config.kind is not m.VehicleKind.ISOBUS:
            log.warning("bridge-isobus: vehicle %s is %s; only isobus steer/command is sent",
                        ctx.config.id, ctx.config.kind.value)
        self.gate = IsobusGate(key, ctx.config.id, lambda: secrets.randbits(63),
                               command_timeout_s=self.cfg.command_timeout_s,
                               machine_timeout_s=self.cfg.machine_timeout_s)
        self.claimer = AddressClaimer(bridge_name(self.cfg), self.cfg.address)
        self.destination = self.cfg.steering_address  # 255: the global address
        self.period_s = 1.0 / self.cfg.rate_hz
        self.meter = PeriodMeter()
        self.status_pub = ctx.bus.publisher(ctx.keys.key(Signal.STEER_STATUS))
        self._link: _Link | None = None
        self._generation = 0
        self._last_gmi_at = 0.0
        self._last_gmi = None
        self._gmi_count = 0
        self._last_status_publish = -1.0
        self._last_down_publish = -1.0
        self._bus_alarm = HeldAlarm()
        self._trip_alarm = HeldAlarm()
        self._skipped_ticks = 0
        self._lost_logged = False
        self._writer: can.io.CanutilsLogWriter | None = None

    # -- tasks ----------------------------------------------------------------------------

    async def run(self) -> None:
        keys = self.ctx.keys
        modes = self.ctx.bus.subscribe(keys.key(Signal.SUPERVISOR_MODE), maxsize=8, overflow=Overflow.DROP_OLDEST)
        commands = self.ctx.bus.subscribe(keys.key(Signal.STEER_COMMAND), maxsize=8, overflow=Overflow.DROP_OLDEST)
        if self.cfg.log_file:
            self._writer = can.io.CanutilsLogWriter(self.cfg.log_file, channel=_log_channel_label(self.cfg.channel),
                                                    append=True)
            log.info("bridge-isobus: logging every frame to %s (candump format)", self.cfg.log_file)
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
        """A decision that no longer allows steering goes on the bus now, not at the next GSC."""
        if self.gate.intending and self._link is not None:
            decision = self.gate.decide(self.ctx.clock())
            if not decision.intended:
                self._transmit(decision)
                self.ctx.diag.count("early_not_intended_frames")

    # -- connection -----------------------------------------------------------------------------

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
            self.ctx.diag.count("link_losses")
            self.ctx.diag.status = "link_down"
            log.warning("bridge-isobus: CAN link lost: %s; reconnecting", reason)
            if time.monotonic() - up_since >= STABLE_LINK_S:
                backoff.reset()
            await self._wait_down(backoff.next_delay(), reason)

    async def _connect(self, backoff: Backoff, reason: str) -> can.BusABC:
        warned = False
        while True:
            self._publish_down(reason, force=True)
            try:
                bus = await asyncio.to_thread(open_bus, bus_config(self.cfg))
            except DeviceError as err:
                reason = str(err)
                if not warned:
                    log.warning("bridge-isobus: %s; retrying with backoff", err)
                    warned = True
                await self._wait_down(backoff.next_delay(), reason)
                continue
            log.info("bridge-isobus: CAN %s %s open at %d bit/s", self.cfg.interface, self.cfg.channel,
                     self.cfg.bitrate)
            return bus

    async def _wait_down(self, delay_s: float, reason: str) -> None:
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
        """Claim the address and send GSC on the grid until the link fails; returns why."""
        loop = asyncio.get_running_loop()
        self._generation += 1
        gen = self._generation
        stop = threading.Event()
        reader = threading.Thread(
            target=read_frames,
            args=(bus, stop, loop, functools.partial(self._on_frame, gen), functools.partial(self._on_failure, gen)),
            name="isobus-reader", daemon=True)
        link = _Link(bus, gen, stop, reader)
        now = self.ctx.clock()
        self.gate.link_restored(now)
        self._link = link
        self._last_gmi_at = now  # the machine gets machine_timeout_s to speak up
        self._last_gmi = None
        self._bus_alarm.clear()
        self._lost_logged = False
        self.ctx.diag.status = "claiming"
        self.ctx.diag.count("link_connects")
        self.meter.restart()
        reader.start()
        self._send_frames(self.claimer.start(now))
        try:
            async with asyncio.TaskGroup() as tg:
                watch = tg.create_task(self._watch(link))
                try:
                    await self._transmit_loop(link, loop)
                finally:
                    watch.cancel()
            return link.failure or "stopped"
        finally:
            if link.failure is None and self.claimer.can_send:
                self._transmit(GscDecision(False, reason="shutdown"))  # tell the machine now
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
            now = self.ctx.clock()
            if self.claimer.can_send:
                self.meter.mark(tick)
                self._transmit(self.gate.decide(now))
            else:
                self.meter.restart()
            schedule.advance(loop.time())
            self._skipped_ticks = schedule.skipped
            self._check_machine_silence(now)
            if tick >= next_housekeeping:
                next_housekeeping = tick + HOUSEKEEPING_PERIOD_S
                self._housekeeping(link, now)

    async def _watch(self, link: _Link) -> None:
        """Between two GSCs: the claim's timers, a trip on machine silence, and a
        grant or command going stale (all of which end "intended" at once)."""
        while link.failure is None:
            await asyncio.sleep(WATCH_PERIOD_S)
            now = self.ctx.clock()
            self._send_frames(self.claimer.poll(now))
            if self.claimer.can_send and self.ctx.diag.status == "claiming":
                self.ctx.diag.status = "ok"
                log.info("bridge-isobus: address %d (0x%02X) claimed", self.claimer.address, self.claimer.address)
            trip = self.gate.check(now)
            if trip is not None:
                self._machine_trip(trip.reason, trip.grant_dropped, now)
            else:
                self._revoke_at_once()
            if now - self._last_status_publish >= STATUS_PERIOD_S * 0.95:
                self._publish_status(now)

    def _on_failure(self, generation: int, reason: str) -> None:
        link = self._link
        if link is not None and link.generation == generation and link.failure is None:
            link.failure = reason

    # -- transmit ---------------------------------------------------------------------------------

    def _transmit(self, decision: GscDecision) -> None:
        if not self.claimer.can_send:
            return
        source = self.claimer.source
        frame = gsc_frame(gsc_for(decision), source, self.destination)
        if self._send(frame):
            self.ctx.diag.count("frames_tx_intended" if decision.intended else "frames_tx_not_intended")
            if not decision.intended and decision.reason is not None:
                self.ctx.diag.count(f"not_intended_{decision.reason}")
        self.gate.sent(decision)  # a failed send may still be on the wire: counted as sent

    def _send_frames(self, frames: list[J1939Frame]) -> None:
        for frame in frames:
            self._send(frame)

    def _send(self, frame: J1939Frame) -> bool:
        link = self._link
        if link is None or link.failure is not None:
            return False
        msg = can.Message(arbitration_id=frame.can_id, is_extended_id=True, data=frame.data,
                          timestamp=time.time(), is_rx=False)
        try:
            link.bus.send(msg, timeout=SEND_TIMEOUT_S)
        except Exception as err:  # noqa: BLE001 - any send failure counts towards "adapter lost"
            link.send_failures += 1
            self.ctx.diag.count("send_failures")
            log.debug("bridge-isobus: send failed: %s", _describe(err))
            if link.send_failures >= MAX_SEND_FAILURES and link.failure is None:
                link.failure = f"{link.send_failures} sends failed in a row: {_describe(err)}"
            return False
        link.send_failures = 0
        if self._writer is not None:
            self._writer.on_message_received(msg)
        return True

    # -- receive -------------------------------------------------------------------------------------

    def _on_frame(self, generation: int, msg: can.Message, received: float) -> None:
        link = self._link
        if link is None or link.generation != generation or link.failure is not None:
            return
        if self._writer is not None:
            self._writer.on_message_received(msg)
        if msg.is_error_frame:
            self._on_error_frame(link, msg, received)
            return
        if not msg.is_extended_id or msg.is_remote_frame:
            self.ctx.diag.count("frames_rx_other")
            return
        try:
            ident = decode_id(msg.arbitration_id)
        except CanCodecError:
            self.ctx.diag.count("frames_rx_other")
            return
        data = bytes(msg.data)
        if ident.pgn in (PGN_ADDRESS_CLAIMED, PGN_REQUEST):
            was = self.claimer.state
            self._send_frames(self.claimer.on_frame(msg.arbitration_id, data, received))
            if self.claimer.state is ClaimState.LOST and was is not ClaimState.LOST:
                self._address_lost(received)
            return
        if ident.pgn != PGN_GMI:
            self.ctx.diag.count("frames_rx_other")
            return
        if self.destination != GLOBAL_ADDRESS and ident.source != self.destination:
            self.ctx.diag.count("gmi_other_source")
            return
        if ident.destination not in (GLOBAL_ADDRESS, self.claimer.address):
            self.ctx.diag.count("gmi_other_destination")
            return
        try:
            info = decode_gmi(data)
        except CanCodecError as err:
            self.ctx.diag.decode_error("isobus/gmi", err, received, log)
            return
        self._last_gmi_at = received
        self._last_gmi = info
        self._gmi_count = (self._gmi_count + 1) % COUNTER_MODULO
        self.ctx.diag.tick("isobus/gmi", received)
        trip = self.gate.on_gmi(info, received)
        if trip is not None:
            self._machine_trip(trip.reason, trip.grant_dropped, received)
        self._publish_status(received)
        if self.ctx.diag.status == "machine_silent":
            self.ctx.diag.status = "ok" if self.claimer.can_send else "claiming"

    def _publish_status(self, now: float) -> None:
        """The latest GMI as steer/status, with a fresh challenge; nothing while the
        machine is silent or the address lost (link-down statuses say why)."""
        info = self._last_gmi
        if info is None or self.claimer.state is ClaimState.LOST or not self.gate.machine_fresh(now):
            return
        status = steer_status_from_gmi(info, self._last_gmi_at, intending=self.gate.intending,
                                       reset_pending=self.gate.reset_pending, alarm=self._alarm_text(now),
                                       nonce=self.gate.challenge(now))
        self.status_pub.send(msgspec.structs.replace(status, counter=self._gmi_count))
        self._last_status_publish = now
        self.ctx.diag.tick("steer/status", now)

    def _machine_trip(self, reason: str, grant_dropped: bool, now: float) -> None:
        """The machine left guidance (or went silent): "not intended" from this callback."""
        if grant_dropped or self.gate.intending:
            self._transmit(self.gate.decide(self.ctx.clock()))
            self.ctx.diag.count("machine_trips")
            self._trip_alarm.raise_(f"bridge tripped: {reason}", now)
            log.warning("bridge-isobus: %s: not intended sent, latched until a new engagement", reason)

    def _address_lost(self, now: float) -> None:
        self.gate.trip()
        self.ctx.diag.count("address_lost")
        self.ctx.diag.status = "address_lost"
        winner = self.claimer.lost_to
        text = (f"address {self.cfg.address} (0x{self.cfg.address:02X}) lost to NAME "
                f"{winner:016X}: sending nothing" if winner is not None else "no address: sending nothing")
        if not self._lost_logged:
            log.error("bridge-isobus: %s", text)
            self._lost_logged = True
        self._trip_alarm.raise_(text, now)
        self._publish_down(text, force=True)

    def _on_error_frame(self, link: _Link, msg: can.Message, received: float) -> None:
        condition = classify_error_frame(msg.arbitration_id, bytes(msg.data))
        self.ctx.diag.count(f"can_{condition.value}")
        if condition is BusCondition.BUS_OFF:
            if link.failure is None:
                link.failure = "CAN controller is bus-off"
        elif condition in (BusCondition.PASSIVE, BusCondition.WARNING, BusCondition.ERROR):
            if self._bus_alarm.text(received) != f"CAN {condition.value}":
                log.warning("bridge-isobus: CAN %s", condition.value)
            self._bus_alarm.raise_(f"CAN {condition.value}", received)

    def _alarm_text(self, now: float) -> str:
        return "; ".join(t for t in (self._bus_alarm.text(now), self._trip_alarm.text(now)) if t)

    def _check_machine_silence(self, now: float) -> None:
        if self.claimer.state is ClaimState.LOST:
            winner = self.claimer.lost_to
            self._publish_down(f"address {self.cfg.address} lost to NAME "
                               f"{winner if winner is None else f'{winner:016X}'}: sending nothing")
            return
        age = now - self._last_gmi_at
        if age > self.cfg.machine_timeout_s:
            self._publish_down(f"no GMI from the steering controller for {age * 1000.0:.0f} ms")
            self.ctx.diag.status = "machine_silent"

    # -- once a second -------------------------------------------------------------------------------

    def _housekeeping(self, link: _Link, now: float) -> None:
        try:
            state = link.bus.state
        except Exception:  # noqa: BLE001 - an interface without a readable state
            state = can.BusState.ACTIVE
        if state is can.BusState.ERROR and link.failure is None:
            link.failure = "CAN controller state is ERROR (bus-off)"
        elif state is can.BusState.PASSIVE:
            self._bus_alarm.raise_("CAN error_passive", now)
        counters = self.ctx.diag.counters
        stats = self.meter.stats()
        if stats.n:
            for name in ("p1", "p50", "p99", "min", "max"):
                counters[f"tx_period_{name}_us"] = round(getattr(stats, f"{name}_ms") * 1000.0)
        counters["tx_skipped_ticks"] = self._skipped_ticks
        counters.update(self.gate.counters())
        if self._writer is not None:
            self._writer.file.flush()
