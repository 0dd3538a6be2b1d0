"""``rowpilot supervisor``: the safety rules as a service.

Every input goes to the pure state machine (services/supervisor/core.py) as it
arrives, and a 50 Hz timer calls ``tick`` so that silence is detected with no
message arriving. For each result the events are appended to the event log
(fsync) *before* anything is announced; then the mode is published (at once on
a change, else on the timer, carrying the auto grant and its expiry), changed
alarms on supervisor/alarm and the events on supervisor/events, and an engage
query is answered. On start the log's tail says how the last run ended; the
supervisor always starts in manual.

A write that fails is an input of the core (it trips to manual, raises
EVENT_LOG_FAILED and refuses engage); an engagement whose events could not be
written is answered as refused. While the log cannot be written the shell tries
again every PROBE_PERIOD_S (an EVENT_LOG_RESUMED line), so the condition clears
by itself once the disk has room again. A path that can never hold the log is
refused before the service starts (exit 2).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from dataclasses import replace
from pathlib import Path

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.services.runtime.bus import INPUT_INBOX, Overflow, Request, on_the_wire
from rowpilot.services.runtime.errors import ConfigError, ServiceError
from rowpilot.protocol.grant import GrantSigner
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.schedule import ticks
from rowpilot.services.runtime.service import ServiceContext, run_service
from rowpilot.services.runtime.config import VehicleConfig, replace_section
from rowpilot.services.supervisor.core import EventKind, Outputs, Supervisor, SupervisorParams, check_event_log
from rowpilot.services.supervisor.nudge import NudgeGate, NudgeLimits
from rowpilot.services.supervisor.eventlog import EventLog, EventLogError, check_path, read_tail

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--event-log", type=Path, default=None, help="event log file (overrides the config)")
    parser.add_argument("--vehicle-kind", choices=[k.value for k in VehicleKind],
                        help="without --config: the kind of vehicle supervised (default tracked)")


def run(args: argparse.Namespace) -> int:
    kind = VehicleKind(args.vehicle_kind) if args.vehicle_kind else VehicleKind.TRACKED

    async def entry(ctx: ServiceContext) -> None:
        await main(ctx, args.event_log)

    return run_service("supervisor", args, entry, default_kind=kind,
                       adjust=lambda cfg: event_log_config(cfg, args.event_log))


def event_log_config(cfg: VehicleConfig, override: Path | None = None) -> VehicleConfig:
    """``cfg`` with ``--event-log`` applied and its event log path checked before
    anything starts: a path that can never hold the log (a device, a FIFO, a
    directory, a parent that is a file, /proc, /sys, a read-only file system) is
    a ConfigError naming it (exit 2, one line)."""
    if override is not None:
        cfg = replace_section(cfg, source="--event-log",
                              supervisor=replace_section(cfg.supervisor, source="--event-log",
                                                         event_log=str(override)))
    try:
        check_path(cfg.supervisor.event_log)
    except EventLogError as err:
        key = "--event-log" if override is not None else "supervisor.event_log"
        raise ConfigError(f"{key}: {err}") from err  # run_service prefixes the service's name
    return cfg


class _Shell:
    def __init__(self, ctx: ServiceContext, core: Supervisor, event_log: EventLog) -> None:
        self.ctx = ctx
        self.core = core
        self.log = event_log
        keys = ctx.keys
        self.mode_pub = ctx.bus.publisher(keys.key(Signal.SUPERVISOR_MODE))
        # Alarms and events are few and must not be lost to a congested link (block, not drop).
        self.alarm_pub = ctx.bus.publisher(keys.key(Signal.SUPERVISOR_ALARM), block=True)
        self.event_pub = ctx.bus.publisher(keys.key(Signal.SUPERVISOR_EVENTS), block=True)
        # While the log cannot be written: since when, and how many events missed it.
        self._failed_since: float | None = None
        self._unlogged = 0

    def _append(self, out: Outputs) -> str | None:
        """One write + fsync per decision; the error text when it failed."""
        try:
            self.log.append_many([on_the_wire(e) for e in out.events])  # stamps on the wall clock
        except ServiceError as err:
            return str(err)
        return None

    def handle(self, out: Outputs) -> Outputs:
        """Log first (fsync), then announce; returns what was announced (its
        ``reply`` answers a request). Whether the log can be written is an input
        of the core: a failed write tells it at once (it trips, raises
        EVENT_LOG_FAILED and refuses engage); only :meth:`probe` tells it the log
        is writable again (a decision with no events writes nothing: no proof)."""
        error = self._append(out)
        if error is not None:
            out = self._log_failed(out, error)
        if out.mode_changed:
            self.publish_mode(out.mode)
            if out.mode.mode is Mode.MANUAL:
                log.warning("supervisor: manual (%s)", out.mode.reason)
            else:
                log.info("supervisor: auto (%s)", out.mode.reason)
        for alarm in out.alarms:
            self.alarm_pub.send(alarm)
        for event in out.events:
            self.event_pub.send(event)
        return out

    def _log_failed(self, out: Outputs, error: str) -> Outputs:
        """``out`` could not be logged: the core hears it (a new error text only),
        and an engagement that could not be recorded did not happen."""
        now = self.ctx.clock()
        self._unlogged += len(out.events)
        if self._failed_since is None:
            self._failed_since = now
            log.error("supervisor: event log failed (%s): manual, engage refused until it can be written", error)
        if error != self.core.observations.event_log_error:
            more = self.core.on_event_log(error, now)
            if self._append(more) is not None:  # the trip itself: recorded if it fits
                self._unlogged += len(more.events)
            out = Outputs(mode=more.mode, mode_changed=out.mode_changed or more.mode_changed,
                          alarms=out.alarms + more.alarms, events=out.events + more.events, reply=out.reply)
        reply = out.reply
        failure = check_event_log(self.core.observations)
        if reply is not None and reply.accepted and reply.mode is Mode.AUTO and failure is not None:
            # The core's own refusal text for an unwritable log.
            out = replace(out, reply=m.EngageReply(accepted=False, mode=self.core.mode,
                                                   reason=f"refused: {failure.text()}"))
        return out

    def probe(self) -> None:
        """While the log cannot be written (every PROBE_PERIOD_S): reopen it if
        need be and write the record of the gap (EVENT_LOG_RESUMED); once that is
        on disk the core hears the log is writable again (the alarm clears, an
        engage can be accepted). A failed try leaves nothing on disk."""
        error = self.core.observations.event_log_error
        if error is None:
            return
        now = self.ctx.clock()
        since = self._failed_since if self._failed_since is not None else now
        record = m.SupervisorEvent(stamp=now, kind=EventKind.EVENT_LOG_RESUMED.value, detail={
            "error": error, "failed_for_s": round(now - since, 3), "unlogged_events": self._unlogged})
        try:
            self.log.reopen_if_lost()
        except ServiceError as err:
            log.debug("supervisor: event log still cannot be opened: %s", err)
            return
        free = self.log.free_bytes()
        if free is not None and free < PROBE_HEADROOM_BYTES:
            return  # a nearly full disk would fail again at the next decision
        if self._append(Outputs(mode=self.core.mode_message(), events=(record,))) is not None:
            return
        log.warning("supervisor: event log writable again after %.1f s (%d event(s) not logged)",
                    now - since, self._unlogged)
        self._failed_since = None
        self._unlogged = 0
        self.event_pub.send(record)
        self.handle(self.core.on_event_log(None, now))

    def publish_mode(self, msg: m.SupervisorMode) -> None:
        self.mode_pub.send(msg)
        self.ctx.diag.tick("supervisor/mode", msg.stamp)



async def main(ctx: ServiceContext, event_log_path: Path | None = None) -> None:
    try:
        params = SupervisorParams.from_config(ctx.config)
        signer = GrantSigner(load_or_create_grant_key(ctx.config.security.grant_key_file), ctx.config.id)
    except ConfigError as err:
        raise ConfigError(f"supervisor: {err}") from err
    path = event_log_path or Path(ctx.config.supervisor.event_log)
    try:
        tail = read_tail(path)
        event_log = EventLog(path, ctx.config.supervisor.event_log_max_bytes)
    except EventLogError as err:  # a start-up that cannot use the path (run() checks it first)
        raise ConfigError(f"supervisor: {err}") from err
    if tail.torn_last_line:
        log.warning("supervisor: the event log %s ended in a torn line (the last run was killed mid-write)", path)
    now = ctx.clock()
    core = Supervisor(params, now, signer)
    with event_log:
        shell = _Shell(ctx, core, event_log)
        shell.handle(core.start(now, tail.last_run, tail.last_mode, tail.torn_last_line))
        log.info("supervisor: started in manual; last run: %s; required services: %s", tail.last_run.value,
                 ", ".join(params.required_services))
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(_inputs(ctx, shell))
                tg.create_task(_liveliness(ctx, shell))
                tg.create_task(_requests(ctx, shell))
                tg.create_task(_nudges(ctx, shell))
                tg.create_task(_timer(ctx, shell))
                tg.create_task(_probe_event_log(shell))
        finally:
            shell.handle(core.shutdown(ctx.clock()))


async def _inputs(ctx: ServiceContext, shell: _Shell) -> None:
    keys = ctx.keys
    core = shell.core
    streams = [
        (Signal.GNSS_FIX, m.GnssFix, core.on_fix),
        (Signal.GNSS_HEADING, m.GnssHeading, core.on_heading),
        (Signal.COMPASS_ATTITUDE, m.CompassAttitude, core.on_attitude),
        (Signal.GNSS_CORRECTIONS, m.GnssCorrections, core.on_corrections),
        (Signal.NAV_STATE, m.NavState, core.on_nav_state),
        (Signal.STEER_STATUS, m.SteerStatus, core.on_steer_status),
    ]

    async def consume(signal_: Signal, msg_type: type, handler) -> None:
        inbox = ctx.bus.subscribe(keys.key(signal_), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
        stream = signal_.path
        async for sample in inbox:
            msg = ctx.decode(sample, msg_type, stream)
            if msg is not None:
                # Freshness is judged by receipt time in this process.
                shell.handle(handler(msg, sample.received))
            ctx.diag.set_drops(stream, inbox.dropped)

    async def requests_seen() -> None:
        inbox = ctx.bus.subscribe(keys.key(Signal.NAV_STEER_REQUEST), maxsize=INPUT_INBOX, overflow=Overflow.DROP_OLDEST)
        async for sample in inbox:
            if ctx.decode(sample, m.SteerRequest, "nav/steer_request") is not None:
                shell.handle(core.on_steer_request(sample.received))

    async with asyncio.TaskGroup() as tg:
        for signal_, msg_type, handler in streams:
            tg.create_task(consume(signal_, msg_type, handler))
        tg.create_task(requests_seen())


async def _liveliness(ctx: ServiceContext, shell: _Shell) -> None:
    inbox = ctx.bus.subscribe_liveliness(ctx.keys.health_all())
    async for change in inbox:
        service = change.key.rsplit("/", 1)[-1]
        shell.handle(shell.core.on_liveliness(service, change.alive, change.received))


async def _requests(ctx: ServiceContext, shell: _Shell) -> None:
    inbox = ctx.bus.queryable(ctx.keys.key(Signal.SUPERVISOR_ENGAGE), maxsize=16)
    async for req in inbox:
        _answer(ctx, shell, req)


async def _nudges(ctx: ServiceContext, shell: _Shell) -> None:
    """supervisor/nudge: the operator's line shifts, checked (services/supervisor/nudge.py) and
    passed to the navigator on supervisor/line_shift."""
    gate = NudgeGate(NudgeLimits.from_config(ctx.config))
    out = ctx.bus.publisher(ctx.keys.key(Signal.SUPERVISOR_LINE_SHIFT), block=True)  # none may be lost
    inbox = ctx.bus.queryable(ctx.keys.key(Signal.SUPERVISOR_NUDGE), maxsize=16)
    async for req in inbox:
        try:
            ask = m.decode(req.payload, m.NudgeRequest, req.key)
        except MessageDecodeError as err:
            ctx.diag.decode_error("supervisor/nudge", err, ctx.clock(), log)
            req.reply(m.encode(m.NudgeReply(accepted=False, reason=f"bad request: {err.reason} ({err.field})",
                                            total_m=gate.total_m)))
            continue
        reply, nudge = gate.request(ask, shell.core.mode, ctx.clock())
        log.info("supervisor: nudge %s %+.3f m from %s: %s (%s)", ask.action.value, ask.offset_m,
                 ask.requester or "?", "accepted" if reply.accepted else "refused", reply.reason)
        if nudge is not None:
            out.send(nudge)
        req.reply(m.encode(reply))


def _answer(ctx: ServiceContext, shell: _Shell, req: Request) -> None:
    try:
        ask = m.decode(req.payload, m.EngageRequest, req.key)
    except MessageDecodeError as err:
        ctx.diag.decode_error("supervisor/engage", err, ctx.clock(), log)
        req.reply(m.encode(m.EngageReply(accepted=False, reason=f"bad request: {err.reason} ({err.field})",
                                         mode=shell.core.mode)))
        return
    out = shell.handle(shell.core.request(ask.mode, ctx.clock(), ask.requester))
    reply = out.reply or m.EngageReply(accepted=False, reason="no answer", mode=shell.core.mode)
    log.info("supervisor: %s request from %s: %s (%s)", ask.mode.value, ask.requester or "?",
             "accepted" if reply.accepted else "refused", reply.reason)
    req.reply(m.encode(reply))


PROBE_PERIOD_S = 1.0  # while the event log cannot be written: how often a write is tried again
# ... and the room it must have on disk first: a few dozen decisions' events
# (150-600 bytes each), so that recovery does not flap while the disk is all but full.
PROBE_HEADROOM_BYTES = 16 * 1024


async def _probe_event_log(shell: _Shell) -> None:
    while True:
        await asyncio.sleep(PROBE_PERIOD_S)
        shell.probe()


TICK_HZ = 200.0  # deadline checks: a silence is seen within 5 ms of its deadline


async def _timer(ctx: ServiceContext, shell: _Shell) -> None:
    """Check every deadline at TICK_HZ; publish the mode (the grant refresh) at mode_rate_hz."""
    publish_every = max(1, round(TICK_HZ / ctx.config.supervisor.mode_rate_hz))
    n = 0
    async for _ in ticks(1.0 / TICK_HZ, lambda skipped: ctx.diag.count("timer_ticks_skipped", skipped)):
        out = shell.core.tick(ctx.clock())
        shell.handle(out)
        n += 1
        if not out.mode_changed and n % publish_every == 0:
            shell.publish_mode(out.mode)
