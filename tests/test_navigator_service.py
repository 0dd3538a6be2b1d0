"""The navigator shell on the in-process bus: requests from fixes, refusals, and
resuming mid-mission after a restart."""

import asyncio
import time

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.navigator import main as nav_main
from rowpilot.services.navigator.controllers import VehicleModel, make_controller
from rowpilot.services.navigator.mission import mission_from_plan
from rowpilot.services.navigator.plans import PlanParams, Side, plan_field
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config
from rowpilot.services.runtime.service import serve

KEYS = KeySpace("nv1")


def _mission():
    plan = plan_field(PlanParams(a_east_m=0, a_north_m=0, b_east_m=0, b_north_m=30, row_spacing_m=5, row_count=2,
                                 side=Side.RIGHT, vehicle_kind=VehicleKind.TRACKED))
    return mission_from_plan(plan, "t")


async def _states_after_fixes(east, north, heading, quality=4, n=5):
    cfg = default_vehicle_config("nv1", VehicleKind.TRACKED)
    mission = _mission()
    controller = make_controller("rowpilot", VehicleKind.TRACKED, VehicleModel.from_config(cfg))
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("navigator", cfg, lambda ctx: nav_main.main(ctx, mission, controller),
                                     bus=bus, stop=stop))
    events = bus.subscribe(KEYS.key(Signal.NAV_EVENTS), maxsize=100)
    states = bus.subscribe(KEYS.key(Signal.NAV_STATE), maxsize=100)
    requests = bus.subscribe(KEYS.key(Signal.NAV_STEER_REQUEST), maxsize=100)
    fix_pub = bus.publisher(KEYS.key(Signal.GNSS_FIX))
    head_pub = bus.publisher(KEYS.key(Signal.GNSS_HEADING))
    out = []
    try:
        # mission_loaded is published after the service has subscribed to its inputs
        await asyncio.wait_for(events.get(), 5)
        for k in range(n):
            now = time.time()
            head_pub.send(m.GnssHeading(stamp=now, heading_deg=heading, quality=4))
            await asyncio.sleep(0.01)
            fix_pub.send(m.GnssFix(stamp=now, lat_deg=40, lon_deg=116, alt_m=0, quality=quality, sats=12,
                                   east_m=east, north_m=north - 0.05 * k if heading == 180.0 else north + 0.05 * k,
                                   speed_mps=0.5))
            out.append(m.decode((await asyncio.wait_for(states.get(), 5)).payload, m.NavState))
        got_request = requests.get_nowait() is not None
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
    return out, got_request, mission


async def test_tracks_row_zero_from_the_start():
    states, got_request, _ = await _states_after_fixes(0.1, 2.0, 0.0)
    assert states[-1].ready and states[-1].segment == 0 and states[-1].row == 0
    assert states[-1].xte_m == pytest.approx(-0.1, abs=0.02)  # right of the line
    assert got_request


async def test_restarted_mid_field_resumes_on_the_current_row():
    states, got_request, mission = await _states_after_fixes(5.05, 15.0, 180.0)
    second_row = next(i for i, s in enumerate(mission.path.segments) if s.row == 1 and s.kind.value == "row")
    assert states[-1].ready and states[-1].segment == second_row and states[-1].row == 1
    assert abs(states[-1].xte_m) < 0.1


async def test_refuses_float_at_start_and_says_why():
    states, got_request, _ = await _states_after_fixes(0.1, 2.0, 0.0, quality=5)
    assert not states[-1].ready and "RTK" in states[-1].reason
    assert not got_request
