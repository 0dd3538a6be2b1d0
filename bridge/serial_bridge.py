"""``rowpilot bridge-serial``: Zenoh <-> RS232 bridge to the tracked sprayer's
steering controller (docs/protocol-rs232.md).

The same role as ``bridge-can`` over pyserial: a host frame at 50 Hz (the config's
``serial_steering.rate_hz``) from ``steer/command``, gated by the same
:class:`bridge.core.SteeringGate` (auto only under a supervisor grant received less
than 200 ms ago, latched after a link loss until a new engagement), and every
``ControllerStatus`` published as ``steer/status``.

* A command with ``valve_direction``/``valve_flow_pct`` (the steering service runs
  the heading PID) goes out as a ``ValveCommand``; one without as a
  ``SteerSetpoint`` whose Δψ is positive clockwise (the paper's ψ2 - ψ1), the
  opposite sign of rowpilot's positive-left angles.
* Manual is ``ValveCommand(MANUAL, NONE, 0 %)``: both valves off.
* The port is a :class:`~services.runtime.serial_link.SerialLink` (reopen with
  backoff; ``--port`` may be a device, a pty or a pyserial URL). While it is down,
  or while the controller is silent for 200 ms, ``steer/status`` says
  ``link_ok=False`` every 100 ms with the reason.
* ``echo_seq`` shows whether the controller accepts our frames; when it lags by
  more than ten frames (200 ms at 50 Hz), ``steer/status`` carries an alarm.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import secrets
from typing import Callable

from rowpilot.bridge.core import PeriodMeter, echo_lag
from rowpilot.bridge.realtime import apply_realtime_priority, sleep_until
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.steering_serial import COMMS_TIMEOUT_S, ControllerStatus, SerialFramer, encode_frame
from rowpilot.protocol.steering_gate import (
    Decision,
    GateParams,
    SteeringGate,
    link_down_status,
    serial_message,
    steer_status_from_controller,
)
from rowpilot.services.runtime.bus import Inbox, Overflow, Sample
from rowpilot.services.runtime.schedule import Schedule
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.errors import ConfigError, DeviceError
from rowpilot.services.runtime.serial_link import SerialLink, SerialSettings
from rowpilot.services.runtime.service import EXIT_CONFIG, ServiceContext, resolve_config, run_service, setup_logging

log = logging.getLogger(__name__)

SERVICE = "bridge-serial"
CONTROLLER_SILENCE_S = COMMS_TIMEOUT_S  # the controller's status is 50 Hz; 200 ms without is "gone"
DOWN_STATUS_PERIOD_S = 0.1
ECHO_LAG_ALARM_FRAMES = 10  # 200 ms of host frames at 50 Hz not accepted
HOUSEKEEPING_PERIOD_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="device path or pyserial URL of the steering controller (overrides the config)")
    parser.add_argument("--baud", type=int, help="baud rate (overrides the config; default 115200 8N1)")
    parser.add_argument("--realtime-priority", type=int, metavar="N",
                        help="run SCHED_FIFO at priority N (1..99; needs CAP_SYS_NICE; 0 = normal)")


def with_overrides(cfg: VehicleConfig, args: argparse.Namespace) -> VehicleConfig:
    s = cfg.serial_steering
    s = replace_section(
        s, port=args.port or s.port, baud=args.baud if args.baud is not None else s.baud,
        realtime_priority=args.realtime_priority if args.realtime_priority is not None else s.realtime_priority)
    if s.baud <= 0:
        raise ConfigError(f"--baud {s.baud} must be a positive baud rate")
    if not 0 <= s.realtime_priority <= 99:
        raise ConfigError(f"--realtime-priority {s.realtime_priority} must be 0..99")
    return replace_section(cfg, serial_steering=s)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = with_overrides(resolve_config(args, default_kind=m.VehicleKind.TRACKED,
                                            only_kind=m.VehicleKind.TRACKED), args)
        key = load_or_create_grant_key(cfg.security.grant_key_file)
    except ConfigError as err:
        setup_logging(args.log_level)
        log.error("%s", err)
        return EXIT_CONFIG
    setup_logging(args.log_level)
    apply_realtime_priority(cfg.serial_steering.realtime_priority, SERVICE)  # threads started later inherit it
    return run_service(SERVICE, args, functools.partial(main, key=key), default_kind=m.VehicleKind.TRACKED,
                       config=cfg)


async def main(ctx: ServiceContext, key: bytes) -> None:
    await SerialBridge(ctx, key).run()


class SerialBridge:
    def __init__(self, ctx: ServiceContext, key: bytes) -> None:
        self.ctx = ctx
        self.cfg = ctx.config.serial_steering
        if ctx.config.kind is not m.VehicleKind.TRACKED:
            log.warning("bridge-serial: vehicle %s is %s; only tracked steer/command is sent",
                        ctx.config.id, ctx.config.kind.value)
        # Grants are signed with the vehicle's key and answer this bridge's own
        # challenges (protocol/grant.py): a nonce from the OS's random source per status.
        self.gate = SteeringGate(GateParams(kind=m.VehicleKind.TRACKED, command_timeout_s=self.cfg.command_timeout_s),
                                 key, ctx.config.id, lambda: secrets.randbits(63))
        self.period_s = 1.0 / self.cfg.rate_hz
        self.meter = PeriodMeter()
        self.framer = SerialFramer()
        self.status_pub = ctx.bus.publisher(ctx.keys.key(Signal.STEER_STATUS))
        self.link = SerialLink(
            SerialSettings(self.cfg.port, self.cfg.baud, backoff_initial_s=self.cfg.reconnect_initial_s,
                           backoff_max_s=self.cfg.reconnect_max_s),
            self._on_data, self._on_state, clock=ctx.clock)
        self._seq = 0
        self._last_sent_seq: int | None = None
        self._sent_auto = False
        self._down_reason = "not connected yet"
        self._last_status_at = 0.0
        self._last_down_publish = -1.0
        self._skipped_ticks = 0

    async def run(self) -> None:
        keys = self.ctx.keys
        modes = self.ctx.bus.subscribe(keys.key(Signal.SUPERVISOR_MODE), maxsize=8, overflow=Overflow.DROP_OLDEST)
        commands = self.ctx.bus.subscribe(keys.key(Signal.STEER_COMMAND), maxsize=8, overflow=Overflow.DROP_OLDEST)
        log.info("bridge-serial: steering controller on %s at %d baud", self.cfg.port, self.cfg.baud)
        self._publish_down(self._down_reason, force=True)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.link.run())
            tg.create_task(self._consume(modes, "supervisor/mode", self._on_mode))
            tg.create_task(self._consume(commands, "steer/command", self._on_command))
            tg.create_task(self._transmit_loop())

    # -- inputs -------------------------------------------------------------------------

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

    def _revoke_at_once(self) -> None:
        """An input that ends auto (supervisor manual, steering manual) goes out now,
        not at the next tick."""
        if self._sent_auto and self.link.connected:
            decision = self.gate.decide(self.ctx.clock())
            if not decision.auto:
                self._transmit(decision)
                self.ctx.diag.count("early_manual_frames")

    def _on_mode(self, sample: Sample) -> None:
        self.gate.on_mode(m.decode(sample.payload, m.SupervisorMode, sample.key), sample.received)

    def _on_command(self, sample: Sample) -> None:
        self.gate.on_command(m.decode(sample.payload, m.SteerCommand, sample.key), sample.received)

    # -- the port ---------------------------------------------------------------------------

    def _on_state(self, up: bool, why: str) -> None:
        now = self.ctx.clock()
        if up:
            self.framer.reset()
            self.gate.link_restored(now)
            self._last_status_at = now  # the controller gets CONTROLLER_SILENCE_S to speak up
            self._last_sent_seq = None
            self.ctx.diag.status = "ok"
            self.ctx.diag.count("link_connects")
            self.meter.restart()
            return
        self.gate.link_lost()
        self._sent_auto = False
        self._down_reason = why
        self.ctx.diag.status = "link_down"
        self.ctx.diag.count("link_losses")
        self._publish_down(why, force=True)

    def _on_data(self, data: bytes, received: float) -> None:
        for frame in self.framer.feed(data):
            if isinstance(frame.message, ControllerStatus):
                self._on_status(frame.message, received)
            else:
                self.ctx.diag.count("frames_rx_unexpected")  # a host frame echoed back?
        stats = self.framer.stats
        for name in ("crc_errors", "bad_length", "unknown_type", "bad_payload", "truncated"):
            value = getattr(stats, name)
            if value:
                self.ctx.diag.decode_errors[f"rs232_{name}"] = value

    def _on_status(self, status: ControllerStatus, received: float) -> None:
        self._last_status_at = received
        alarm = ""
        if self._last_sent_seq is not None:
            lag = echo_lag(self._last_sent_seq, status.echo_seq)
            if lag > ECHO_LAG_ALARM_FRAMES:
                alarm = f"controller has not accepted the last {lag} host frames"
        self.status_pub.send(steer_status_from_controller(status, received, alarm, self.gate.challenge(received)))
        self.ctx.diag.tick("steer/status", received)

    def _publish_down(self, reason: str, force: bool = False) -> None:
        now = self.ctx.clock()
        if force or now - self._last_down_publish >= DOWN_STATUS_PERIOD_S * 0.9:
            self.status_pub.send(link_down_status(now, reason, self.gate.challenge(now)))
            self._last_down_publish = now

    # -- transmit ------------------------------------------------------------------------------

    async def _transmit_loop(self) -> None:
        try:
            await self._transmit_on_grid()
        except asyncio.CancelledError:
            # Shutting down: manual now rather than after the controller's 200 ms
            # timeout (best effort: the port may already be closed).
            if self.link.connected:
                self._transmit(Decision(auto=False))
            raise

    async def _transmit_on_grid(self) -> None:
        loop = asyncio.get_running_loop()
        schedule = Schedule(self.period_s, loop.time())
        next_housekeeping = loop.time() + HOUSEKEEPING_PERIOD_S
        while True:
            await sleep_until(loop, schedule.deadline)
            tick = loop.time()
            now = self.ctx.clock()
            if self.link.connected:
                self.meter.mark(tick)
                self._transmit(self.gate.decide(now))
                if now - self._last_status_at > CONTROLLER_SILENCE_S:
                    self._publish_down(f"no status from the steering controller for "
                                       f"{(now - self._last_status_at) * 1000.0:.0f} ms")
            else:
                self.meter.restart()
                self._publish_down(self._down_reason)
            schedule.advance(loop.time())
            self._skipped_ticks = schedule.skipped
            if tick >= next_housekeeping:
                next_housekeeping = tick + HOUSEKEEPING_PERIOD_S
                self._export_diagnostics()

    def _transmit(self, decision: Decision) -> None:
        frame = encode_frame(serial_message(decision), self._seq)
        try:
            self.link.write(frame)
        except DeviceError as err:
            # SerialLink's reader sees the same failure and reopens the port.
            self.ctx.diag.count("write_errors")
            log.debug("bridge-serial: %s", err)
            return
        self._last_sent_seq = self._seq
        self._seq = (self._seq + 1) % 256
        self._sent_auto = decision.auto
        self.ctx.diag.count("frames_tx_auto" if decision.auto else "frames_tx_manual")
        if not decision.auto and decision.reason is not None:
            self.ctx.diag.count(f"manual_{decision.reason.value}")

    def _export_diagnostics(self) -> None:
        counters = self.ctx.diag.counters
        stats = self.meter.stats()
        if stats.n:
            for name in ("p1", "p50", "p99", "min", "max"):
                counters[f"tx_period_{name}_us"] = round(getattr(stats, f"{name}_ms") * 1000.0)
        counters["tx_skipped_ticks"] = self._skipped_ticks
        counters.update(self.gate.counters())
