"""``rowpilot web``: the cab display, served to any browser (docs/web.md).

One Zenoh session (a read-only client like the monitor: no health token, no
diag) feeds the monitor's model (:class:`Feed` into a :class:`Fleet`,
services/monitor/). An aiohttp server serves the page and its assets from this
package (no CDN, no build step) and pushes the newest state over a WebSocket:

- **about** ``[web] push_hz`` (10 Hz): a push follows each new ``nav/state`` (or
  alarm or event) at once, at least 0.9 period after the previous one
  (:meth:`Hub.pump`), and at least every :data:`IDLE_PUSH_S` otherwise, so ages
  and the UNREACHABLE banner move while nothing arrives;
- **newest, never a backlog**: each page has one slot holding the newest
  message, and its own sender task; a page that reads slowly skips states
  (counted) and never delays the others or the server;
- every vehicle's state is encoded once per push, whatever the number of pages.

Control (engage, disengage, acknowledge) needs a login with the ``[web]``
password or token; each action is one ``supervisor/engage`` query, which the
supervisor grants or refuses by its own rules, and the page shows its reply.
Viewing is open unless ``[web] view_login``. The server binds 127.0.0.1 unless
``--http`` says otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import hmac
import ipaddress
import json
import logging
import math
import secrets
import signal
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Final
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.monitor.main import Feed, request_mode
from rowpilot.services.monitor.state import EngageOutcome, Fleet, MonitorParams, VehicleSnapshot
from rowpilot.services.runtime.bus import Inbox, Overflow, ZenohBus
from rowpilot.services.runtime.config import VehicleConfig, WebConfig, ZenohSettings
from rowpilot.services.runtime.errors import ConfigError, ServiceError, TransportError
from rowpilot.services.runtime.service import EXIT_CONFIG, resolve_config, setup_logging
from rowpilot.services.web import model

log = logging.getLogger(__name__)

STATIC_DIR: Final = Path(__file__).resolve().parent / "static"
COOKIE: Final = "rowpilot_session"
IDLE_PUSH_S: Final = 0.25  # push this often at least, new data or not
PUSH_SPACING: Final = 0.9  # pushes at least this many periods of push_hz apart (Hub.pump says why)
SEND_TIMEOUT_S: Final = 10.0  # a page that takes longer to accept one message is dropped
LOGIN_BACKOFF_S: Final = 1.0  # after a failed login, the next one waits this long (any client)
# The track as the page draws it: a point every 0.5 m, the last 10 km.
MONITOR_PARAMS: Final = MonitorParams(track_len=20000, track_step_m=0.5)
CSP: Final = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
              "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'")


def parse_http(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) -> (host, port); ValueError says why."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


# -- logins ---------------------------------------------------------------------------


@dataclass
class _Session:
    expires: float  # monotonic
    who: str


class Logins:
    """Sessions created by a correct password or token (constant-time compares;
    one failure delays every login for :data:`LOGIN_BACKOFF_S`)."""

    def __init__(self, cfg: WebConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self._secrets = [(name, value.encode()) for name, value in (("password", cfg.password), ("token", cfg.token))
                         if value]
        self._ttl_s = cfg.session_ttl_s
        self._clock = clock
        self._sessions: dict[str, _Session] = {}
        self._next_try = -math.inf
        self.failures = 0

    @property
    def configured(self) -> bool:
        return bool(self._secrets)

    def check_secret(self, secret: str) -> str | None:
        """Which secret ``secret`` is ("password", "token"), or None."""
        given = secret.encode()
        found = None
        for name, value in self._secrets:
            if hmac.compare_digest(given, value):
                found = found or name
        return found

    def login(self, secret: str) -> tuple[str | None, float]:
        """(session id, 0) on success; (None, retry-after seconds) otherwise."""
        now = self._clock()
        if now < self._next_try:
            return None, self._next_try - now
        which = self.check_secret(secret)
        if which is None:
            self.failures += 1
            self._next_try = now + LOGIN_BACKOFF_S
            return None, 0.0
        self._expire(now)
        sid = secrets.token_urlsafe(32)
        self._sessions[sid] = _Session(now + self._ttl_s, which)
        return sid, 0.0

    def logout(self, sid: str | None) -> None:
        if sid:
            self._sessions.pop(sid, None)

    def who(self, sid: str | None) -> str | None:
        """The login behind session ``sid`` if it is valid."""
        if not sid:
            return None
        sess = self._sessions.get(sid)
        if sess is None or self._clock() >= sess.expires:
            self._sessions.pop(sid, None)
            return None
        return sess.who

    def _expire(self, now: float) -> None:
        for sid in [s for s, v in self._sessions.items() if now >= v.expires]:
            del self._sessions[sid]


# -- pages ----------------------------------------------------------------------------


class Page:
    """One open WebSocket: its choice of vehicle, its login and the newest message
    waiting for it (one slot: a page that reads slowly skips, never queues)."""

    def __init__(self, ws: Any, sid: str | None, vehicle: str | None, transport: Any = None) -> None:
        self.ws = ws
        self.transport = transport  # the page's connection (peer address; tests shrink its buffers)
        self.sid = sid
        self.vehicle = vehicle  # chosen in the picker; None: the server's default
        self.shown: str | None = None  # the vehicle whose plan/track/history it has
        self.plan_version = -1
        self._slot: str | None = None
        self._extra: list[str] = []
        self._wake = asyncio.Event()
        self.sent = 0
        self.skipped = 0

    def offer(self, message: str, extra: list[str] | None = None) -> None:
        """The newest state (replacing one not sent yet) and, before it, once-only
        messages (plan, track, history)."""
        if self._slot is not None:
            self.skipped += 1
        self._slot = message
        if extra:
            self._extra.extend(extra)
        self._wake.set()

    def take(self) -> list[str]:
        out = self._extra + ([self._slot] if self._slot is not None else [])
        self._extra, self._slot = [], None
        self._wake.clear()
        return out

    async def send_loop(self) -> None:
        """Send what is offered, newest first-come; returns when the page is too slow
        (one message not accepted within SEND_TIMEOUT_S) or closed."""
        while True:
            await self._wake.wait()
            for message in self.take():
                await asyncio.wait_for(self.ws.send_str(message), SEND_TIMEOUT_S)
                self.sent += 1


@dataclass
class _VehicleExtras:
    """What the server keeps per vehicle beside the monitor's model."""

    history: model.SteerHistory = field(default_factory=model.SteerHistory)
    plan_obj: Any = None
    plan_json: str = "null"
    plan_version: int = 0
    pending: str | None = None
    denied: bool = False
    last: EngageOutcome | None = None


class Hub:
    """The fleet model, the pages, and the push loop (no HTTP here)."""

    def __init__(self, web_cfg: WebConfig, vehicle: str | None, outline: Callable[[str | None], model.Outline],
                 *, params: MonitorParams = MONITOR_PARAMS, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = web_cfg
        self.vehicle = vehicle
        self.outline = outline
        self.clock = clock
        self.fleet = Fleet(params, clock(), vehicle)
        self.feed: Feed | None = None
        self.trigger: Inbox[Any] | None = None
        self.bus: ZenohBus | None = None
        self.endpoint = ""
        self.pages: set[Page] = set()
        self.logins = Logins(web_cfg, clock)
        self.extras: dict[str, _VehicleExtras] = {}
        self.pushes = 0
        self.read_only = False
        self.fatal = ""  # why the server stopped by itself (a Zenoh config that cannot work)
        self._tasks: list[asyncio.Task[None]] = []

    # -- Zenoh --

    def attach(self, bus: ZenohBus) -> None:
        """The session is open: subscribe (the monitor's feed, plus a trigger on the
        streams a push should follow at once)."""
        self.bus = bus
        self.feed = Feed(bus, self.vehicle)
        self.trigger = Inbox(64, Overflow.DROP_OLDEST, "web-trigger")
        for sig in (Signal.NAV_STATE, Signal.SUPERVISOR_ALARM, Signal.SUPERVISOR_EVENTS):
            expr = KeySpace(self.vehicle).key(sig) if self.vehicle else f"rowpilot/*/{sig.path}"
            inbox = bus.subscribe(expr, maxsize=4, overflow=Overflow.DROP_OLDEST)
            self._tasks.append(asyncio.get_running_loop().create_task(self._forward(inbox)))

    async def _forward(self, inbox: Inbox[Any]) -> None:
        with contextlib.suppress(EOFError):
            while True:
                item = await inbox.get()
                if self.trigger is not None:
                    self.trigger.push(item)

    def _extras(self, vehicle: str) -> _VehicleExtras:
        ex = self.extras.get(vehicle)
        if ex is None:
            ex = self.extras[vehicle] = _VehicleExtras()
        return ex

    def page_vehicle(self, page: Page) -> VehicleSnapshot | None:
        seen = self.fleet.seen()
        if page.vehicle is not None:
            snap = self.fleet.vehicles.get(page.vehicle)
            if snap is not None and snap.first_seen is not None:
                return snap
        if self.vehicle is not None:
            return self.fleet.vehicles.get(self.vehicle)
        return seen[0] if seen else None

    # -- the push --

    async def pump(self, stop: asyncio.Event) -> None:
        """Push after every trigger (or IDLE_PUSH_S of none), at least
        PUSH_SPACING / ``push_hz`` after the previous push.

        The spacing is 10 % short of the period on purpose: a nav/state at
        10 Hz is then pushed the moment it arrives, and after an extra push (an
        alarm) the pushes fall back onto the stream within a few periods. A
        limit at exactly the stream's rate (a 100 ms spacing, or 10 pushes in any
        1 s window) cannot recover from any extra push or a receiver whose clock
        runs a little fast: it phase-locks behind the stream and holds every
        state for up to a period. A source faster than ``push_hz`` is pushed at
        most ``push_hz / PUSH_SPACING`` times a second (11 at 10 Hz)."""
        spacing = PUSH_SPACING / self.cfg.push_hz
        last = -math.inf
        while not stop.is_set():
            trigger = self.trigger
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(IDLE_PUSH_S):
                    if trigger is not None:
                        await trigger.get()
                    else:
                        await stop.wait()
            wait = last + spacing - self.clock()
            if wait > 0.0:
                await asyncio.sleep(wait)
            if trigger is not None:
                while trigger.get_nowait() is not None:
                    pass
            last = self.clock()
            self.push(last)

    def push(self, now: float) -> None:
        """Drain the feed, encode each vehicle once, offer every page its vehicle's."""
        if self.feed is not None:
            self.feed.drain(self.fleet, now)
        else:
            self.fleet.advance(now)
        self.pushes += 1
        fleet = json.dumps(model.fleet_json(self.fleet, now))
        states: dict[str, tuple[dict[str, Any], str]] = {}
        server = {"connected": self.bus is not None, "endpoint": self.endpoint, "pages": len(self.pages),
                  "read_only": self.read_only, "pushed": round(time.time(), 4)}
        for page in list(self.pages):
            snap = self.page_vehicle(page)
            extra: list[str] = []
            state_doc: dict[str, Any] | None = None
            state_text = "null"
            ex = None
            if snap is not None:
                if snap.vehicle not in states:
                    doc = model.vehicle_state(snap, now, self.outline(self._kind(snap)))
                    ex = self._extras(snap.vehicle)
                    steer = doc["steer"]
                    ex.history.add(now, steer["what"], steer["commanded_deg"], steer["measured_deg"])
                    self._update_plan(snap, ex)
                    states[snap.vehicle] = (doc, json.dumps(doc))
                state_doc, state_text = states[snap.vehicle]
                ex = self._extras(snap.vehicle)
                if page.shown != snap.vehicle:
                    page.shown = snap.vehicle
                    page.plan_version = -1
                    extra.append(json.dumps({"type": "track", "vehicle": snap.vehicle,
                                             "points": model.track_json(snap)}))
                    extra.append(json.dumps({"type": "history", "vehicle": snap.vehicle,
                                             **ex.history.as_json()}))
                if page.plan_version != ex.plan_version:
                    page.plan_version = ex.plan_version
                    extra.append(f'{{"type":"plan","vehicle":{json.dumps(snap.vehicle)},"plan":{ex.plan_json}}}')
            access = model.Access(
                login_configured=self.logins.configured and not self.read_only,
                logged_in=self.logins.who(page.sid) is not None,
                denied=ex.denied if ex else False, pending=ex.pending if ex else None,
                last=ex.last if ex else None, nudge_step_m=self.cfg.nudge_step_m)
            controls = json.dumps(model.controls(state_doc, access))
            page_info = json.dumps({"sent": page.sent, "skipped": page.skipped})
            page.offer(f'{{"type":"state","server":{json.dumps(server)},"page":{page_info},"fleet":{fleet},'
                       f'"controls":{controls},"state":{state_text}}}', extra)
        # Vehicles nobody looks at keep their steering history too.
        for snap in self.fleet.seen():
            if snap.vehicle not in states:
                what, commanded, measured = model.steering_pair(snap)
                self._extras(snap.vehicle).history.add(now, what, commanded, measured)
                self._update_plan(snap, self._extras(snap.vehicle))

    def _kind(self, snap: VehicleSnapshot) -> str | None:
        cmd = snap.steer_command
        return cmd.kind.value if cmd is not None else None

    @staticmethod
    def _update_plan(snap: VehicleSnapshot, ex: _VehicleExtras) -> None:
        plan = snap.plan
        if plan is ex.plan_obj:
            return
        ex.plan_obj = plan
        text = json.dumps(model.plan_json(plan))
        if text != ex.plan_json:
            ex.plan_json = text
            ex.plan_version += 1

    # -- control --

    async def _nudge(self, vehicle: str, offset_m: float, who: str, timeout_s: float,
                     alive: bool) -> model.NudgeOutcome:
        ask = (m.NudgeRequest(action=m.NudgeAction.RETURN, requester=who) if offset_m == 0.0 else
               m.NudgeRequest(action=m.NudgeAction.SHIFT, offset_m=offset_m, requester=who))
        assert self.bus is not None
        try:
            replies = await self.bus.query(KeySpace(vehicle).key(Signal.SUPERVISOR_NUDGE), m.encode(ask), timeout_s)
        except (ServiceError, TimeoutError) as err:
            log.warning("web: nudge query for %s failed: %s", vehicle, err)
            replies = []
        return model.nudge_outcome(offset_m, replies, alive)

    async def act(self, vehicle: str, action: str, who: str, timeout_s: float) -> EngageOutcome | model.NudgeOutcome:
        """One supervisor/engage query (engage, disengage, ack) or supervisor/nudge
        query (nudge-left, nudge-right, nudge-return) for ``action`` on ``vehicle``."""
        ex = self._extras(vehicle)
        snap = self.fleet.vehicles.get(vehicle)
        alive = snap.services_alive().get(model.SUPERVISOR, False) if snap is not None else False
        assert self.bus is not None
        ex.pending = action
        try:
            if action in model.NUDGES:
                outcome: EngageOutcome | model.NudgeOutcome = await self._nudge(
                    vehicle, model.NUDGES[action] * self.cfg.nudge_step_m, who, timeout_s, alive)
            else:
                outcome = await request_mode(self.bus, vehicle, model.ACTIONS[action], timeout_s, alive, who)
        finally:
            ex.pending = None
        ex.last = outcome
        ex.denied = outcome.probably_denied
        return outcome


# -- HTTP -----------------------------------------------------------------------------


def _same_origin(request: web.Request) -> bool:
    """A browser's cross-site request carries an Origin that is not this server:
    refused (the session cookie is SameSite=Strict as well)."""
    origin = request.headers.get("Origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc == request.host


def host_allowed(host: str) -> bool:
    """The Host a browser asked for: an IP address, ``localhost`` or this machine's
    name. A page of another site that got its name pointed at this server (DNS
    rebinding) asks for that name instead, and is refused."""
    name = urlsplit(f"//{host}").hostname or ""
    if name in ("localhost", socket.gethostname().lower(), socket.getfqdn().lower()):
        return True
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


@web.middleware
async def _headers(request: web.Request, handler):
    if not host_allowed(request.host):
        return web.Response(status=421, text="rowpilot web: use this server's address or localhost\n")
    resp = await handler(request)
    resp.headers.setdefault("Content-Security-Policy", CSP)
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("X-Frame-Options", "DENY")
    resp.headers.setdefault("Referrer-Policy", "no-referrer")
    resp.headers.setdefault("Cache-Control", "no-store")
    return resp


class WebServer:
    """The aiohttp application around a :class:`Hub`."""

    def __init__(self, hub: Hub, *, engage_timeout_s: float) -> None:
        self.hub = hub
        self.engage_timeout_s = engage_timeout_s
        self.app = web.Application(middlewares=[_headers], client_max_size=64 * 1024)
        self.app.add_routes([
            web.get("/", self.index),
            web.get("/api/info", self.info),
            web.post("/api/login", self.login),
            web.post("/api/logout", self.logout),
            web.post("/api/action", self.action),
            web.get("/ws", self.websocket),
            web.static("/static", STATIC_DIR, follow_symlinks=False),
        ])
        self.runner: web.AppRunner | None = None
        self.url = ""

    async def start(self, host: str, port: int) -> str:
        self.runner = web.AppRunner(self.app, access_log=None, handle_signals=False)
        await self.runner.setup()
        site = web.TCPSite(self.runner, host, port, reuse_address=True)
        await site.start()
        sockets = site._server.sockets if site._server is not None else []  # noqa: SLF001 - the bound port (0)
        bound = sockets[0].getsockname()[1] if sockets else port
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{bound}/"
        return self.url

    async def close(self) -> None:
        for page in list(self.hub.pages):
            with contextlib.suppress(Exception):
                await page.ws.close()
        if self.runner is not None:
            await self.runner.cleanup()

    def _who(self, request: web.Request) -> str | None:
        who = self.hub.logins.who(request.cookies.get(COOKIE))
        if who is None:
            auth = request.headers.get("Authorization", "")
            if auth.startswith("Bearer "):
                who = self.hub.logins.check_secret(auth[7:].strip())
        return who

    async def index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def info(self, request: web.Request) -> web.Response:
        hub = self.hub
        return web.json_response({"vehicle": hub.vehicle, "login_configured": hub.logins.configured,
                                  "view_login": hub.cfg.view_login, "logged_in": self._who(request) is not None,
                                  "read_only": hub.read_only, "push_hz": hub.cfg.push_hz})

    async def login(self, request: web.Request) -> web.Response:
        if not _same_origin(request):
            return web.json_response({"ok": False, "error": "cross-origin request refused"}, status=403)
        try:
            body = await request.json()
            secret = body["secret"]
            if not isinstance(secret, str):
                raise TypeError
        except (ValueError, KeyError, TypeError):
            return web.json_response({"ok": False, "error": "expected {\"secret\": \"...\"}"}, status=400)
        if not self.hub.logins.configured:
            return web.json_response({"ok": False, "error": "no login is set for this vehicle"}, status=403)
        sid, retry = self.hub.logins.login(secret)
        if sid is None:
            if retry > 0.0:
                return web.json_response({"ok": False, "error": f"too many attempts: retry in {retry:.1f} s"},
                                         status=429, headers={"Retry-After": str(math.ceil(retry))})
            log.warning("web: failed login from %s", request.remote)
            return web.json_response({"ok": False, "error": "wrong password or token"}, status=401)
        resp = web.json_response({"ok": True})
        resp.set_cookie(COOKIE, sid, httponly=True, samesite="Strict", path="/",
                        max_age=int(self.hub.cfg.session_ttl_s))
        log.info("web: login (%s) from %s", self.hub.logins.who(sid), request.remote)
        return resp

    async def logout(self, request: web.Request) -> web.Response:
        if not _same_origin(request):
            return web.json_response({"ok": False, "error": "cross-origin request refused"}, status=403)
        self.hub.logins.logout(request.cookies.get(COOKIE))
        resp = web.json_response({"ok": True})
        resp.del_cookie(COOKIE, path="/")
        return resp

    async def action(self, request: web.Request) -> web.Response:
        hub = self.hub
        if not _same_origin(request):
            return web.json_response({"ok": False, "error": "cross-origin request refused"}, status=403)
        try:
            body = await request.json()
            action, vehicle = body["action"], body["vehicle"]
        except (ValueError, KeyError, TypeError):
            return web.json_response({"ok": False, "error": "expected {\"action\", \"vehicle\"}"}, status=400)
        if action not in model.ACTIONS and action not in model.NUDGES:
            return web.json_response({"ok": False, "error": f"unknown action {action!r}"}, status=400)
        if hub.read_only:
            return web.json_response({"ok": False, "error": "this server is read-only"}, status=403)
        who = self._who(request)
        if who is None:
            return web.json_response({"ok": False, "error": "log in to engage"}, status=401)
        if not isinstance(vehicle, str) or vehicle not in hub.fleet.vehicles or hub.bus is None:
            return web.json_response({"ok": False, "error": f"vehicle {vehicle!r} not seen"}, status=404)
        if hub._extras(vehicle).pending is not None:  # noqa: SLF001
            return web.json_response({"ok": False, "error": "a request is pending"}, status=409)
        requester = f"web:{who}@{request.remote or 'unknown'}"
        outcome = await hub.act(vehicle, action, requester, self.engage_timeout_s)
        log.info("web: %s %s by %s: %s", action, vehicle, requester, outcome.text())
        mode = getattr(outcome, "mode", None)
        return web.json_response({"ok": True, "accepted": outcome.accepted, "replied": outcome.replied,
                                  "reason": outcome.reason, "text": outcome.text(),
                                  "mode": mode.value if mode is not None else None,
                                  "total_m": getattr(outcome, "total_m", None)})

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        hub = self.hub
        if not _same_origin(request):
            return web.json_response({"ok": False, "error": "cross-origin WebSocket refused"}, status=403)
        sid = request.cookies.get(COOKIE)
        if hub.cfg.view_login and hub.logins.who(sid) is None:
            return web.json_response({"ok": False, "error": "log in to view"}, status=401)
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        page = Page(ws, sid, request.query.get("vehicle") or None, request.transport)
        hub.pages.add(page)
        sender = asyncio.get_running_loop().create_task(page.send_loop())
        sender.add_done_callback(lambda t: t.cancelled() or t.exception() is None or
                                 asyncio.ensure_future(ws.close()))
        try:
            async for msg in ws:
                if msg.type is not WSMsgType.TEXT:
                    continue
                try:
                    doc = json.loads(msg.data)
                except ValueError:
                    continue
                if isinstance(doc, dict) and doc.get("type") == "select":
                    chosen = doc.get("vehicle")
                    page.vehicle = chosen if isinstance(chosen, str) and chosen else None
        finally:
            hub.pages.discard(page)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        return ws


# -- the command ------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("web")
    g.add_argument("--http", metavar="HOST:PORT", default=None,
                   help="where the page is served (default: the config's [web] http, 127.0.0.1:8080); "
                        "0.0.0.0:8080 for the local network")
    g.add_argument("--read-only", action="store_true", help="no engage/disengage/acknowledge, whatever the login")


def _outline_factory(cfg: VehicleConfig) -> Callable[[str | None], model.Outline]:
    cache: dict[str | None, model.Outline] = {}

    def outline(kind: str | None) -> model.Outline:
        if kind not in cache:
            vk = m.VehicleKind(kind) if kind in (k.value for k in m.VehicleKind) else cfg.kind
            cache[kind] = model.outline_for(vk, wheelbase_m=cfg.wheeled.wheelbase_m,
                                            kingpin_track_m=cfg.wheeled.kingpin_track_m,
                                            tracked_length_m=cfg.tracked.length_m,
                                            tracked_width_m=cfg.tracked.width_m,
                                            implement_width_m=cfg.web.implement_width_m)
        return cache[kind]

    return outline


async def _connect(hub: Hub, settings: ZenohSettings, stop: asyncio.Event) -> None:
    """Open the Zenoh session off the loop (opening blocks while no router answers),
    retrying with backoff, then attach it."""
    from rowpilot.services.runtime.zenoh_session import open_session

    delay, warned = 0.2, False
    while not stop.is_set():
        try:
            session = await asyncio.to_thread(open_session, settings)
        except ConfigError as err:  # the Zenoh config cannot work: nothing to retry
            log.error("web: %s", err)
            hub.fatal = str(err)
            stop.set()
            return
        except TransportError as err:
            if not warned:
                log.warning("web: %s; retrying until the router answers", err)
                warned = True
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), delay)
            delay = min(delay * 2.0, 5.0)
            continue
        hub.attach(ZenohBus(session, asyncio.get_running_loop()))
        log.info("web: connected to %s", hub.endpoint)
        return


async def serve(cfg: VehicleConfig, vehicle: str | None, host: str, port: int, *, read_only: bool = False,
                stop: asyncio.Event | None = None, on_ready: Callable[[str], None] | None = None) -> int:
    """Run the server until ``stop`` (or SIGINT/SIGTERM)."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    hub = Hub(cfg.web, vehicle, _outline_factory(cfg))
    hub.read_only = read_only
    hub.endpoint = ", ".join(cfg.zenoh.connect) or "(from the Zenoh config)"
    server = WebServer(hub, engage_timeout_s=cfg.web.engage_timeout_s)
    try:
        url = await server.start(host, port)
    except OSError as err:
        log.error("web: cannot listen on %s:%s: %s", host, port, err.strerror or err)
        return EXIT_CONFIG
    who = f"vehicle {vehicle}" if vehicle else "every vehicle"
    login = "login: [web] password/token" if hub.logins.configured and not read_only else (
        "read-only" if read_only else "no login configured: viewing only")
    print(f"rowpilot web: {url} ({who}; {login}; Zenoh {hub.endpoint})", flush=True)
    if on_ready is not None:
        on_ready(url)
    connector = loop.create_task(_connect(hub, cfg.zenoh, stop))
    pump = loop.create_task(hub.pump(stop))
    try:
        await stop.wait()
    finally:
        connector.cancel()
        pump.cancel()
        for task in (connector, pump):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        await server.close()
        if hub.bus is not None:
            hub.bus.close()
    return EXIT_CONFIG if hub.fatal else 0


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        cfg = resolve_config(args)
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_CONFIG
    try:
        host, port = parse_http(args.http or cfg.web.http)
    except ValueError as err:
        log.error("--http %s", err)
        return EXIT_CONFIG
    vehicle = args.vehicle or (cfg.id if args.config else None)
    try:
        return asyncio.run(serve(cfg, vehicle, host, port, read_only=args.read_only))
    except KeyboardInterrupt:
        return 0
    except ConfigError as err:
        log.error("%s", err)
        return EXIT_CONFIG
