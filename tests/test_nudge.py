"""Nudge and return: the supervisor's checks, the navigator's shift of the whole mission, the mission
file, nav/state, and both shells on the in-process bus."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import Mode, LineShift, NudgeAction, NudgeRequest, VehicleKind
from rowpilot.services.navigator import main as nav_main
from rowpilot.services.navigator.controllers import VehicleModel, make_controller
from rowpilot.services.navigator.core import Navigator, NavigatorNode, NavigatorParams
from rowpilot.services.navigator.mission import load_mission, mission_from_json, mission_from_plan, mission_to_json, save_mission
from rowpilot.services.navigator.nudge import Nudge, apply_nudge, translate_path
from rowpilot.services.navigator.plans import PlanParams, Side, plan_field
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import AntennaConfig, default_vehicle_config, replace_section
from rowpilot.services.runtime.service import serve
from rowpilot.services.supervisor.nudge import NudgeGate, NudgeLimits

KEYS = KeySpace("nu1")


def _plan():
    return plan_field(PlanParams(a_east_m=0, a_north_m=0, b_east_m=0, b_north_m=30, row_spacing_m=5, row_count=2,
                                 side=Side.RIGHT, vehicle_kind=VehicleKind.TRACKED))


# -- the supervisor's checks -----------------------------------------------------------------------


def test_gate_limits():
    gate = NudgeGate(NudgeLimits(max_step_m=0.5, max_total_m=0.8, max_step_in_auto_m=0.15))
    ok, nudge = gate.request(NudgeRequest(offset_m=0.1, requester="cab"), Mode.AUTO, 1.0)
    assert ok.accepted and nudge.offset_m == 0.1 and nudge.total_m == pytest.approx(0.1) and nudge.requester == "cab"
    for offset, mode, why in [(0.2, Mode.AUTO, "half the safe distance"), (0.6, Mode.MANUAL, "limit of one nudge"),
                              (math.nan, Mode.MANUAL, "finite"), (0.0, Mode.MANUAL, "non-zero")]:
        reply, nudge = gate.request(NudgeRequest(offset_m=offset), mode, 2.0)
        assert not reply.accepted and nudge is None and why in reply.reason
    assert gate.request(NudgeRequest(offset_m=0.5), Mode.MANUAL, 3.0)[0].accepted  # total 0.6
    reply, _ = gate.request(NudgeRequest(offset_m=0.3), Mode.MANUAL, 4.0)
    assert not reply.accepted and "return first" in reply.reason
    reply, _ = gate.request(NudgeRequest(action=NudgeAction.RETURN), Mode.AUTO, 5.0)
    assert not reply.accepted and "in auto" in reply.reason  # a 0.6 m jump under way
    reply, nudge = gate.request(NudgeRequest(action=NudgeAction.RETURN), Mode.MANUAL, 6.0)
    assert reply.accepted and nudge.offset_m == pytest.approx(-0.6) and gate.total_m == 0.0


@given(st.lists(st.tuples(st.floats(-1, 1), st.sampled_from([Mode.AUTO, Mode.MANUAL])), max_size=30))
def test_gate_never_lets_the_line_wander_beyond_its_limits(asks):
    lim = NudgeLimits()
    gate = NudgeGate(lim)
    for offset, mode in asks:
        reply, nudge = gate.request(NudgeRequest(offset_m=offset), mode, 0.0)
        assert abs(gate.total_m) <= lim.max_total_m + 1e-9
        if nudge is not None:
            assert abs(nudge.offset_m) <= (lim.max_step_in_auto_m if mode is Mode.AUTO else lim.max_step_m) + 1e-9


# -- the navigator --------------------------------------------------------------------------------


def test_shift_is_sideways_of_the_active_line_and_moves_the_whole_mission():
    north = apply_nudge(Nudge(), LineShift(stamp=0, action=NudgeAction.SHIFT, offset_m=0.2), math.pi / 2)
    assert north.east_m == pytest.approx(-0.2) and north.north_m == pytest.approx(0.0, abs=1e-12)  # left of north
    back = apply_nudge(north, LineShift(stamp=0, action=NudgeAction.SHIFT, offset_m=0.2), -math.pi / 2)
    assert back.east_m == pytest.approx(0.0, abs=1e-12)  # the same shift seen from the other direction
    assert apply_nudge(north, LineShift(stamp=0, action=NudgeAction.RETURN), 0.0) == Nudge()
    path = _plan().path
    moved = translate_path(path, Nudge(1.0, -2.0))
    for a, b in zip(path.segments, moved.segments):
        assert b.start[0] == pytest.approx(a.start[0] + 1.0) and b.end[1] == pytest.approx(a.end[1] - 2.0)
        assert b.length_m == pytest.approx(a.length_m)


def _fix(e, n, q=4):
    return m.GnssFix(stamp=0.0, lat_deg=40, lon_deg=116, alt_m=0, quality=q, sats=12, east_m=e, north_m=n,
                     speed_mps=0.5)


def test_node_applies_a_nudge_and_nav_state_shows_it():
    cfg = default_vehicle_config("nu1", VehicleKind.TRACKED)
    nav = Navigator(NavigatorParams.from_config(cfg), make_controller("rowpilot", VehicleKind.TRACKED),
                    VehicleKind.TRACKED)
    node = NavigatorNode(nav, _plan().path, "m", AntennaConfig(height_m=0.0))
    node.start(0.0)
    node.on_heading(m.GnssHeading(stamp=0.0, heading_deg=0.0, quality=4), 0.0)
    before = node.on_fix(_fix(0.0, 10.0), 0.0, 0.0).state
    assert before.xte_m == pytest.approx(0.0, abs=1e-9) and before.nudge_east_m == 0.0
    node.on_nudge(LineShift(stamp=0.1, action=NudgeAction.SHIFT, offset_m=0.1), 0.1)
    node.on_heading(m.GnssHeading(stamp=0.2, heading_deg=0.0, quality=4), 0.2)
    after = node.on_fix(_fix(0.0, 10.1), 0.2, 0.2).state
    assert after.xte_m == pytest.approx(-0.1, abs=1e-9)  # the line moved 0.1 m left: the vehicle is right of it
    assert after.nudge_east_m == pytest.approx(-0.1) and after.segment == before.segment
    node.on_nudge(LineShift(stamp=0.3, action=NudgeAction.RETURN), 0.3)
    node.on_heading(m.GnssHeading(stamp=0.4, heading_deg=0.0, quality=4), 0.4)
    assert node.on_fix(_fix(0.0, 10.2), 0.4, 0.4).state.xte_m == pytest.approx(0.0, abs=1e-9)


def test_mission_file_keeps_the_nudge(tmp_path):
    mission = mission_from_plan(_plan(), "t")
    doc = mission_to_json(mission)
    assert b'"nudge": null' in doc  # an un-nudged mission: no shift
    import dataclasses

    nudged = dataclasses.replace(mission, nudge_east_m=-0.12, nudge_north_m=0.03)
    save_mission(nudged, tmp_path / "m.json")
    back = load_mission(tmp_path / "m.json")
    assert (back.nudge_east_m, back.nudge_north_m) == (-0.12, 0.03)
    assert back.path == mission.path  # the segments stay as planned
    with pytest.raises(Exception, match="nudge"):
        mission_from_json(doc.replace(b'"nudge": null', b'"nudge": {"east_m": 50.0, "north_m": 0.0}'), "x.json")


# -- the shells -----------------------------------------------------------------------------------


async def test_supervisor_answers_nudges_and_passes_them_to_the_navigator(tmp_path):
    from rowpilot.services.supervisor import main as sup_main

    cfg = default_vehicle_config("nu1", VehicleKind.TRACKED)
    cfg = replace_section(cfg, security=replace_section(cfg.security, grant_key_file=str(tmp_path / "grant.key")))
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("supervisor", cfg, lambda ctx: sup_main.main(ctx, tmp_path / "events.jsonl"),
                                     bus=bus, stop=stop))
    nudges = bus.subscribe(KEYS.key(Signal.SUPERVISOR_LINE_SHIFT), maxsize=10)
    try:
        replies = []
        for ask in (NudgeRequest(offset_m=0.05, requester="cab"), NudgeRequest(offset_m=0.9),
                    NudgeRequest(action=NudgeAction.RETURN)):
            for _ in range(50):
                got = await bus.query(KEYS.key(Signal.SUPERVISOR_NUDGE), m.encode(ask), timeout_s=0.5)
                if got:
                    break
                await asyncio.sleep(0.05)
            replies.append(m.decode(got[0], m.NudgeReply))
        assert [r.accepted for r in replies] == [True, False, True]
        first = m.decode((await asyncio.wait_for(nudges.get(), 5)).payload, LineShift)
        second = m.decode((await asyncio.wait_for(nudges.get(), 5)).payload, LineShift)
        assert (first.action, first.offset_m, first.requester) == (NudgeAction.SHIFT, 0.05, "cab")
        assert second.action is NudgeAction.RETURN and second.offset_m == pytest.approx(-0.05)
        bad = await bus.query(KEYS.key(Signal.SUPERVISOR_NUDGE), b'{"offset_m": "far"}', timeout_s=1.0)
        assert not m.decode(bad[0], m.NudgeReply).accepted
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0


async def test_navigator_shell_applies_stores_and_shows_a_nudge(tmp_path):
    cfg = default_vehicle_config("nu1", VehicleKind.TRACKED)
    file = tmp_path / "mission.json"
    mission = mission_from_plan(_plan(), "t")
    save_mission(mission, file)
    cfg = replace_section(cfg, navigator=replace_section(cfg.navigator, mission=str(file)))
    controller = make_controller("rowpilot", VehicleKind.TRACKED, VehicleModel.from_config(cfg))
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("navigator", cfg, lambda ctx: nav_main.main(ctx, mission, controller),
                                     bus=bus, stop=stop))
    events = bus.subscribe(KEYS.key(Signal.NAV_EVENTS), maxsize=100)
    states = bus.subscribe(KEYS.key(Signal.NAV_STATE), maxsize=100)
    try:
        await asyncio.wait_for(events.get(), 5)
        bus.publisher(KEYS.key(Signal.SUPERVISOR_LINE_SHIFT)).send(LineShift(stamp=time.time(), action=NudgeAction.SHIFT,
                                                                offset_m=0.2, total_m=0.2))
        for _ in range(100):
            if load_mission(file).nudge_east_m != 0.0:
                break
            await asyncio.sleep(0.02)
        stored = load_mission(file)
        assert stored.nudge_east_m == pytest.approx(-0.2) and stored.path == mission.path
        now = time.time()
        bus.publisher(KEYS.key(Signal.GNSS_HEADING)).send(m.GnssHeading(stamp=now, heading_deg=0.0, quality=4))
        await asyncio.sleep(0.01)
        bus.publisher(KEYS.key(Signal.GNSS_FIX)).send(_fix(0.0, 5.0))
        state = m.decode((await asyncio.wait_for(states.get(), 5)).payload, m.NavState)
        assert state.nudge_east_m == pytest.approx(-0.2)
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0


def test_nudge_command_arguments():
    from rowpilot.services.runtime.errors import ConfigError
    from rowpilot.services.supervisor.nudge_cli import parse_request

    assert parse_request("0.05", "me") == NudgeRequest(offset_m=0.05, requester="me")
    assert parse_request("Return", "me").action is NudgeAction.RETURN
    for bad in ("left", "nan", "0"):
        with pytest.raises(ConfigError):
            parse_request(bad, "me")


@pytest.mark.integration
def test_nudge_command_through_a_real_supervisor(router_endpoint, processes, tmp_path):
    import json as _json
    import subprocess
    import sys

    key = tmp_path / "grant.key"
    cfg = tmp_path / "v.toml"
    cfg.write_text(f'[vehicle]\nid = "nu2"\nkind = "tracked"\n\n[zenoh]\nmode = "client"\nconnect = ["{router_endpoint}"]\n'
                   f'\n[security]\ngrant_key_file = "{key}"\n\n[supervisor]\nevent_log = "{tmp_path / "ev.jsonl"}"\n')
    processes.rowpilot("supervisor", "--config", str(cfg))
    for _ in range(40):
        proc = subprocess.run([sys.executable, "-m", "rowpilot", "nudge", "0.05", "--config", str(cfg),
                               "--timeout", "1"], capture_output=True, text=True, timeout=60)
        if proc.returncode == 0:
            break
    assert proc.returncode == 0, proc.stderr
    assert _json.loads(proc.stdout) == {"accepted": True, "reason": "line shifted +0.050 m", "total_m": 0.05}
    proc = subprocess.run([sys.executable, "-m", "rowpilot", "nudge", "0.9", "--config", str(cfg), "--timeout", "2"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "limit of one nudge" in proc.stdout
