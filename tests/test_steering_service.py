"""The steering service shell on the in-process bus: 50 Hz commands, staleness,
actuator fault -> manual."""

import asyncio
import time

import pytest

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.messages import Mode, ValveDirection, VehicleKind
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config
from rowpilot.services.runtime.service import serve
from rowpilot.services.steering import main as steering_main
from rowpilot.services.steering.core import wheeled_params_from_config, wheeled_setpoint

KEYS = KeySpace("st1")


async def _collect(bus, key, n, timeout=5.0):
    inbox = bus.subscribe(key, maxsize=1000)
    out = []
    async with asyncio.timeout(timeout):
        while len(out) < n:
            out.append(m.decode((await inbox.get()).payload, m.SteerCommand))
    return out


async def test_wheeled_commands_follow_requests_and_go_stale():
    cfg = default_vehicle_config("st1", VehicleKind.WHEELED)
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("steering", cfg, steering_main.main, bus=bus, stop=stop))
    try:
        req_pub = bus.publisher(KEYS.key(Signal.NAV_STEER_REQUEST))
        inbox = bus.subscribe(KEYS.key(Signal.STEER_COMMAND), maxsize=1000)
        first = m.decode((await asyncio.wait_for(inbox.get(), 5)).payload, m.SteerCommand)
        assert first.mode is Mode.MANUAL  # no request yet
        req_pub.send(m.SteerRequest(stamp=time.time(), angle_deg=10.0, rate_radps=0.576))
        expected = wheeled_setpoint(wheeled_params_from_config(cfg), 10.0, 0.576)
        t0 = time.monotonic()
        cmds = []
        async with asyncio.timeout(5):
            while not cmds or cmds[-1].mode is not Mode.AUTO:
                cmds.append(m.decode((await inbox.get()).payload, m.SteerCommand))
        auto = cmds[-1]
        assert auto.target_angle_deg == pytest.approx(expected.ecu_target_deg)
        assert 0 < auto.target_angle_deg < 10.0  # the right wheel is the outer wheel in a left turn
        assert auto.rate_radps == pytest.approx(0.576)
        # 50 Hz: 25 commands take about half a second
        stamps = [m.decode((await asyncio.wait_for(inbox.get(), 2)).payload, m.SteerCommand).stamp
                  for _ in range(25)]
        assert 0.4 < stamps[-1] - stamps[0] < 0.7
        # no new request: manual after request_timeout_s (0.5 s)
        async with asyncio.timeout(5):
            while m.decode((await inbox.get()).payload, m.SteerCommand).mode is Mode.AUTO:
                pass
        assert time.monotonic() - t0 > 0.45
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0


async def test_wheeled_stuck_actuator_is_a_fault_and_manual():
    cfg = default_vehicle_config("st1", VehicleKind.WHEELED)
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("steering", cfg, steering_main.main, bus=bus, stop=stop))
    try:
        req_pub = bus.publisher(KEYS.key(Signal.NAV_STEER_REQUEST))
        st_pub = bus.publisher(KEYS.key(Signal.STEER_STATUS))
        inbox = bus.subscribe(KEYS.key(Signal.STEER_COMMAND), maxsize=1000)
        faulted = None
        async with asyncio.timeout(10):
            while faulted is None:
                now = time.time()
                req_pub.send(m.SteerRequest(stamp=now, angle_deg=15.0, rate_radps=0.576))
                # the ECU says auto but the wheel never moves from 0
                st_pub.send(m.SteerStatus(stamp=now, mode=Mode.AUTO, wheel_angle_deg=0.0))
                await asyncio.sleep(0.02)
                while (s := inbox.get_nowait()) is not None:
                    cmd = m.decode(s.payload, m.SteerCommand)
                    if cmd.faults:
                        faulted = cmd
        assert "actuator_stuck" in faulted.faults and faulted.mode is Mode.MANUAL
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0


async def test_tracked_heading_loop_drives_valves():
    cfg = default_vehicle_config("st1", VehicleKind.TRACKED)
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("steering", cfg, steering_main.main, bus=bus, stop=stop))
    try:
        req_pub = bus.publisher(KEYS.key(Signal.NAV_STEER_REQUEST))
        att_pub = bus.publisher(KEYS.key(Signal.COMPASS_ATTITUDE))
        inbox = bus.subscribe(KEYS.key(Signal.STEER_COMMAND), maxsize=1000)
        got = None
        async with asyncio.timeout(5):
            while got is None:
                now = time.time()
                req_pub.send(m.SteerRequest(stamp=now, angle_deg=8.0, rate_radps=0.3))  # 8 deg to the left
                att_pub.send(m.CompassAttitude(stamp=now, heading_deg=100.0, pitch_deg=0.0, roll_deg=0.0))
                await asyncio.sleep(0.05)
                while (s := inbox.get_nowait()) is not None:
                    cmd = m.decode(s.payload, m.SteerCommand)
                    if cmd.mode is Mode.AUTO:
                        got = cmd
        assert got.kind is VehicleKind.TRACKED
        assert got.valve_direction is ValveDirection.LEFT and got.valve_flow_pct > 15.0
        assert got.target_heading_deg == pytest.approx(92.0)
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
