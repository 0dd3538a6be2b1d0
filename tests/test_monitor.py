"""rowpilot monitor: the snapshot model, its rendering, bounded ingestion under a
backlog, and ``--once --json`` against real Zenoh (plus a throttled link)."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import subprocess
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.monitor.main import Feed, FeedParams, request_mode
from rowpilot.services.monitor.render import (MAP_PLAN, MAP_TRACK, MAP_TURN, MARK_ALIVE, MARK_DEAD, SPARK_LEVELS,
                                     DashboardView, ascii_map, heading_arrow, render_text, sparkline)
from rowpilot.services.monitor.state import Fleet, MonitorParams, engage_outcome
from rowpilot.services.runtime.bus import FakeBus, ZenohBus
from rowpilot.services.runtime.config import ZenohSettings

from conftest import free_port

V1 = KeySpace("v1")
T0 = 1_700_000_000.0


def _fleet(only: str | None = "v1", **params) -> Fleet:
    return Fleet(MonitorParams(**params), T0, only)


def _put(fleet: Fleet, signal: Signal, msg, now: float, keys: KeySpace = V1) -> None:
    key = keys.key(signal)
    fleet.count(key, now)
    fleet.ingest(key, m.encode(msg), now)


def _mode(t: float, mode=m.Mode.AUTO, seq=0, reason="engaged by monitor@laptop") -> m.SupervisorMode:
    return m.SupervisorMode(stamp=t, mode=mode, reason=reason, grant_until=t + 0.2 if mode is m.Mode.AUTO else None,
                            seq=seq)


def _nav(t: float, xte: float) -> m.NavState:
    return m.NavState(stamp=t, xte_m=xte, heading_error_deg=1.5, segment=2, progress=0.25, done=False,
                      segment_kind="row", row=1, distance_to_turn_m=30.0, speed_mps=1.2)


def _fix(t: float, quality=4, east=0.0, north=0.0, sats=14) -> m.GnssFix:
    return m.GnssFix(stamp=t, lat_deg=45.0, lon_deg=7.0, alt_m=100.0, quality=quality, sats=sats, hdop=0.7,
                     east_m=east, north_m=north)


def _alarm(t: float, code: str, active: bool, latched: bool) -> m.SupervisorAlarm:
    return m.SupervisorAlarm(stamp=t, code=code, severity=m.Severity.CRITICAL, message=f"{code} tripped",
                             active=active, latched=latched)


def _scripted() -> Fleet:
    """2 s of a vehicle in auto: mode and steering at 50 Hz, GNSS and nav at 10 Hz."""
    fleet = _fleet()
    plan = m.NavPlan(stamp=T0, mission_id="orchard-a", segments=[
        m.PlanSegment(kind="row", points=[(0.0, 0.0), (0.0, 40.0)], row=0),
        m.PlanSegment(kind="turn", points=[(0.0, 40.0), (1.5, 42.0), (3.0, 40.0)]),
        m.PlanSegment(kind="row", points=[(3.0, 40.0), (3.0, 0.0)], row=1)])
    _put(fleet, Signal.NAV_PLAN, plan, T0)
    for service in ("gnss", "navigator", "steering", "supervisor"):
        fleet.liveliness(V1.health(service), True, T0)
    for i in range(101):
        t = T0 + i * 0.02
        _put(fleet, Signal.SUPERVISOR_MODE, _mode(t, seq=i), t)
        _put(fleet, Signal.STEER_STATUS, m.SteerStatus(stamp=t, mode=m.Mode.AUTO, wheel_angle_deg=2.5,
                                                       torque_mv=150.0, motor_current_a=3.2, board_temp_c=47.0), t)
        _put(fleet, Signal.STEER_COMMAND, m.SteerCommand(stamp=t, kind=m.VehicleKind.WHEELED, mode=m.Mode.AUTO,
                                                         target_angle_deg=3.0), t)
        if i % 5 == 0:
            north = i * 0.2
            _put(fleet, Signal.GNSS_FIX, _fix(t, east=0.02, north=north), t)
            _put(fleet, Signal.NAV_STATE, _nav(t, 0.05 * math.sin(i / 10.0)), t)
            _put(fleet, Signal.GNSS_HEADING, m.GnssHeading(stamp=t, heading_deg=2.0, quality=4), t)
    _put(fleet, Signal.NAV_STATE, _nav(T0 + 2.0, 0.034), T0 + 2.0)
    fleet.ingest(V1.diagnostics("gnss"), m.encode(m.Diagnostics(stamp=T0 + 2.0, service="gnss", uptime_s=60.0,
                                                                 rates_hz={"gnss/fix": 10.0})), T0 + 2.0)
    return fleet


def _panel(text: str, title: str) -> str:
    """The inside of the panel titled ``title`` in a rendered dashboard."""
    lines = text.splitlines()
    top = next(i for i, line in enumerate(lines) if f"─ {title} " in line)
    left = lines[top].rfind("╭", 0, lines[top].index(f"─ {title} "))
    right = lines[top].index("╮", left)
    inside = []
    for line in lines[top + 1:]:
        if line[left] == "╰":
            break
        inside.append(line[left + 1:right])
    return "\n".join(inside)


# -- the snapshot model ------------------------------------------------------------------


def test_snapshot_values_and_rates_from_a_scripted_sequence():
    snap = _scripted().vehicles["v1"]
    doc = snap.to_json(T0 + 2.0)
    assert doc["vehicle"] == "v1" and doc["reachable"] is True
    assert doc["mode"] == "auto" and doc["mode_reason"] == "engaged by monitor@laptop"
    assert doc["grant_ttl_s"] == pytest.approx(0.2)
    assert doc["xte_m"] == pytest.approx(0.034)
    assert doc["gnss_quality"] == 4 and doc["gnss_quality_name"] == "RTK_FIXED" and doc["gnss_sats"] == 14
    assert doc["gnss_age_s"] == pytest.approx(0.0)
    assert (doc["heading_deg"], doc["heading_source"]) == (2.0, "gnss")
    steer = doc["steer"]
    assert (steer["commanded_angle_deg"], steer["measured_angle_deg"]) == (3.0, 2.5)
    assert (steer["torque_mv"], steer["motor_current_a"], steer["board_temp_c"]) == (150.0, 3.2, 47.0)
    assert doc["services"] == {"gnss": True, "navigator": True, "steering": True, "supervisor": True}
    assert doc["service_detail"]["gnss"]["rates_hz"] == {"gnss/fix": 10.0}
    # Rates seen by the monitor: 50 Hz and 10 Hz streams over the 2 s window.
    assert doc["rates_hz"]["supervisor/mode"] == pytest.approx(50.0, abs=1.0)
    assert doc["rates_hz"]["gnss/fix"] == pytest.approx(10.0, abs=1.0)
    assert doc["plan"] == {"mission_id": "orchard-a", "segments": 3}
    json.dumps(doc)  # JSON-ready as it is


def test_trend_is_time_decimated_and_track_distance_decimated():
    fleet = _fleet(xte_trend_len=5, xte_trend_interval_s=0.1, track_step_m=1.0)
    for i in range(100):  # 1 s of nav/state at 100 Hz: one trend value per 0.1 s
        t = T0 + i * 0.01
        _put(fleet, Signal.NAV_STATE, _nav(t, i / 100.0), t)
        _put(fleet, Signal.GNSS_FIX, _fix(t, north=i * 0.05), t)  # 5 m in 0.05 m steps
    snap = fleet.vehicles["v1"]
    assert len(snap.xte_trend) == 5 and snap.xte_trend[-1] == pytest.approx(0.99)
    track = list(snap.track)
    assert track[0] == (0.0, 0.0) and len(track) == 5  # 0, 1, 2, 3, ~4 m of the 4.95 m driven
    assert all(b[1] - a[1] >= 1.0 for a, b in zip(track, track[1:]))


def test_alarm_latching_is_shown_until_acknowledged():
    fleet = _fleet()
    _put(fleet, Signal.SUPERVISOR_ALARM, _alarm(T0, "TORQUE_OVERRIDE", True, True), T0)
    snap = fleet.vehicles["v1"]
    assert snap.alarms["TORQUE_OVERRIDE"].state == "ACTIVE"
    assert "ACTIVE" in render_text(snap, 120, 40) and "TORQUE_OVERRIDE" in render_text(snap, 120, 40)
    # The cause cleared, the alarm stays latched (docs/design.md: until a new engage request).
    _put(fleet, Signal.SUPERVISOR_ALARM, _alarm(T0 + 1, "TORQUE_OVERRIDE", False, True), T0 + 1)
    assert snap.alarms["TORQUE_OVERRIDE"].state == "LATCHED"
    assert snap.alarms["TORQUE_OVERRIDE"].first_seen == T0
    text = render_text(snap, 120, 40)
    assert "LATCHED" in text and "1 latched" in text
    assert snap.to_json()["alarms"]["TORQUE_OVERRIDE"] == {
        "severity": "critical", "message": "TORQUE_OVERRIDE tripped", "active": False, "latched": True}
    # Acknowledged: neither active nor latched, gone.
    _put(fleet, Signal.SUPERVISOR_ALARM, _alarm(T0 + 2, "TORQUE_OVERRIDE", False, False), T0 + 2)
    assert snap.alarms == {} and "no alarms" in render_text(snap, 120, 40)


def test_staleness_makes_the_vehicle_unreachable():
    fleet = _fleet(reachable_timeout_s=3.0)
    snap = fleet.vehicles["v1"]
    assert not snap.reachable(T0) and snap.to_json(T0)["reachable"] is False
    assert "UNREACHABLE: nothing received yet" in render_text(snap, 120, 40, now=T0)
    _put(fleet, Signal.SUPERVISOR_MODE, _mode(T0), T0)
    assert snap.reachable(T0 + 3.0)
    assert not snap.reachable(T0 + 3.1)
    fleet.advance(T0 + 5.0)
    assert "UNREACHABLE: nothing for 5.00 s" in render_text(snap, 120, 40)
    # A token appearing is news from the vehicle; one vanishing is not (losing the
    # router drops every token at once).
    fleet.liveliness(V1.health("gnss"), True, T0 + 6.0)
    assert snap.reachable(T0 + 6.0)
    fleet.liveliness(V1.health("gnss"), False, T0 + 10.0)
    assert not snap.reachable(T0 + 10.0) and snap.services_alive() == {"gnss": False}


def test_bad_payloads_are_counted_not_raised_and_other_vehicles_filtered():
    fleet = _fleet()
    fleet.ingest(V1.key(Signal.NAV_STATE), b'{"stamp": 1, "xte_m": "far"}', T0)
    fleet.ingest(V1.key(Signal.GNSS_FIX), b"not json", T0)
    fleet.ingest(KeySpace("v2").key(Signal.NAV_STATE), m.encode(_nav(T0, 1.0)), T0)
    fleet.ingest("other/key", b"{}", T0)
    snap = fleet.vehicles["v1"]
    assert dict(snap.decode_errors) == {"nav/state": 1, "gnss/fix": 1}
    assert snap.nav is None and list(fleet.vehicles) == ["v1"] and fleet.foreign == 1
    everyone = _fleet(only=None)
    for vid in ("b", "a"):
        _put(everyone, Signal.NAV_STATE, _nav(T0, 0.1), T0, KeySpace(vid))
    assert [s.vehicle for s in everyone.seen()] == ["b", "a"]  # order first seen


def test_service_lost_alarm_names_a_dead_service_and_once_completion():
    fleet = _fleet(settle_s=0.3, min_window_s=0.5)
    fleet.liveliness(V1.health("gnss"), True, T0)
    _put(fleet, Signal.SUPERVISOR_ALARM, _alarm(T0, "SERVICE_LOST:bridge-can", True, True), T0)
    snap = fleet.vehicles["v1"]
    assert snap.services_alive() == {"bridge-can": False, "gnss": True}
    _put(fleet, Signal.SUPERVISOR_MODE, _mode(T0, m.Mode.MANUAL), T0)
    _put(fleet, Signal.GNSS_FIX, _fix(T0), T0)
    assert not fleet.complete(T0 + 1.0)  # no nav/state yet
    _put(fleet, Signal.NAV_STATE, _nav(T0 + 0.1, 0.0), T0 + 0.1)
    assert not fleet.complete(T0 + 0.2)  # under the minimal window
    assert fleet.complete(T0 + 0.6)


def test_engage_outcomes():
    ok = engage_outcome(m.Mode.AUTO, [m.encode(m.EngageReply(accepted=True, reason="engaged", mode=m.Mode.AUTO))],
                        True, T0)
    assert ok.replied and ok.accepted and ok.text() == "engage accepted: engaged (mode auto)"
    refused = engage_outcome(m.Mode.AUTO, [m.encode(m.EngageReply(accepted=False, reason="refused: GNSS_STALE",
                                                                  mode=m.Mode.MANUAL))], True, T0)
    assert refused.text() == "engage refused: GNSS_STALE (mode manual)"
    denied = engage_outcome(m.Mode.MANUAL, [], True, T0)
    assert denied.probably_denied and "not permitted" in denied.text() and "disengage" in denied.text()
    nobody = engage_outcome(m.Mode.AUTO, [], False, T0)
    assert not nobody.probably_denied and "no supervisor answered" in nobody.text()
    assert engage_outcome(m.Mode.AUTO, [b"junk"], True, T0).text() == "engage refused: unreadable reply"


# -- rendering ---------------------------------------------------------------------------


def test_render_text_shows_mode_xte_health_and_map():
    fleet = _scripted()
    snap = fleet.vehicles["v1"]
    fleet.liveliness(V1.health("bridge-can"), False, T0 + 2.0)
    view = DashboardView(endpoint="tcp/127.0.0.1:7447", interactive=True, keys_enabled=True)
    text = render_text(snap, 120, 48, view=view)
    assert "vehicle v1" in text and "reachable" in text and "UNREACHABLE" not in text
    assert "AUTO" in text and "engaged by monitor@laptop" in text and "grant 200 ms" in text
    assert "xte +0.034 m" in text
    assert any(c in text for c in SPARK_LEVELS)
    assert "RTK_FIXED" in text and "14 sats" in text and "heading 2.0° (gnss)" in text
    assert "cmd +3.0°" in text and "meas +2.5°" in text and "torque 150 mV" in text and "temp 47 °C" in text
    assert f"{MARK_ALIVE} gnss" in text and f"{MARK_DEAD} bridge-can" in text
    assert "Services (4/5 alive)" in text
    assert "supervisor/mode" in text and "50.0 Hz" in text
    drawn = _panel(text, "Map")
    assert MAP_TRACK in drawn and MAP_PLAN in drawn and MAP_TURN in drawn and "^" in drawn and "1 col =" in drawn
    assert "[e] engage" in text and "[d] disengage" in text
    readonly = render_text(snap, 120, 48, view=DashboardView(interactive=True, keys_note="read-only"))
    assert "[e] engage" not in readonly and "engage keys off: read-only" in readonly


def test_render_fleet_table_and_nothing_seen():
    everyone = _fleet(only=None)
    for vid, xte in (("a", 0.1), ("b", -0.2)):
        _put(everyone, Signal.NAV_STATE, _nav(T0, xte), T0, KeySpace(vid))
    seen = everyone.seen()
    text = render_text(seen[0], 120, 48, fleet=seen)
    assert "Vehicles (2)" in text and "-0.200 m" in text and "+0.100 m" in text
    assert "waiting: no vehicle seen yet" in render_text(None, 100, 20)


def test_ascii_map_geometry():
    lines, scale = ascii_map([("row", [(0.0, 0.0), (10.0, 0.0)])], [(0.0, 0.0)], (10.0, 0.0), 90.0, 11, 3)
    assert len(lines) == 3 and all(len(line) == 11 for line in lines)
    middle = lines[1]
    assert middle == MAP_TRACK + MAP_PLAN * 9 + ">"  # west to east, vehicle heading east
    assert scale == pytest.approx(1.0)
    assert [heading_arrow(h) for h in (0.0, 90.0, 180.0, 270.0, 359.0)] == ["^", ">", "v", "<", "^"]
    empty, none = ascii_map([], [], None, None, 5, 2)
    assert empty == ["     ", "     "] and none is None


def test_sparkline_is_symmetric_about_zero():
    assert sparkline([-1.0, 0.0, 1.0], 10) == SPARK_LEVELS[0] + SPARK_LEVELS[4] + SPARK_LEVELS[-1]
    assert sparkline([0.0, 0.0], 10) == SPARK_LEVELS[4] * 2
    assert sparkline([1.0] * 50, 8) == SPARK_LEVELS[-1] * 8 and sparkline([], 8) == ""


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(points=st.lists(st.tuples(finite, finite), max_size=30), width=st.integers(1, 60),
       height=st.integers(1, 20), heading=st.none() | st.floats(0.0, 359.9))
def test_ascii_map_always_fills_its_grid(points, width, height, heading):
    lines, _ = ascii_map([("row", points)], points[:3], points[0] if points else None, heading, width, height)
    assert len(lines) == height and all(len(line) == width for line in lines)


@settings(max_examples=60, deadline=None)
@given(values=st.lists(finite, max_size=80), width=st.integers(1, 40))
def test_sparkline_length_and_alphabet(values, width):
    line = sparkline(values, width)
    assert len(line) == min(width, len(values)) and set(line) <= set(SPARK_LEVELS)


# -- the shell: bounded ingestion under a backlog, engage --------------------------------


async def test_a_backlog_is_skipped_and_the_newest_shown():
    bus = FakeBus(clock=lambda: T0)
    feed = Feed(bus, "v1", FeedParams(state_maxsize=8, ordered_maxsize=64))
    fleet = _fleet()
    mode_pub, nav_pub, alarm_pub = (bus.publisher(V1.key(s)) for s in
                                    (Signal.SUPERVISOR_MODE, Signal.NAV_STATE, Signal.SUPERVISOR_ALARM))
    for i in range(5000):  # a link that delivered seconds of data at once
        mode_pub.send(_mode(T0, seq=i))
        nav_pub.send(_nav(T0, i / 5000.0))
    for i in range(3):
        alarm_pub.send(_alarm(T0, f"CODE_{i}", True, True))
    await asyncio.sleep(0)  # FakeBus delivers through loop.call_soon, as Zenoh's callbacks do
    stats = feed.drain(fleet, T0)
    snap = fleet.vehicles["v1"]
    assert snap.mode.seq == 4999 and snap.nav.xte_m == pytest.approx(4999 / 5000.0)
    # One frame costs at most an inbox per key class: 8 + 8 taken, one decode per
    # state key, every alarm change applied in order.
    assert stats.samples == 8 + 8 + 3 and stats.decoded == 1 + 1 + 3
    assert stats.dropped == 2 * (5000 - 8) and feed.dropped_total == stats.dropped
    assert sorted(snap.alarms) == ["CODE_0", "CODE_1", "CODE_2"]
    assert feed.drain(fleet, T0) == type(stats)(0, 0, 0, 0)


async def test_liveliness_and_engage_through_the_fake_bus():
    bus = FakeBus(clock=lambda: T0)
    token = bus.liveliness_token(V1.health("supervisor"))
    feed = Feed(bus, "v1")
    fleet = _fleet()
    feed.drain(fleet, T0)
    assert fleet.vehicles["v1"].services_alive() == {"supervisor": True}
    requests = bus.queryable(V1.key(Signal.SUPERVISOR_ENGAGE))

    async def supervisor() -> None:
        req = await requests.get()
        ask = m.decode(req.payload, m.EngageRequest)
        assert ask.requester == "monitor@test"
        req.reply(m.encode(m.EngageReply(accepted=False, reason="refused: NAV_NOT_READY", mode=m.Mode.MANUAL)))

    answering = asyncio.ensure_future(supervisor())
    outcome = await request_mode(bus, "v1", m.Mode.AUTO, 1.0, True, "monitor@test")
    await answering
    assert outcome.replied and not outcome.accepted and outcome.reason == "refused: NAV_NOT_READY"
    silent = await request_mode(FakeBus(), "v1", m.Mode.MANUAL, 0.1, True, "monitor@test")
    assert silent.probably_denied
    token.undeclare()
    await asyncio.sleep(0)
    feed.drain(fleet, T0)
    assert fleet.vehicles["v1"].services_alive() == {"supervisor": False}


# -- real Zenoh: --once --json from a second process ----------------------------------


def _zenoh_client(endpoint: str):
    import zenoh

    doc = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
           "timestamping": {"enabled": True}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))


def _publish_vehicle(session, keys: KeySpace, i: int, t: float) -> int:
    """One 20 ms tick of a vehicle at full rate; returns the payload bytes sent."""
    msgs = [(Signal.SUPERVISOR_MODE, _mode(t, seq=i)),
            (Signal.STEER_STATUS, m.SteerStatus(stamp=t, mode=m.Mode.AUTO, wheel_angle_deg=1.25, torque_mv=120.5,
                                                motor_current_a=2.25, board_temp_c=41.5, supply_v=12.5, counter=i % 256)),
            (Signal.STEER_COMMAND, m.SteerCommand(stamp=t, kind=m.VehicleKind.WHEELED, mode=m.Mode.AUTO,
                                                  target_angle_deg=1.5, rate_radps=0.5, seq=i))]
    if i % 5 == 0:  # the receiver rate, 10 Hz
        msgs += [(Signal.NAV_STATE, _nav(t, 0.021)), (Signal.GNSS_FIX, _fix(t, quality=4, east=1.0, north=2.0 + i * 0.01))]
    if i % 2 == 0:
        msgs.append((Signal.COMPASS_ATTITUDE, m.CompassAttitude(stamp=t, heading_deg=91.5, pitch_deg=1.0,
                                                                roll_deg=0.5, source="tcm")))
    sent = 0
    for signal, msg in msgs:
        payload = m.encode(msg)
        session.put(keys.key(signal), payload)
        sent += len(payload)
    return sent


@pytest.mark.integration
def test_once_json_reports_a_vehicle_publishing_at_full_rate(router_endpoint, processes):
    session = _zenoh_client(router_endpoint)
    try:
        tokens = [session.liveliness().declare_token(V1.health(s)) for s in ("gnss", "navigator", "supervisor")]
        proc = processes.rowpilot("monitor", "--once", "--json", "--vehicle", "v1", "--connect", router_endpoint,
                                  "--timeout", "10", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        i = 0
        while True:  # 50 Hz until the monitor has printed its snapshot and exited
            _publish_vehicle(session, V1, i, time.time())
            i += 1
            try:
                proc.wait(timeout=0.02)
                break
            except subprocess.TimeoutExpired:
                assert i < 50 * 30, "monitor did not finish"
        out, err = proc.communicate()
        assert proc.returncode == 0, err.decode()
        doc = json.loads(out)
        assert doc["vehicle"] == "v1" and doc["reachable"] is True
        assert doc["mode"] == "auto" and doc["xte_m"] == pytest.approx(0.021)
        assert doc["gnss_quality"] == 4 and doc["alarms"] == {}
        assert doc["services"] == {"gnss": True, "navigator": True, "supervisor": True}
        assert doc["rates_hz"]["supervisor/mode"] > 20.0
        assert doc["lag_s"] < 0.2
        for token in tokens:
            token.undeclare()
    finally:
        session.close()


@pytest.mark.integration
def test_once_exits_1_when_nothing_arrives(router_endpoint, processes):
    started = time.monotonic()
    proc = processes.rowpilot("monitor", "--once", "--json", "--vehicle", "v1", "--connect", router_endpoint,
                              "--timeout", "1", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1 and out == b""
    assert b"vehicle v1 unreachable: nothing received within 1 s" in err
    assert time.monotonic() - started < 1.0 + 10.0  # the timeout plus interpreter start-up


# -- a throttled link: a byte-rate-limited TCP proxy on loopback ---------------------------


class ThrottledProxy:
    """Forwards a loopback TCP port to another, limiting router -> client to
    ``rate_bps`` bytes per second with small buffers (a slow radio link).

    It runs its own event loop on its own thread, as a network would: Zenoh's
    session opening blocks the caller's thread until the handshake is through.
    """

    CHUNK = 512

    def __init__(self, upstream_port: int, rate_bps: float) -> None:
        self.upstream_port = upstream_port
        self.rate_bps = rate_bps
        self.port = 0
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self) -> "ThrottledProxy":
        self._thread.start()
        assert self._ready.wait(10.0), "proxy did not start"
        return self

    def __exit__(self, *exc) -> None:
        assert self._loop is not None and self._stop is not None
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)

    async def _main(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        tasks: set[asyncio.Task] = set()

        async def handle(client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.setblocking(False)
            await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", self.upstream_port))
            up_r, up_w = await asyncio.open_connection(sock=sock, limit=self.CHUNK)
            client_w.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
            for task in (asyncio.ensure_future(self._pump(up_r, client_w, self.rate_bps)),
                         asyncio.ensure_future(self._pump(client_r, up_w, None))):
                tasks.add(task)
                task.add_done_callback(tasks.discard)

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stop.wait()
        server.close()
        for task in list(tasks):
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, rate: float | None) -> None:
        budget, last = 0.0, time.monotonic()
        try:
            while data := await reader.read(self.CHUNK):
                while rate is not None:  # token bucket, 50 ms of burst at most
                    now = time.monotonic()
                    budget, last = min(rate * 0.05, budget + (now - last) * rate), now
                    if budget >= len(data):
                        budget -= len(data)
                        break
                    await asyncio.sleep((len(data) - budget) / rate)
                writer.write(data)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()


def _remote_router(endpoint: str, freq_hz: float):
    """A vehicle router configured as docs/monitor.md recommends for remote links:
    egress downsampling of the 50 Hz streams (here on ``lo``, the only interface)."""
    import zenoh

    rules = [{"key_expr": f"rowpilot/*/{s.path}", "freq": freq_hz}
             for s in (Signal.SUPERVISOR_MODE, Signal.STEER_STATUS, Signal.STEER_COMMAND, Signal.COMPASS_ATTITUDE)]
    doc = {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}},
           "timestamping": {"enabled": True},
           "downsampling": [{"id": "remote", "interfaces": ["lo"], "link_protocols": ["tcp"], "flows": ["egress"],
                             "messages": ["put"], "rules": rules}]}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))


@pytest.mark.integration
async def test_monitor_stays_current_over_a_throttled_link():
    rate_bps = 20_000.0
    port = free_port()
    router = _remote_router(f"tcp/127.0.0.1:{port}", 10.0)
    publisher = _zenoh_client(f"tcp/127.0.0.1:{port}")
    stop = threading.Event()
    sent = [0, 1.0]  # payload bytes, seconds

    def publish() -> None:
        start, i = time.time(), 0
        while not stop.wait(max(0.0, start + i * 0.02 - time.time())):
            sent[0] += _publish_vehicle(publisher, V1, i, time.time())
            i += 1
            sent[1] = time.time() - start

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        with ThrottledProxy(port, rate_bps) as proxy:
            bus = await asyncio.wait_for(
                ZenohBus.connect(ZenohSettings(connect=(f"tcp/127.0.0.1:{proxy.port}",))), 10.0)
            try:
                feed, fleet = Feed(bus, "v1"), Fleet(MonitorParams(), time.monotonic(), "v1")
                lags, start = [], time.monotonic()
                while time.monotonic() - start < 3.0:  # the dashboard's frame loop, at 10 Hz
                    now = time.monotonic()  # the receipt stamps' clock
                    feed.drain(fleet, now)
                    if now - start > 1.0 and fleet.vehicles["v1"].mode is not None:
                        lags.append(fleet.vehicles["v1"].lag_s(now))
                    await asyncio.sleep(0.1)
            finally:
                bus.close()
        snap = fleet.vehicles["v1"]
        # The vehicle really produces more than the link carries ...
        assert sent[0] / sent[1] > 1.5 * rate_bps
        # ... yet what is shown is at most 200 ms old, all along.
        assert len(lags) >= 15 and max(lags) < 0.2, lags
        assert snap.rate_hz("supervisor/mode") == pytest.approx(10.0, abs=3.0)
        assert snap.nav is not None and snap.fix is not None
    finally:
        stop.set()
        thread.join()
        publisher.close()
        router.close()
