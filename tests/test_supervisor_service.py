"""The supervisor shell on the in-process bus: engage via the queryable, trips
published at once, the grant refreshed at 50 Hz, the log written first."""

import asyncio
import json
import time

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import Mode, VehicleKind
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config
from rowpilot.services.runtime.service import serve
from rowpilot.services.supervisor import main as sup_main

KEYS = KeySpace("sv1")
SERVICES = ("gnss", "navigator", "steering", "bridge-can")


async def _feeder(bus: FakeBus, torque: dict, stop: asyncio.Event):
    pubs = {s: bus.publisher(KEYS.key(s)) for s in (Signal.GNSS_FIX, Signal.GNSS_HEADING, Signal.NAV_STATE,
                                                    Signal.NAV_STEER_REQUEST, Signal.STEER_STATUS)}
    counter = 0
    while not stop.is_set():
        now = time.time()
        pubs[Signal.GNSS_FIX].send(m.GnssFix(stamp=now, lat_deg=40, lon_deg=116, alt_m=0, quality=4, sats=12,
                                             speed_mps=1.0, east_m=0.0, north_m=0.0))
        pubs[Signal.GNSS_HEADING].send(m.GnssHeading(stamp=now, heading_deg=10.0, quality=4))
        pubs[Signal.NAV_STATE].send(m.NavState(stamp=now, xte_m=0.01, heading_error_deg=0.1, segment=0,
                                               progress=0.1, done=False, ready=True, segment_kind="row", row=0))
        pubs[Signal.NAV_STEER_REQUEST].send(m.SteerRequest(stamp=now, angle_deg=0.0, rate_radps=0.3))
        counter = (counter + 1) % 16
        pubs[Signal.STEER_STATUS].send(m.SteerStatus(stamp=now, mode=torque.get("ecu_mode", Mode.MANUAL),
                                                     wheel_angle_deg=0.0, torque_mv=torque["mv"],
                                                     motor_current_a=1.0, board_temp_c=30, supply_v=12.5,
                                                     clutch_closed=False, counter=counter))
        await asyncio.sleep(0.02)


async def _ask(bus, mode):
    async with asyncio.timeout(5):
        while True:  # until the supervisor's queryable exists
            replies = await bus.query(KEYS.key(Signal.SUPERVISOR_ENGAGE),
                                      m.encode(m.EngageRequest(mode=mode, requester="test")))
            if replies:
                return m.decode(replies[0], m.EngageReply)
            await asyncio.sleep(0.01)


async def test_engage_trip_and_log(tmp_path):
    cfg = default_vehicle_config("sv1", VehicleKind.WHEELED)
    bus = FakeBus()
    stop = asyncio.Event()
    feed_stop = asyncio.Event()
    log_file = tmp_path / "events.jsonl"
    tokens = [bus.liveliness_token(KEYS.health(s)) for s in SERVICES]

    async def entry(ctx):
        await sup_main.main(ctx, log_file)

    task = asyncio.create_task(serve("supervisor", cfg, entry, bus=bus, stop=stop))
    modes = bus.subscribe(KEYS.key(Signal.SUPERVISOR_MODE), maxsize=10000)
    alarms = bus.subscribe(KEYS.key(Signal.SUPERVISOR_ALARM), maxsize=100)
    torque = {"mv": 50.0}
    feeder = asyncio.create_task(_feeder(bus, torque, feed_stop))
    try:
        # refused while inputs are missing, then accepted once everything is fresh
        async with asyncio.timeout(10):
            while True:
                reply = await _ask(bus, Mode.AUTO)
                if reply.accepted:
                    break
                await asyncio.sleep(0.1)
        torque["ecu_mode"] = Mode.AUTO
        async with asyncio.timeout(5):
            while True:
                msg = m.decode((await modes.get()).payload, m.SupervisorMode)
                if msg.mode is Mode.AUTO:
                    break
        assert msg.grant_until is not None and 0 < msg.grant_until - msg.stamp <= 0.2 + 1e-6
        # the grant is refreshed at ~50 Hz
        stamps = [m.decode((await modes.get()).payload, m.SupervisorMode).stamp for _ in range(20)]
        assert 0.25 < stamps[-1] - stamps[0] < 0.6
        # driver torque beyond 800 mV: manual, with a latched alarm
        torque["mv"] = 950.0
        async with asyncio.timeout(5):
            while m.decode((await modes.get()).payload, m.SupervisorMode).mode is Mode.AUTO:
                pass
        seen = []
        while (s := alarms.get_nowait()) is not None:
            seen.append(m.decode(s.payload, m.SupervisorAlarm))
        assert any(a.code == "TORQUE_OVERRIDE" and a.active and a.latched for a in seen), seen
        # a new request is needed, and refused while the cause persists
        assert not (await _ask(bus, Mode.AUTO)).accepted
    finally:
        feed_stop.set()
        await feeder
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
    lines = [json.loads(line) for line in log_file.read_text().splitlines()]
    kinds = [line["kind"] for line in lines]
    assert kinds[0] == "start" and kinds[-1] == "shutdown"
    assert "mode" in " ".join(kinds) and any("alarm" in k for k in kinds)
