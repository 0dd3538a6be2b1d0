"""rowpilot web without a browser: the page model, the controls, logins, the push
(newest only, a slow page never slows the others), the HTTP API and the command.

The browser itself is tests/test_web_browser.py."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys

import pytest
from aiohttp.test_utils import TestClient, TestServer

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.monitor.state import Fleet, MonitorParams
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import WebConfig, default_vehicle_config, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.web import model, server
from support.examples import EXAMPLES

T0 = 1000.0
KEYS = KeySpace("v1")
STATIC = server.STATIC_DIR


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _fleet(*signals: Signal, now: float = T0) -> Fleet:
    fleet = Fleet(MonitorParams(), now - 1.0, "v1")
    for sig in signals:
        fleet.ingest(KEYS.key(sig), m.encode(EXAMPLES[sig]), now)
    return fleet


def _outline() -> model.Outline:
    return model.outline_for(m.VehicleKind.WHEELED, wheelbase_m=2.8, kingpin_track_m=1.6, tracked_length_m=1.9,
                             tracked_width_m=1.8)


# -- the model ------------------------------------------------------------------------


def test_vehicle_state_carries_what_the_page_draws():
    fleet = _fleet(Signal.GNSS_FIX, Signal.NAV_STATE, Signal.SUPERVISOR_MODE, Signal.STEER_COMMAND,
                   Signal.STEER_STATUS, Signal.GNSS_HEADING, Signal.SUPERVISOR_ALARM)
    fleet.liveliness(KEYS.health("supervisor"), True, T0)
    doc = model.vehicle_state(fleet.vehicles["v1"], T0 + 0.5, _outline())
    json.dumps(doc)  # JSON-ready
    fix, nav = EXAMPLES[Signal.GNSS_FIX], EXAMPLES[Signal.NAV_STATE]
    assert doc["reachable"] and doc["supervisor_alive"]
    assert doc["pose"] == {"east_m": fix.east_m, "north_m": fix.north_m, "heading_deg": 90.25}
    assert doc["nav"]["xte_m"] == nav.xte_m and doc["nav"]["stamp"] == nav.stamp and doc["nav"]["row"] == 1
    assert doc["gnss"]["quality_name"] == "RTK_FIXED" and doc["gnss"]["sats"] == 18
    assert doc["gnss"]["diff_age_s"] == 1.0
    assert doc["mode"] == "auto" and doc["mode_reason"] == "engaged by operator"
    assert doc["steer"] == {"what": "wheel angle", "commanded_deg": 12.5, "measured_deg": -0.4, "requested_deg": None,
                            "ecu_mode": "manual", "link_ok": True, "faults": ["comms_timeout"], "torque_mv": 120.0,
                            "age_s": 0.5}
    assert doc["alarms"] == [{"code": "TORQUE_OVERRIDE", "severity": "warning",
                              "message": "driver torque 950 mV beyond 800 mV", "state": "ACTIVE"}]
    assert doc["outline"]["implement_width_m"] == doc["outline"]["width_m"] == 2.0
    assert [s["name"] for s in doc["services"]] == ["supervisor"]


def test_an_empty_vehicle_is_drawable():
    fleet = Fleet(MonitorParams(), T0, "v1")
    doc = model.vehicle_state(fleet.vehicles["v1"], T0)
    assert doc["pose"] is None and doc["nav"] is None and doc["mode"] is None and not doc["reachable"]
    json.dumps(doc)


def test_tracked_steering_is_target_vs_measured_heading():
    fleet = Fleet(MonitorParams(), T0, "v1")
    fleet.ingest(KEYS.key(Signal.STEER_COMMAND), m.encode(m.SteerCommand(
        stamp=T0, kind=m.VehicleKind.TRACKED, mode=m.Mode.AUTO, target_angle_deg=-4.0, target_heading_deg=359.0)), T0)
    fleet.ingest(KEYS.key(Signal.STEER_STATUS), m.encode(m.SteerStatus(stamp=T0, mode=m.Mode.AUTO,
                                                                        heading_deg=2.0)), T0)
    assert model.steering_pair(fleet.vehicles["v1"]) == ("heading", -1.0, 2.0)


def test_steer_history_keeps_30_s_and_restarts_on_another_quantity():
    h = model.SteerHistory()
    for i in range(400):
        h.add(T0 + i * 0.1, "wheel angle", float(i), float(i) / 2)
    doc = h.as_json()
    assert doc["what"] == "wheel angle"
    assert doc["samples"][-1][0] - doc["samples"][0][0] <= model.STEER_HISTORY_S
    assert len(doc["samples"]) in (300, 301)
    h.add(T0 + 50.0, "heading", 1.0, 2.0)
    assert h.as_json()["samples"] == [[T0 + 50.0, 1.0, 2.0]]
    h.add(T0 + 51.0, "heading", None, None)  # nothing to draw: not a sample
    assert len(h.samples) == 1


def test_plan_json_rounds_to_the_millimetre():
    plan = m.NavPlan(stamp=T0, mission_id="p", segments=[m.PlanSegment(kind="row", row=0,
                                                                       points=[(0.12345, 1.0), (0.0, 70.00049)])])
    assert model.plan_json(plan) == {"mission_id": "p", "segments": [
        {"kind": "row", "row": 0, "points": [[0.123, 1.0], [0.0, 70.0]]}]}
    assert model.plan_json(None) is None


def _state(mode="manual", reachable=True, supervisor=True, alarms=()):
    return {"mode": mode, "reachable": reachable, "supervisor_alive": supervisor,
            "alarms": [{"code": c, "severity": "critical", "message": "", "state": s} for c, s in alarms]}


@pytest.mark.parametrize("state, access, expect", [
    (_state(), model.Access(False, False), "control off: no login set"),
    (_state(), model.Access(True, False), "log in to engage"),
    (None, model.Access(True, True), "no vehicle seen yet"),
    (_state(reachable=False), model.Access(True, True), "vehicle unreachable"),
    (_state(supervisor=False), model.Access(True, True), "no supervisor alive"),
    (_state(), model.Access(True, True, denied=True), "not permitted for this network identity"),
    (_state(), model.Access(True, True, pending="engage"), "waiting for the supervisor (engage)"),
])
def test_controls_say_why_they_are_off(state, access, expect):
    ctl = model.controls(state, access)
    for action in ("engage", "disengage", "ack", "nudge"):
        assert not ctl[action]["enabled"]
        assert ctl[action]["reason"].startswith(expect)


def test_controls_follow_the_mode_and_the_latched_alarms():
    logged = model.Access(True, True)
    manual = model.controls(_state(), logged)
    assert manual["engage"]["enabled"] and not manual["disengage"]["enabled"]
    assert manual["ack"] == {"enabled": False, "reason": "no latched alarm"}
    auto = model.controls(_state("auto"), logged)
    assert not auto["engage"]["enabled"] and auto["disengage"]["enabled"]
    assert auto["ack"]["reason"] == "in auto: disengage first"
    latched = model.controls(_state(alarms=[("GNSS_NOT_RTK_FIXED", "LATCHED")]), logged)
    assert latched["ack"]["enabled"]
    active_only = model.controls(_state(alarms=[("GNSS_NOT_RTK_FIXED", "ACTIVE")]), logged)
    assert not active_only["ack"]["enabled"]
    # Nudges in either mode: the supervisor's limits decide (smaller steps in auto).
    assert manual["nudge"]["enabled"] and auto["nudge"]["enabled"] and manual["nudge_step_m"] == 0.05


@pytest.mark.parametrize("offset, replies, alive, text", [
    (0.05, [m.encode(m.NudgeReply(accepted=True, reason="line shifted +0.050 m", total_m=0.1))], True,
     "nudge 5 cm left accepted: line shifted +0.050 m (line +10 cm from the plan)"),
    (-0.05, [m.encode(m.NudgeReply(accepted=False, reason="offset -0.050 m refused in auto", total_m=0.0))], True,
     "nudge 5 cm right refused: offset -0.050 m refused in auto (line +0 cm from the plan)"),
    (0.0, [m.encode(m.NudgeReply(accepted=True, reason="returned to the planned line", total_m=0.0))], True,
     "nudge: return to the plan accepted: returned to the planned line (line +0 cm from the plan)"),
    (0.05, [], True, "nudge 5 cm left: no reply: not permitted for this session (supervisor alive, query unanswered)"),
    (0.05, [], False, "nudge 5 cm left: no reply: no supervisor answered"),
    (0.05, [b"garbage"], True, "nudge 5 cm left refused: unreadable reply"),
])
def test_nudge_outcomes_read_as_the_supervisor_replied(offset, replies, alive, text):
    assert model.nudge_outcome(offset, replies, alive).text() == text


def test_acknowledging_is_a_manual_request():
    assert model.ACTIONS == {"engage": m.Mode.AUTO, "disengage": m.Mode.MANUAL, "ack": m.Mode.MANUAL}


# -- config ---------------------------------------------------------------------------


def test_web_config_defaults_bind_localhost_with_no_login():
    cfg = default_vehicle_config("v1").web
    assert cfg.http == "127.0.0.1:8080" and cfg.password == "" and cfg.token == ""
    assert cfg.push_hz == 10.0 and not cfg.view_login


@pytest.mark.parametrize("change, needle", [
    ({"push_hz": 11.0}, "web.push_hz = 11.0 must be a number in [0.5, 10]"),
    ({"password": "short"}, "web.password = '***' must be at least 8 characters"),
    ({"token": " padded-token "}, "web.token = '***' must be at least 8 characters"),
    ({"http": "localhost"}, "web.http = 'localhost' must be HOST:PORT"),
    ({"session_ttl_s": 1.0}, "web.session_ttl_s = 1.0 must be a number in [60, 604800] s"),
])
def test_web_config_ranges(change, needle):
    with pytest.raises(ConfigError) as err:
        replace_section(default_vehicle_config("v1"), web={**msgspec_builtins(WebConfig()), **change})
    assert needle in str(err.value)
    assert "short" not in str(err.value) and "padded" not in str(err.value)  # secrets never echoed


def msgspec_builtins(obj):
    import msgspec

    return msgspec.to_builtins(obj)


@pytest.mark.parametrize("text, expect", [("127.0.0.1:8080", ("127.0.0.1", 8080)), ("0.0.0.0:0", ("0.0.0.0", 0)),
                                          ("[::1]:9000", ("::1", 9000))])
def test_parse_http(text, expect):
    assert server.parse_http(text) == expect


@pytest.mark.parametrize("text", ["8080", "host:", ":80", "h:99999", "h:x"])
def test_parse_http_refuses(text):
    with pytest.raises(ValueError, match="HOST:PORT"):
        server.parse_http(text)


# -- logins ---------------------------------------------------------------------------


def test_logins_take_the_password_or_the_token_and_back_off_after_a_failure():
    clock = Clock()
    logins = server.Logins(WebConfig(password="cab-password", token="kiosk-token-123", session_ttl_s=60.0), clock)
    assert logins.configured
    sid, _ = logins.login("cab-password")
    assert sid and logins.who(sid) == "password"
    assert logins.check_secret("kiosk-token-123") == "token"
    assert logins.login("wrong-guess") == (None, 0.0)
    sid2, retry = logins.login("cab-password")  # within the back-off: refused, even when right
    assert sid2 is None and retry == pytest.approx(server.LOGIN_BACKOFF_S)
    clock.t += server.LOGIN_BACKOFF_S
    sid3, _ = logins.login("kiosk-token-123")
    assert logins.who(sid3) == "token"
    clock.t += 60.0  # sessions expire
    assert logins.who(sid) is None and logins.who(sid3) is None
    logins.logout(sid3)
    assert not server.Logins(WebConfig(), clock).configured
    assert server.Logins(WebConfig(), clock).login("") == (None, 0.0)


# -- the push -------------------------------------------------------------------------


class _Ws:
    """A page's socket: records what it is sent; ``stall`` makes every send hang."""

    def __init__(self, stall: bool = False) -> None:
        self.sent: list[dict] = []
        self.stall = stall
        self.closed = False

    async def send_str(self, text: str) -> None:
        if self.stall:
            await asyncio.Event().wait()
        self.sent.append(json.loads(text))

    async def close(self) -> None:
        self.closed = True


def _hub(clock: Clock, bus: FakeBus, web: WebConfig = WebConfig()) -> server.Hub:
    cfg = default_vehicle_config("v1")
    hub = server.Hub(web, "v1", server._outline_factory(cfg), clock=clock)
    hub.attach(bus)
    return hub


async def _publish(bus: FakeBus, clock: Clock, xte: float, *, plan: bool = True) -> None:
    for sig in (Signal.GNSS_FIX, Signal.SUPERVISOR_MODE, Signal.STEER_COMMAND, Signal.STEER_STATUS,
                *([Signal.NAV_PLAN] if plan else [])):
        bus.deliver(KEYS.key(sig), m.encode(EXAMPLES[sig]))
    nav = EXAMPLES[Signal.NAV_STATE]
    bus.deliver(KEYS.key(Signal.NAV_STATE), m.encode(m.NavState(
        stamp=nav.stamp, xte_m=xte, heading_error_deg=0.0, segment=0, progress=0.1, done=False)))
    await asyncio.sleep(0)


async def test_a_slow_page_skips_states_and_never_holds_back_the_others():
    clock = Clock()
    bus = FakeBus(clock=clock)
    hub = _hub(clock, bus)
    fast, slow = server.Page(_Ws(), None, None), server.Page(_Ws(stall=True), None, None)
    hub.pages |= {fast, slow}
    tasks = [asyncio.ensure_future(p.send_loop()) for p in (fast, slow)]
    try:
        for i in range(50):
            clock.t += 0.1
            await _publish(bus, clock, 0.01 * i)
            hub.push(clock.t)
            for _ in range(50):  # let the fast page's sender run (it must not need more than that)
                if fast.ws.sent and fast.ws.sent[-1]["type"] == "state" and \
                        fast.ws.sent[-1]["state"]["nav"]["xte_m"] == round(0.01 * i, 4):
                    break
                await asyncio.sleep(0)
        states = [d for d in fast.ws.sent if d["type"] == "state"]
        assert len(states) == 50  # every push, in order, newest state each time
        assert [d["state"]["nav"]["xte_m"] for d in states] == [round(0.01 * i, 4) for i in range(50)]
        # The stalled page holds one message (the newest), not a backlog.
        pending = slow.take()
        assert len(pending) == 1 and json.loads(pending[0])["state"]["nav"]["xte_m"] == 0.49
        assert slow.skipped >= 47 and fast.skipped == 0
        # The first state came after the plan, track and history of the vehicle, once.
        kinds = [d["type"] for d in fast.ws.sent[:4]]
        assert kinds == ["track", "history", "plan", "state"]
        assert sum(d["type"] == "plan" for d in fast.ws.sent) == 1
    finally:
        for t in tasks:
            t.cancel()


async def test_a_page_that_stops_reading_is_dropped_after_the_send_timeout(monkeypatch):
    monkeypatch.setattr(server, "SEND_TIMEOUT_S", 0.05)
    page = server.Page(_Ws(stall=True), None, None)
    page.offer("{}")
    with pytest.raises(TimeoutError):
        await page.send_loop()


async def test_the_pump_pushes_each_nav_state_at_once_and_heals_after_an_extra_push():
    """A 10 Hz nav/state is pushed as it arrives, also after an extra push (an
    alarm) between two of them; a 30 Hz source is pushed at most 11 times a second."""
    import time as _time

    bus = FakeBus()
    hub = _hub(Clock(), bus)
    hub.clock = _time.monotonic
    times: list[float] = []
    hub.push = lambda now: times.append(now)  # type: ignore[method-assign]
    stop = asyncio.Event()
    pump = asyncio.ensure_future(hub.pump(stop))
    nav = m.encode(EXAMPLES[Signal.NAV_STATE])
    alarm = m.encode(EXAMPLES[Signal.SUPERVISOR_ALARM])
    loop = asyncio.get_running_loop()
    lags: list[float] = []
    start = loop.time()
    for i in range(30):  # 3 s at 10 Hz, an alarm 30 ms after the 10th
        await asyncio.sleep(max(0.0, start + i * 0.1 - loop.time()))
        before, sent = len(times), loop.time()
        bus.deliver(KEYS.key(Signal.NAV_STATE), nav)
        while len(times) == before and loop.time() - sent < 0.2:
            await asyncio.sleep(0.001)
        lags.append(loop.time() - sent)
        if i == 10:
            await asyncio.sleep(0.03)
            bus.deliver(KEYS.key(Signal.SUPERVISOR_ALARM), alarm)
    # Right after the extra push one state waits (< 90 ms), then the pushes are back on the stream.
    assert sorted(lags)[len(lags) // 2] < 0.02, lags
    assert max(lags[20:]) < 0.03, lags
    # 30 Hz for 1.5 s: no two pushes closer than 0.9 period, at most 11 in any second.
    times.clear()
    start = loop.time()
    for i in range(45):
        await asyncio.sleep(max(0.0, start + i / 30 - loop.time()))
        bus.deliver(KEYS.key(Signal.NAV_STATE), nav)
    stop.set()
    await pump
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert min(gaps) >= server.PUSH_SPACING / 10.0 - 0.002
    assert max(sum(1 for t in times if times[i] <= t < times[i] + 1.0) for i in range(len(times))) <= 12


# -- HTTP -----------------------------------------------------------------------------


@pytest.fixture
async def web_client():
    clock = Clock()
    bus = FakeBus(clock=clock)
    hub = _hub(clock, bus, WebConfig(password="cab-password"))
    srv = server.WebServer(hub, engage_timeout_s=0.2)
    client = TestClient(TestServer(srv.app))
    await client.start_server()
    try:
        yield client, hub, bus, clock
    finally:
        await client.close()


async def _supervisor(bus: FakeBus, accept: bool) -> asyncio.Task:
    requests = bus.queryable(KEYS.key(Signal.SUPERVISOR_ENGAGE))

    async def serve():
        async for req in requests:
            ask = m.decode(req.payload, m.EngageRequest)
            ok = accept or ask.mode is m.Mode.MANUAL
            req.reply(m.encode(m.EngageReply(accepted=ok, reason=f"{'granted' if ok else 'refused: GNSS_STALE'} "
                                                                 f"for {ask.requester}", mode=ask.mode if ok else
                                             m.Mode.MANUAL)))

    return asyncio.ensure_future(serve())


async def test_the_page_and_its_assets_are_served_with_a_strict_policy(web_client):
    client, *_ = web_client
    resp = await client.get("/")
    assert resp.status == 200 and "text/html" in resp.headers["Content-Type"]
    assert resp.headers["Content-Security-Policy"].startswith("default-src 'self'")
    assert resp.headers["X-Frame-Options"] == "DENY"
    html = await resp.text()
    for asset in re.findall(r'(?:href|src)="(/static/[^"]+)"', html):
        r = await client.get(asset)
        assert r.status == 200, asset
    # Nothing from elsewhere: no CDN, no font service, no absolute URL.
    for path in STATIC.iterdir():
        assert not re.search(r"https?://", path.read_text()), path.name
    assert (await client.get("/static/../server.py")).status in (403, 404)


async def test_control_needs_a_login_and_goes_through_supervisor_engage(web_client):
    client, hub, bus, clock = web_client
    sup = await _supervisor(bus, accept=True)
    bus.liveliness_token(KEYS.health("supervisor"))
    await _publish(bus, clock, 0.02)
    hub.push(clock.t)
    try:
        r = await client.post("/api/action", json={"action": "engage", "vehicle": "v1"})
        assert r.status == 401 and (await r.json())["error"] == "log in to engage"
        r = await client.post("/api/login", json={"secret": "cab-password"},
                              headers={"Origin": "http://evil.example"})
        assert r.status == 403  # cross-site: refused before the password is even looked at
        r = await client.post("/api/login", json={"secret": "nope"})
        assert r.status == 401
        r = await client.post("/api/login", json={"secret": "cab-password"})
        assert r.status == 429 and "Retry-After" in r.headers
        clock.t += server.LOGIN_BACKOFF_S
        r = await client.post("/api/login", json={"secret": "cab-password"})
        assert r.status == 200
        cookie = r.headers["Set-Cookie"]
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        r = await client.post("/api/action", json={"action": "engage", "vehicle": "v1"},
                              headers={"Origin": "http://evil.example"})
        assert r.status == 403
        r = await client.post("/api/action", json={"action": "engage", "vehicle": "v1"})
        doc = await r.json()
        assert r.status == 200 and doc["accepted"] and doc["mode"] == "auto"
        assert re.match(r"granted for web:password@", doc["reason"])
        assert doc["text"].startswith("engage accepted: granted for web:password@")
        r = await client.post("/api/action", json={"action": "ack", "vehicle": "v1"})
        assert (await r.json())["mode"] == "manual"
        r = await client.post("/api/action", json={"action": "steer-left", "vehicle": "v1"})
        assert r.status == 400
        r = await client.post("/api/action", json={"action": "engage", "vehicle": "v2"})
        assert r.status == 404
        # The token of the config works for scripts too (Bearer), without a session.
        client.session.cookie_jar.clear()
        r = await client.post("/api/action", json={"action": "disengage", "vehicle": "v1"},
                              headers={"Authorization": "Bearer cab-password"})
        assert r.status == 200
        r = await client.post("/api/logout")
        assert r.status == 200
    finally:
        sup.cancel()


async def test_nudge_buttons_are_supervisor_nudge_queries(web_client):
    client, hub, bus, clock = web_client
    asked: list[m.NudgeRequest] = []
    requests = bus.queryable(KEYS.key(Signal.SUPERVISOR_NUDGE))

    async def supervisor():
        total = 0.0
        async for req in requests:
            ask = m.decode(req.payload, m.NudgeRequest)
            asked.append(ask)
            total = 0.0 if ask.action is m.NudgeAction.RETURN else total + ask.offset_m
            req.reply(m.encode(m.NudgeReply(accepted=True, reason="ok", total_m=total)))

    sup = asyncio.ensure_future(supervisor())
    bus.liveliness_token(KEYS.health("supervisor"))
    await _publish(bus, clock, 0.0)
    hub.push(clock.t)
    try:
        r = await client.post("/api/action", json={"action": "nudge-left", "vehicle": "v1"})
        assert r.status == 401 and asked == []  # a login first, as for engage
        clock.t += 5.0
        assert (await client.post("/api/login", json={"secret": "cab-password"})).status == 200
        await _publish(bus, clock, 0.0)
        hub.push(clock.t)
        for action in ("nudge-left", "nudge-left", "nudge-right", "nudge-return"):
            r = await client.post("/api/action", json={"action": action, "vehicle": "v1"})
            assert r.status == 200 and (await r.json())["accepted"]
        assert [(a.action, a.offset_m) for a in asked] == [
            (m.NudgeAction.SHIFT, 0.05), (m.NudgeAction.SHIFT, 0.05), (m.NudgeAction.SHIFT, -0.05),
            (m.NudgeAction.RETURN, 0.0)]
        assert all(a.requester.startswith("web:password@") for a in asked)
        doc = await r.json()
        assert doc["text"] == "nudge: return to the plan accepted: ok (line +0 cm from the plan)"
        assert doc["total_m"] == 0.0
    finally:
        sup.cancel()


async def test_a_refusal_is_shown_as_the_supervisor_gave_it(web_client):
    client, hub, bus, clock = web_client
    sup = await _supervisor(bus, accept=False)
    bus.liveliness_token(KEYS.health("supervisor"))
    await _publish(bus, clock, 0.02)
    hub.push(clock.t)
    try:
        clock.t += 5.0
        r = await client.post("/api/login", json={"secret": "cab-password"})
        assert r.status == 200
        r = await client.post("/api/action", json={"action": "engage", "vehicle": "v1"})
        doc = await r.json()
        assert not doc["accepted"] and doc["text"].startswith("engage refused: GNSS_STALE for web:password@")
        # ... and every page of that vehicle shows it with its next push.
        page = server.Page(_Ws(), None, None)
        hub.pages.add(page)
        hub.push(clock.t)
        state = json.loads(page.take()[-1])
        assert state["controls"]["last"]["text"] == doc["text"]
    finally:
        sup.cancel()


async def test_no_reply_while_the_supervisor_lives_turns_the_controls_off(web_client):
    client, hub, bus, clock = web_client
    bus.liveliness_token(KEYS.health("supervisor"))  # alive, but nothing answers (an ACL drop)
    await _publish(bus, clock, 0.0)
    hub.push(clock.t)
    clock.t += 5.0
    await client.post("/api/login", json={"secret": "cab-password"})
    await _publish(bus, clock, 0.0)
    hub.push(clock.t)
    r = await client.post("/api/action", json={"action": "engage", "vehicle": "v1"})
    assert not (await r.json())["replied"]
    page = server.Page(_Ws(), hub.logins.login("cab-password")[0], None)
    hub.pages.add(page)
    hub.push(clock.t)
    ctl = json.loads(page.take()[-1])["controls"]
    assert not ctl["engage"]["enabled"] and ctl["engage"]["reason"].startswith("not permitted")


async def test_websocket_streams_state_and_view_login_closes_it():
    clock = Clock()
    bus = FakeBus(clock=clock)
    hub = _hub(clock, bus, WebConfig(password="cab-password", view_login=True))
    srv = server.WebServer(hub, engage_timeout_s=0.2)
    async with TestClient(TestServer(srv.app)) as client:
        r = await client.get("/ws")
        assert r.status == 401
        info = await (await client.get("/api/info")).json()
        assert info["view_login"] and not info["logged_in"]
        assert (await client.post("/api/login", json={"secret": "cab-password"})).status == 200
        ws = await client.ws_connect("/ws")
        await _publish(bus, clock, 0.03)
        hub.push(clock.t)
        seen = []
        while "state" not in seen:
            msg = await asyncio.wait_for(ws.receive_json(), 2.0)
            seen.append(msg["type"])
            if msg["type"] == "state":
                assert msg["state"]["nav"]["xte_m"] == 0.03
                assert msg["controls"]["logged_in"] and msg["controls"]["engage"]["reason"] == "no supervisor alive"
        await ws.send_json({"type": "select", "vehicle": "v1"})
        await ws.close()
    r = None
    assert hub.pages == set()


# -- the command ------------------------------------------------------------------------


def test_web_is_a_command():
    out = subprocess.run([sys.executable, "-m", "rowpilot", "--help"], capture_output=True, text=True)
    assert re.search(r"^\s+web\s+cab display", out.stdout, re.M)


@pytest.mark.parametrize("argv, needle", [
    (["--http", "nowhere"], "--http 'nowhere': expected HOST:PORT"),
    (["--connect", "bogus"], "--connect"),
])
def test_web_usage_errors_exit_2(argv, needle):
    out = subprocess.run([sys.executable, "-m", "rowpilot", "web", *argv], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr


def test_demo_web_refuses_a_bad_or_taken_address(tmp_path):
    import socket

    from conftest import free_port

    listen = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    out = subprocess.run([sys.executable, "-m", "rowpilot", "demo", "--web", "nowhere", "--out", str(tmp_path / "a"),
                          *listen], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--web 'nowhere': expected HOST:PORT" in out.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "rowpilot", "demo", "--web", f"127.0.0.1:{port}",
                              "--out", str(tmp_path / "b"), *listen], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and f"--web '127.0.0.1:{port}': cannot listen there" in out.stderr, out.stderr


async def test_the_picker_lists_every_vehicle_and_each_page_shows_its_choice():
    clock = Clock()
    bus = FakeBus(clock=clock)
    cfg = default_vehicle_config("v1")
    hub = server.Hub(WebConfig(), None, server._outline_factory(cfg), clock=clock)  # every vehicle
    hub.attach(bus)
    for vehicle, xte in (("v1", 0.01), ("v2", -0.02)):
        keys = KeySpace(vehicle)
        bus.deliver(keys.key(Signal.GNSS_FIX), m.encode(EXAMPLES[Signal.GNSS_FIX]))
        bus.deliver(keys.key(Signal.NAV_STATE), m.encode(m.NavState(stamp=T0, xte_m=xte, heading_error_deg=0.0,
                                                                     segment=0, progress=0.0, done=False)))
    await asyncio.sleep(0)
    first, second = server.Page(_Ws(), None, None), server.Page(_Ws(), None, "v2")
    hub.pages |= {first, second}
    hub.push(clock.t)
    a, b = (json.loads(p.take()[-1]) for p in (first, second))
    assert [f["vehicle"] for f in a["fleet"]] == ["v1", "v2"] and a["fleet"] == b["fleet"]
    assert a["state"]["vehicle"] == "v1" and a["state"]["nav"]["xte_m"] == 0.01  # the first seen by default
    assert b["state"]["vehicle"] == "v2" and b["state"]["nav"]["xte_m"] == -0.02
    first.vehicle = "v2"  # picked in the page: the plan, track and history of v2 come first
    hub.push(clock.t)
    kinds = [json.loads(x)["type"] for x in first.take()]
    assert kinds == ["track", "history", "plan", "state"]
    first.vehicle = "v9"  # gone or never seen: the default again
    hub.push(clock.t)
    assert json.loads(first.take()[-1])["state"]["vehicle"] == "v1"


def test_without_a_router_the_pages_say_so():
    clock = Clock()
    cfg = default_vehicle_config("v1")
    hub = server.Hub(WebConfig(password="cab-password"), "v1", server._outline_factory(cfg), clock=clock)
    hub.endpoint = "tcp/127.0.0.1:7447"
    page = server.Page(_Ws(), None, None)
    hub.pages.add(page)
    hub.push(clock.t)
    doc = json.loads(page.take()[-1])
    assert doc["server"]["connected"] is False and doc["server"]["endpoint"] == "tcp/127.0.0.1:7447"
    assert doc["state"]["vehicle"] == "v1" and not doc["state"]["reachable"]
    assert doc["controls"]["engage"]["reason"] == "log in to engage"


def test_web_exits_2_when_its_port_is_taken(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "rowpilot", "web", "--http", f"127.0.0.1:{port}",
                              "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2, out.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in out.stderr


@pytest.mark.parametrize("host, ok", [("127.0.0.1:8080", True), ("localhost:8080", True), ("[::1]:8080", True),
                                      ("192.168.1.20", True), ("evil.example:8080", False),
                                      ("rebind.attacker.test", False)])
def test_only_addresses_and_this_machine_are_served(host, ok):
    assert server.host_allowed(host) is ok


async def test_a_rebound_name_is_refused(web_client):
    client, *_ = web_client
    r = await client.get("/", headers={"Host": "rebind.attacker.test"})
    assert r.status == 421
    r = await client.post("/api/login", json={"secret": "x"}, headers={"Host": "rebind.attacker.test",
                                                                     "Origin": "http://rebind.attacker.test"})
    assert r.status == 421


@pytest.mark.integration
async def test_a_client_that_stops_reading_a_real_socket_never_slows_the_others():
    """Over real TCP: a WebSocket client that never reads (small receive buffer)
    while a big plan is sent fills its socket; its sender blocks, its slot skips
    states; the other page keeps getting every push at once."""
    import base64
    import os
    import socket

    import aiohttp

    clock = Clock()
    bus = FakeBus(clock=clock)
    hub = _hub(clock, bus)
    srv = server.WebServer(hub, engage_timeout_s=0.2)
    url = await srv.start("127.0.0.1", 0)
    port = int(url.rsplit(":", 1)[1].rstrip("/"))
    # A plan of about 1.4 MB (600 rows of 200 points): far more than the stalled page's buffers.
    segs = [m.PlanSegment(kind="row", row=i, points=[(i * 3.0, j * 0.5) for j in range(200)]) for i in range(600)]
    bus.deliver(KEYS.key(Signal.NAV_PLAN), m.encode(m.NavPlan(stamp=T0, mission_id="big", segments=segs)))
    await _publish(bus, clock, 0.0, plan=False)
    raw = socket.socket()
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    raw.setblocking(False)
    loop = asyncio.get_running_loop()
    await loop.sock_connect(raw, ("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    await loop.sock_sendall(raw, (f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    try:
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(f"http://127.0.0.1:{port}/ws", max_msg_size=0) as fast:
                for _ in range(50):
                    if len(hub.pages) == 2:
                        break
                    await asyncio.sleep(0.02)
                assert len(hub.pages) == 2
                # The stalled page's link is slow as well: a small send buffer on the server side.
                [slow] = [p for p in hub.pages if p.transport.get_extra_info("peername") == raw.getsockname()]
                slow.transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
                delays = []
                states = 0
                for i in range(30):
                    clock.t += 0.1
                    await _publish(bus, clock, 0.001 * i, plan=False)
                    t0 = loop.time()
                    hub.push(clock.t)
                    while True:  # the fast page gets this push (after the plan, the first time)
                        msg = await asyncio.wait_for(fast.receive(), 5.0)
                        doc = json.loads(msg.data)
                        if doc["type"] == "state" and doc["state"]["nav"]["xte_m"] == round(0.001 * i, 4):
                            break
                    delays.append(loop.time() - t0)
                    states += 1
                    await asyncio.sleep(0.1)
                stalled = [p for p in hub.pages if p.skipped > 0]
                assert stalled == [slow] and slow.sent <= 2  # at most the track and history went out
    finally:
        raw.close()
        await srv.close()
    assert states == 30
    assert sorted(delays)[len(delays) // 2] < 0.1 and max(delays[1:]) < 0.5, delays  # the first carries the plan
    # The page that does not read is behind: it skipped states and holds only the newest.
    assert stalled[0].skipped >= 25
