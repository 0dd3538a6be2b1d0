"""rowpilot bridge-isobus in process, on python-can's virtual bus, against the emulated
steer-ready tractor (sim/isobus_tractor.py); this test plays supervisor and steering.

Real processes on slcan (GSC period, a withheld grant, operator override, a lost
address contest, a killed bridge) are tests/test_isobus_process.py; here what is
easier to arrange in process: a machine that keeps asking for a reset, a machine
that stops taking our commands, contests and requests.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import tempfile
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import pytest

from rowpilot.bridge import isobus_bridge
from rowpilot.protocol import isobus_guidance as g
from rowpilot.protocol import messages as m
from rowpilot.protocol.isobus_guidance import CurvatureCommandStatus, IsoName
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import VehicleConfig, default_vehicle_config, replace_section
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.service import serve
from rowpilot.sim.isobus_tractor import SteerReadyParams, SteerReadyTractor, TractorState
from support.grants import TestGrants

VEHICLE = "isotest"
KEYS = KeySpace(VEHICLE)
CURVATURE = 0.05  # 1/m to the LEFT: -50 km^-1 on the wire
SLACK_S = 0.1  # a loaded 2-core machine may hold the loop off this long


def bridge_config(channel: str, **changes) -> VehicleConfig:
    cfg = default_vehicle_config(VEHICLE, m.VehicleKind.ISOBUS)
    c = replace_section(cfg.isobus, interface="virtual", channel=channel, reconnect_initial_s=0.02, **changes)
    key_file = Path(tempfile.mkdtemp(prefix="rowpilot-test-key-")) / "grant.key"
    return replace_section(cfg, isobus=c, security=replace_section(cfg.security, grant_key_file=str(key_file)))


class TractorSide:
    """The steer-ready tractor on the virtual bus, stepped every 5 ms on this loop;
    every frame the bridge sends is kept with its (virtual bus) time."""

    def __init__(self, channel: str, params: SteerReadyParams) -> None:
        self.tractor = SteerReadyTractor(params)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.frames: list[tuple[float, int, bytes]] = []  # (time.time(), can_id, data) from the bridge
        self.gsc: asyncio.Queue[tuple[float, g.GuidanceSystemCommand]] = asyncio.Queue()
        self.driver_torque_nm = 0.0
        self.exit_gmi_at: float | None = None
        self.reader = can.AsyncBufferedReader()
        self.notifier = can.Notifier(self.bus, [self.reader], timeout=0.01, loop=asyncio.get_running_loop())
        self.task = asyncio.create_task(self._run())

    def send(self, frame: g.J1939Frame) -> None:
        self.bus.send(can.Message(arbitration_id=frame.can_id, is_extended_id=True, data=frame.data))
        if g.decode_id(frame.can_id).pgn == g.PGN_GMI:
            info = g.decode_gmi(frame.data)
            if info.reset_request is g.ResetRequest.REQUIRED and self.exit_gmi_at is None:
                self.exit_gmi_at = time.time()  # the first GMI telling of an exit (tests reset it)

    async def _run(self) -> None:
        dt = 0.005
        for frame in self.tractor.start(time.monotonic()):
            self.send(frame)
        next_step = time.monotonic()
        while True:
            while not self.reader.buffer.empty():
                self._take(self.reader.buffer.get_nowait())
            now = time.monotonic()
            while next_step <= now:
                for frame in self.tractor.step(next_step, dt, self.driver_torque_nm):
                    self.send(frame)
                next_step += dt
            try:
                msg = await asyncio.wait_for(self.reader.get_message(), max(0.0005, next_step - time.monotonic()))
            except TimeoutError:
                continue
            self._take(msg)

    def _take(self, msg: can.Message) -> None:
        if msg.is_error_frame or not msg.is_extended_id:
            return
        data = bytes(msg.data)
        self.frames.append((msg.timestamp, msg.arbitration_id, data))
        for frame in self.tractor.receive(msg.arbitration_id, data, time.monotonic()):
            self.send(frame)
        if g.decode_id(msg.arbitration_id).pgn == g.PGN_GSC:
            self.gsc.put_nowait((msg.timestamp, g.decode_gsc(data)))

    async def next_gsc(self, timeout_s: float = 3.0) -> tuple[float, g.GuidanceSystemCommand]:
        return await asyncio.wait_for(self.gsc.get(), timeout_s)

    def drain(self) -> None:
        while not self.gsc.empty():
            self.gsc.get_nowait()

    async def close(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.notifier.stop()
        self.bus.shutdown()


class Rig:
    def __init__(self, cfg: VehicleConfig, params: SteerReadyParams) -> None:
        self.cfg = cfg
        self.fake = FakeBus()
        self.grants = TestGrants(Path(cfg.security.grant_key_file), cfg.id)
        self.modes = self.fake.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        self.commands = self.fake.publisher(KEYS.key(Signal.STEER_COMMAND))
        self.side = TractorSide(cfg.isobus.channel, params)
        self.stop = asyncio.Event()
        self.last_grant_at = -1.0
        key = load_or_create_grant_key(cfg.security.grant_key_file)
        self.task = asyncio.create_task(serve("bridge-isobus", cfg, functools.partial(isobus_bridge.main, key=key),
                                              bus=self.fake, stop=self.stop))

    def _latest_challenge(self) -> None:
        key = KEYS.key(Signal.STEER_STATUS)
        for k, payload in reversed(self.fake.published):
            if k == key:
                self.grants.saw_payload(payload)
                return

    def grant(self, seq: int) -> None:
        self._latest_challenge()
        self.modes.send(self.grants.auto(seq))
        self.last_grant_at = time.time()

    def manual(self, seq: int) -> None:
        self.modes.send(self.grants.manual(seq))

    def command(self, curvature_1pm: float = CURVATURE, mode: m.Mode = m.Mode.AUTO) -> None:
        self._latest_challenge()
        self.commands.send(self.grants.command(m.SteerCommand(
            stamp=time.time(), kind=m.VehicleKind.ISOBUS, mode=mode, target_angle_deg=7.9,
            curvature_1pm=curvature_1pm)))

    def statuses(self) -> list[m.SteerStatus]:
        key = KEYS.key(Signal.STEER_STATUS)
        return [m.decode(p, m.SteerStatus) for k, p in self.fake.published if k == key]

    async def keep_granted(self, seq: int, seconds: float, curvature_1pm: float = CURVATURE) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.grant(seq)
            self.command(curvature_1pm)
            await asyncio.sleep(0.02)

    async def engage(self, seq: int, curvature_1pm: float = CURVATURE) -> g.GuidanceSystemCommand:
        """Once the machine is ready: manual, then grant ``seq`` every 20 ms until an
        "intended" GSC goes out."""
        await wait_for(lambda: self.side.tractor.state is TractorState.READY, 5.0)
        for _ in range(10):
            self.manual(seq - 1)
            await asyncio.sleep(0.02)
        self.side.drain()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            self.grant(seq)
            self.command(curvature_1pm)
            await asyncio.sleep(0.02)
            while not self.side.gsc.empty():
                _, gsc = self.side.gsc.get_nowait()
                if gsc.status is CurvatureCommandStatus.INTENDED:
                    return gsc
        raise AssertionError("the bridge never sent 'intended' under a valid grant")

    async def close(self) -> int:
        self.stop.set()
        code = await asyncio.wait_for(self.task, 5)
        await self.side.close()
        return code


@contextlib.asynccontextmanager
async def rig(params: SteerReadyParams | None = None, **changes):
    """Bridge and machine share this loop: a loaded machine that holds the loop off
    for 200 ms would time both out, so in process both are more patient (the 200 ms
    are tests/test_isobus_process.py's)."""
    changes.setdefault("machine_timeout_s", 0.5)
    params = params or SteerReadyParams()
    if params.command_timeout_s == SteerReadyParams().command_timeout_s:
        params = replace(params, command_timeout_s=0.6)
    r = Rig(bridge_config(f"isobus-{uuid.uuid4().hex}", **changes), params)
    try:
        yield r
    finally:
        assert await r.close() == 0


async def wait_for(predicate, timeout_s: float = 3.0, step_s: float = 0.01) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(step_s)


# -- tests ------------------------------------------------------------------------------------------------


async def test_claims_its_address_before_sending_anything_and_steers_under_a_grant():
    async with rig() as r:
        await wait_for(lambda: r.side.tractor.state is TractorState.READY, 5.0)  # reset done by "not intended"
        ids = [can_id for _, can_id, _ in r.side.frames]
        first_gsc = next(i for i, can_id in enumerate(ids) if g.decode_id(can_id).pgn == g.PGN_GSC)
        assert ids[0] == 0x18EAFFFE  # Request for Address Claimed, from the null address
        assert 0x18EEFF1C in ids[:first_gsc]  # Address Claimed before the first GSC
        assert ids[first_gsc] == 0x0CAD131C  # priority 3, to the steering controller 0x13, from 0x1C
        gsc = await r.engage(seq=1)
        assert gsc.curvature_km_right == -50.0  # LEFT is negative on the wire
        await r.keep_granted(1, 0.6)
        tractor = r.side.tractor
        assert tractor.state is TractorState.ENGAGED
        assert tractor.curvature_1pm == pytest.approx(CURVATURE, abs=0.005)  # it turns LEFT
        assert tractor.bicycle_angle_deg > 0.0
        status = r.statuses()[-1]
        assert status.mode is m.Mode.AUTO and status.curvature_1pm == pytest.approx(CURVATURE, abs=0.005)
        assert status.machine_ready and status.faults == [] and status.nonce is not None


async def test_reset_handshake_is_honoured_while_the_machine_asks():
    """A machine that keeps asking for a reset 0.8 s after the first "not intended":
    a new engagement in that time gets "not intended" only."""
    async with rig(params=SteerReadyParams(reset_hold_s=0.8)) as r:
        await wait_for(lambda: r.side.tractor.state is TractorState.READY, 5.0)
        await r.engage(seq=1)
        await r.keep_granted(1, 0.2)
        r.side.driver_torque_nm = 5.0
        await wait_for(lambda: r.side.tractor.state is TractorState.RESET_REQUIRED)
        r.side.driver_torque_nm = 0.0
        for _ in range(5):
            r.manual(2)
            await asyncio.sleep(0.02)
        r.side.drain()
        await r.keep_granted(3, 0.5)
        while not r.side.gsc.empty():
            _, gsc = r.side.gsc.get_nowait()
            if r.side.tractor.state is TractorState.RESET_REQUIRED:
                assert gsc.status is CurvatureCommandStatus.NOT_INTENDED
        assert r.statuses()[-1].faults  # reset_pending / the exit reason: the supervisor would not engage
        await wait_for(lambda: r.side.tractor.state is TractorState.READY, 2.0)
        gsc = await r.engage(seq=5)
        assert gsc.status is CurvatureCommandStatus.INTENDED


async def test_command_timeout_exit_at_the_machine_is_reported_by_name():
    async with rig() as r:
        await r.engage(seq=1)
        await r.keep_granted(1, 0.3)
        # The machine stops taking our GSCs (a broken wire to it): it times out on its own.
        r.side.tractor.params = replace(r.side.tractor.params, guidance_address=0x55)  # ignores our GSCs now
        await wait_for(lambda: r.side.tractor.state is TractorState.RESET_REQUIRED, 2.0)
        assert r.side.tractor.exit_reason == g.ExitReason.REMOTE_COMMAND_TIMEOUT
        await wait_for(lambda: any("remote_command_timeout" in s.faults for s in r.statuses()), 2.0)


async def test_losing_the_address_to_a_lower_name_stops_everything():
    async with rig() as r:
        await r.engage(seq=1)
        r.side.send(g.address_claimed_frame(IsoName(identity_number=1), 0x1C))  # lower NAME: it wins
        await asyncio.sleep(0.3)
        cut = time.time()
        await asyncio.sleep(0.5)
        sent = [(t, can_id) for t, can_id, _ in r.side.frames if t > cut]
        assert all(can_id == 0x18EEFFFE for _, can_id in sent)  # at most Cannot Claim
        assert any(can_id == 0x18EEFFFE for _, can_id, _ in r.side.frames)
        down = r.statuses()[-1]
        assert not down.link_ok and "lost" in down.alarm


async def test_a_higher_name_is_answered_and_the_bridge_keeps_its_address():
    async with rig() as r:
        await r.engage(seq=1)
        r.side.send(g.address_claimed_frame(IsoName(identity_number=0x1FFFFF, industry_group=7), 0x1C))
        await r.keep_granted(1, 0.4)
        claims = [t for t, can_id, _ in r.side.frames if can_id == 0x18EEFF1C]
        assert len(claims) >= 2  # the original claim and the answer to the contest
        assert r.side.tractor.state is TractorState.ENGAGED


async def test_requests_for_address_claimed_are_answered():
    async with rig() as r:
        await wait_for(lambda: r.side.tractor.state is TractorState.READY, 5.0)
        before = sum(1 for _, can_id, _ in r.side.frames if can_id == 0x18EEFF1C)
        r.side.send(g.request_frame(g.PGN_ADDRESS_CLAIMED, source=0x13))
        await wait_for(lambda: sum(1 for _, can_id, _ in r.side.frames if can_id == 0x18EEFF1C) > before)
