"""The steering service's curvature path for ISOBUS tractors (services/steering/core.py
CurvatureSteering) and the [isobus] / [curvature] config sections."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.messages import Mode, SteerRequest, SteerStatus, VehicleKind
from rowpilot.protocol.steering_gate import command_problem
from rowpilot.services.runtime.config import default_vehicle_config, vehicle_config_from_dict
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.steering.core import (
    CurvatureSteering,
    CurvatureSteeringParams,
    bicycle_deg_from_curvature,
    curvature_from_bicycle_deg,
    curvature_params_from_config,
)

T0 = 1000.0
PARAMS = CurvatureSteeringParams(wheelbase_m=2.8, max_curvature_1pm=0.2, curvature_rate_1pms=0.15,
                                 request_timeout_s=0.5)


def request(angle_deg: float) -> SteerRequest:
    return SteerRequest(stamp=T0, angle_deg=angle_deg, rate_radps=0.3)


def test_bicycle_angle_to_curvature_and_back():
    assert curvature_from_bicycle_deg(0.0, 2.8) == 0.0
    # 20 m radius left: tan(d) = L / R
    d = math.degrees(math.atan(2.8 / 20.0))
    assert curvature_from_bicycle_deg(d, 2.8) == pytest.approx(0.05)
    assert curvature_from_bicycle_deg(-d, 2.8) == pytest.approx(-0.05)  # right is negative
    assert bicycle_deg_from_curvature(0.05, 2.8) == pytest.approx(d)


def test_left_request_gives_a_positive_curvature_command_at_the_rate_limit():
    steering = CurvatureSteering(PARAMS)
    d = math.degrees(math.atan(2.8 * 0.1))  # 0.1 1/m left
    steering.on_request(request(d), T0)
    cmd = steering.command(T0)
    assert cmd.kind is VehicleKind.ISOBUS and cmd.mode is Mode.AUTO and cmd.curvature_1pm == 0.0
    now = T0
    for _ in range(25):  # 0.5 s at 50 Hz: 0.075 1/m at 0.15 1/m/s
        now += 0.02
        steering.on_request(request(d), now)
        cmd = steering.command(now)
    assert cmd.curvature_1pm == pytest.approx(0.075, abs=1e-9)
    for _ in range(50):
        now += 0.02
        steering.on_request(request(d), now)
        cmd = steering.command(now)
    assert cmd.curvature_1pm == pytest.approx(0.1)
    assert cmd.target_angle_deg == pytest.approx(d)
    assert command_problem(cmd) is None


def test_beyond_the_tractor_limit_is_clamped():
    steering = CurvatureSteering(PARAMS)
    assert steering.on_request(request(60.0), T0) == 0.2 and steering.clamped
    assert steering.on_request(request(-60.0), T0) == -0.2
    assert not (steering.on_request(request(1.0), T0) and steering.clamped)


def test_stale_request_asks_for_manual_and_holds():
    steering = CurvatureSteering(PARAMS)
    steering.on_request(request(5.0), T0)
    now = T0
    for _ in range(10):
        now += 0.02
        held = steering.command(now).curvature_1pm
    cmd = steering.command(T0 + 0.6)
    assert cmd.mode is Mode.MANUAL and cmd.curvature_1pm == held


def test_bumpless_start_from_the_machines_curvature():
    steering = CurvatureSteering(PARAMS)
    steering.on_status(SteerStatus(stamp=T0, mode=Mode.MANUAL, curvature_1pm=-0.04))
    steering.on_request(request(0.0), T0)
    assert steering.command(T0).curvature_1pm == -0.04
    steering.on_status(SteerStatus(stamp=T0, mode=Mode.AUTO, curvature_1pm=-0.03))  # steering now: ours rules
    cmd = steering.command(T0 + 0.02)
    assert cmd.curvature_1pm == pytest.approx(-0.04 + 0.15 * 0.02)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-89.0, 89.0), st.floats(0.0, 0.1)), min_size=1, max_size=50))
def test_never_beyond_the_limits(steps):
    steering = CurvatureSteering(PARAMS)
    now = T0
    last = steering.command(now).curvature_1pm
    for angle, dt in steps:
        now += dt
        steering.on_request(request(angle), now)
        cmd = steering.command(now)
        assert abs(cmd.curvature_1pm) <= PARAMS.max_curvature_1pm + 1e-12
        assert abs(cmd.curvature_1pm - last) <= PARAMS.curvature_rate_1pms * dt + 1e-12
        last = cmd.curvature_1pm


def test_params_from_config():
    cfg = default_vehicle_config("t1", VehicleKind.ISOBUS)
    p = curvature_params_from_config(cfg)
    assert (p.wheelbase_m, p.max_curvature_1pm, p.curvature_rate_1pms) == (2.8, 0.2, 0.15)


def test_config_sections_and_their_refusals():
    doc = {"vehicle": {"id": "t1", "kind": "isobus"}, "isobus": {"interface": "slcan", "channel": "/dev/ttyACM0",
                                                                  "address": 28, "steering_address": 19},
           "curvature": {"max_1pm": 0.25, "rate_1pms": 0.2}}
    cfg = vehicle_config_from_dict(doc)
    assert cfg.kind is VehicleKind.ISOBUS and cfg.isobus.bitrate == 250_000 and cfg.curvature.max_1pm == 0.25
    for section, key, value, words in (("curvature", "max_1pm", 0.0, "curvature.max_1pm"),
                                       ("curvature", "rate_1pms", 9.0, "curvature.rate_1pms"),
                                       ("isobus", "address", 254, "isobus.address"),
                                       ("isobus", "steering_address", 28, "steering_address"),
                                       ("isobus", "rate_hz", 5.0, "isobus.rate_hz")):
        bad = {**doc, section: {**doc[section], key: value}}
        with pytest.raises(ConfigError, match=words):
            vehicle_config_from_dict(bad)


async def test_the_service_sends_signed_curvature_commands():
    import asyncio
    import time

    from rowpilot.protocol import messages as m
    from rowpilot.protocol.grant import verify_command
    from rowpilot.protocol.keys import KeySpace, Signal
    from rowpilot.services.runtime.bus import FakeBus
    from rowpilot.services.runtime.grant_key import load_or_create_grant_key
    from rowpilot.services.runtime.service import serve
    from rowpilot.services.steering import main as steering_main

    cfg = default_vehicle_config("iso1", VehicleKind.ISOBUS)
    keys = KeySpace("iso1")
    bus = FakeBus()
    stop = asyncio.Event()
    task = asyncio.create_task(serve("steering", cfg, steering_main.main, bus=bus, stop=stop))
    try:
        inbox = bus.subscribe(keys.key(Signal.STEER_COMMAND), maxsize=1000)
        first = m.decode((await asyncio.wait_for(inbox.get(), 5)).payload, m.SteerCommand)
        assert first.kind is VehicleKind.ISOBUS and first.mode is Mode.MANUAL
        bus.publisher(keys.key(Signal.STEER_STATUS)).send(
            m.SteerStatus(stamp=time.time(), mode=Mode.MANUAL, curvature_1pm=0.0, nonce=1234))
        d = math.degrees(math.atan(2.8 * 0.05))
        req = bus.publisher(keys.key(Signal.NAV_STEER_REQUEST))
        async with asyncio.timeout(5):
            while True:
                req.send(m.SteerRequest(stamp=time.time(), angle_deg=d, rate_radps=0.3))
                cmd = m.decode((await inbox.get()).payload, m.SteerCommand)
                if cmd.mode is Mode.AUTO and cmd.curvature_1pm > 0.0 and cmd.nonce == 1234:
                    break
        assert verify_command(load_or_create_grant_key(cfg.security.grant_key_file), "iso1", cmd)
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
