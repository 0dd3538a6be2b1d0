"""``rowpilot bridge-serial``: the tracked steering controller over RS232 (a pty),
gated by the same grant rules as the CAN bridge; in process on FakeBus with a
stand-in controller, then as a real process over Zenoh."""

from __future__ import annotations

import argparse
import asyncio
import functools
import contextlib
import dataclasses
import os
import signal
import time
from pathlib import Path

import pytest

from rowpilot.bridge import serial_bridge
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.steering_serial import (
    ControllerFault,
    ControllerMode,
    ControllerStatus,
    Frame,
    SerialFramer,
    SteerSetpoint,
    ValveCommand,
    ValveSide,
    encode_frame,
)
from rowpilot.services.runtime.bus import FakeBus, ZenohBus
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.config import VehicleConfig, ZenohSettings, default_vehicle_config, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.service import serve
from support.pty_device import PtyDevice
from support.grants import TestGrants

VEHICLE = "serialtest"
KEYS = KeySpace(VEHICLE)
MANUAL = ValveCommand(ControllerMode.MANUAL, ValveSide.NONE, 0.0)
# A deadline that the bridge meets at its next tick (20 ms), unless its loop is starved
# (a loaded 2-core machine). "No auto without a grant" is checked on every frame.
SCHEDULING_SLACK_S = 0.1


class StandInController:
    """The far end of the pty: decodes host frames (stamped on arrival), answers each
    with a ControllerStatus echoing its SEQ (unless ``echo`` is pinned)."""

    def __init__(self, link: Path) -> None:
        self.dev = PtyDevice(link)
        self.framer = SerialFramer()
        self.frames: asyncio.Queue[tuple[float, Frame]] = asyncio.Queue()
        self.echo: int | None = None
        self.answer = True
        self.status = ControllerStatus(mode=ControllerMode.MANUAL, heading_deg=87.25, left_valve_on=False,
                                       right_valve_on=False, flow_pct=0.0, air_pressure_mpa=0.42, pump_on=True)
        self._loop = asyncio.get_running_loop()
        self._counter = 0
        self._attach()

    def _attach(self) -> None:
        self._loop.add_reader(self.dev.master, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.dev.master, 4096)
        except OSError:
            return
        now = time.time()
        for frame in self.framer.feed(data):
            self.frames.put_nowait((now, frame))
            if self.answer:
                self._counter = (self._counter + 1) % 256
                echo = frame.seq if self.echo is None else self.echo
                status = dataclasses.replace(self.status, echo_seq=echo, loop_counter=self._counter)
                self.dev.write(encode_frame(status, self._counter))

    def unplug(self) -> None:
        self._loop.remove_reader(self.dev.master)
        self.dev.unplug()

    def plug(self) -> None:
        self.dev.plug()
        self.framer.reset()
        while not self.frames.empty():
            self.frames.get_nowait()  # frames from before the unplug
        self._attach()

    def close(self) -> None:
        if self.dev.master >= 0:
            self.unplug()


class Rig:
    def __init__(self, cfg: VehicleConfig, controller: StandInController) -> None:
        self.fake = FakeBus()
        self.grants = TestGrants(Path(cfg.security.grant_key_file), cfg.id)
        self.controller = controller
        self.modes = self.fake.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        self.commands = self.fake.publisher(KEYS.key(Signal.STEER_COMMAND))
        self.status_inbox = self.fake.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=1024)
        self.last_grant_at = -1.0
        self.stop = asyncio.Event()
        key = load_or_create_grant_key(cfg.security.grant_key_file)
        self.task = asyncio.create_task(serve("bridge-serial", cfg, functools.partial(serial_bridge.main, key=key),
                                              bus=self.fake, stop=self.stop))

    async def frame(self, timeout_s: float = 2.0) -> tuple[float, Frame]:
        at, frame = await asyncio.wait_for(self.controller.frames.get(), timeout_s)
        if frame.message.mode is ControllerMode.AUTO:
            # The frame is stamped on arrival at the controller: a few ms of slack.
            assert at - self.last_grant_at < 0.2 + 0.005, "auto frame without a grant under 200 ms"
        return at, frame

    def grant(self, seq: int, ttl_s: float = 0.2) -> None:
        key = KEYS.key(Signal.STEER_STATUS)
        latest = next((p for k, p in reversed(self.fake.published) if k == key), None)
        if latest is not None:
            self.grants.saw_payload(latest)  # answer the bridge's latest challenge
        self.modes.send(self.grants.auto(seq, ttl_s))
        self.last_grant_at = time.time()

    def manual(self, seq: int) -> None:
        self.modes.send(self.grants.manual(seq))

    def valve(self, direction=m.ValveDirection.LEFT, flow_pct: float = 45.5) -> None:
        self.commands.send(self.grants.command(m.SteerCommand(
            stamp=time.time(), kind=m.VehicleKind.TRACKED, mode=m.Mode.AUTO, target_angle_deg=8.0,
            valve_direction=direction, valve_flow_pct=flow_pct)))

    async def engage(self, seq: int, command=None) -> Frame:
        command = command or self.valve
        for _ in range(3):
            await self.frame()
            self.manual(seq - 1)
        for _ in range(20):
            self.grant(seq)
            command()
            _, frame = await self.frame()
            if frame.message.mode is ControllerMode.AUTO:
                return frame
        raise AssertionError("the bridge never sent auto under a valid grant")

    async def status_where(self, predicate, timeout_s: float = 3.0) -> m.SteerStatus:
        deadline = time.monotonic() + timeout_s
        while True:
            sample = await asyncio.wait_for(self.status_inbox.get(), max(0.01, deadline - time.monotonic()))
            status = m.decode(sample.payload, m.SteerStatus)
            if predicate(status):
                return status

    def statuses(self) -> list[m.SteerStatus]:
        key = KEYS.key(Signal.STEER_STATUS)
        return [m.decode(p, m.SteerStatus) for k, p in self.fake.published if k == key]


def bridge_config(port: Path) -> VehicleConfig:
    cfg = default_vehicle_config(VEHICLE, m.VehicleKind.TRACKED)
    s = replace_section(cfg.serial_steering, port=str(port), reconnect_initial_s=0.02, reconnect_max_s=0.05)
    key_file = port.parent / "grant.key"
    return replace_section(cfg, serial_steering=s, security=replace_section(cfg.security, grant_key_file=str(key_file)))


@contextlib.asynccontextmanager
async def rig_on(tmp_path: Path):
    controller = StandInController(tmp_path / "ttySTEER")
    rig = Rig(bridge_config(controller.dev.link), controller)
    try:
        yield rig
    finally:
        rig.stop.set()
        assert await asyncio.wait_for(rig.task, 5) == 0
        controller.close()


async def test_valve_command_under_grant_and_manual_without(tmp_path):
    async with rig_on(tmp_path) as rig:
        _, first = await rig.frame()
        assert first.message == MANUAL
        frame = await rig.engage(seq=1)
        assert frame.message == ValveCommand(ControllerMode.AUTO, ValveSide.LEFT, 45.5)
        rig.grant(1)
        rig.valve(m.ValveDirection.RIGHT, 80.0)
        _, frame = await rig.frame()
        assert frame.message == ValveCommand(ControllerMode.AUTO, ValveSide.RIGHT, 80.0)
        # SEQ counts host frames
        _, nxt = await rig.frame()
        assert nxt.seq == (frame.seq + 1) % 256


async def test_setpoint_without_valve_fields_has_the_papers_sign(tmp_path):
    def setpoint() -> None:
        rig.commands.send(rig.grants.command(m.SteerCommand(stamp=time.time(), kind=m.VehicleKind.TRACKED,
                                                            mode=m.Mode.AUTO, target_angle_deg=12.5,
                                                            target_heading_deg=87.25)))

    async with rig_on(tmp_path) as rig:
        frame = await rig.engage(seq=1, command=setpoint)
        # 12.5 deg to the left is the paper's Δψ = -12.5 (positive clockwise).
        assert frame.message == SteerSetpoint(ControllerMode.AUTO, -12.5, target_heading_deg=87.25, max_flow_pct=100.0)


async def test_withheld_grant_gives_manual_within_200_ms(tmp_path):
    async with rig_on(tmp_path) as rig:
        await rig.engage(seq=1)
        rig.grant(1, ttl_s=3600.0)  # a far-future grant_until does not stretch it
        last_grant = rig.last_grant_at
        while True:
            rig.valve()
            at, frame = await rig.frame()
            if frame.message.mode is ControllerMode.MANUAL:
                break
        assert frame.message == MANUAL
        assert at - last_grant < 0.2 + SCHEDULING_SLACK_S  # the next tick, unless the loop is starved


async def test_controller_status_is_published(tmp_path):
    async with rig_on(tmp_path) as rig:
        rig.controller.status = ControllerStatus(
            mode=ControllerMode.AUTO, heading_deg=123.45, left_valve_on=False, right_valve_on=True, flow_pct=33.3,
            air_pressure_mpa=0.12, pump_on=True, faults=ControllerFault.LOW_AIR_PRESSURE)
        while not any(s.link_ok for s in rig.statuses()):
            await rig.frame()
        s = next(s for s in rig.statuses() if s.link_ok)
        assert (s.mode, s.heading_deg, s.air_pressure_mpa, s.valve_direction, s.valve_flow_pct) == (
            m.Mode.AUTO, 123.45, 0.12, m.ValveDirection.RIGHT, 33.3)
        assert s.faults == ["low_air_pressure"] and s.counter is not None and s.alarm == ""


async def test_echo_lag_and_silence_are_reported(tmp_path):
    async with rig_on(tmp_path) as rig:
        rig.controller.echo = 0  # the controller stops accepting our frames
        for _ in range(20):
            await rig.frame()
        assert "has not accepted" in rig.statuses()[-1].alarm
        rig.controller.answer = False
        silent_from = time.time()
        for _ in range(20):
            await rig.frame()
        late = [s for s in rig.statuses() if s.stamp > silent_from and not s.link_ok]
        assert late and "no status from the steering controller" in late[0].alarm
        assert late[0].stamp - silent_from < 0.2 + SCHEDULING_SLACK_S


async def test_unplug_and_replug_resume_manual_until_a_new_engagement(tmp_path):
    async with rig_on(tmp_path) as rig:
        await rig.engage(seq=1)
        rig.controller.unplug()
        unplugged = time.time()
        down = await rig.status_where(lambda s: not s.link_ok and s.stamp > unplugged)
        assert down.mode is m.Mode.MANUAL and down.alarm
        rig.controller.plug()
        for _ in range(15):
            rig.grant(1)  # the old engagement, still granted
            rig.valve()
            _, frame = await rig.frame(timeout_s=3.0)
            assert frame.message == MANUAL
        await rig.engage(seq=3)


def test_cli_overrides():
    parser = argparse.ArgumentParser()
    serial_bridge.add_arguments(parser)
    cfg = serial_bridge.with_overrides(default_vehicle_config(VEHICLE),
                                       parser.parse_args(["--port", "/dev/ttyUSB3", "--baud", "57600"]))
    assert (cfg.serial_steering.port, cfg.serial_steering.baud) == ("/dev/ttyUSB3", 57600)
    for bad in (["--baud", "0"], ["--realtime-priority", "-1"]):
        with pytest.raises(ConfigError):
            serial_bridge.with_overrides(default_vehicle_config(VEHICLE), parser.parse_args(bad))


@pytest.mark.integration
async def test_bridge_serial_process(tmp_path, router_endpoint, processes):
    controller = StandInController(tmp_path / "ttySTEER")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    modes = bus.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
    commands = bus.publisher(KEYS.key(Signal.STEER_COMMAND))
    status = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=256)
    challenges = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=4)
    grants = TestGrants(tmp_path / "rowpilot-grant.key", VEHICLE)  # the bridge's default file, in its cwd
    proc = processes.rowpilot("bridge-serial", "--vehicle", VEHICLE, "--connect", router_endpoint,
                              "--log-level", "WARNING", "--port", str(controller.dev.link), cwd=tmp_path)
    last_grant = -1.0

    async def frame() -> Frame:
        at, f = await asyncio.wait_for(controller.frames.get(), 5)
        if f.message.mode is ControllerMode.AUTO:
            assert at - last_grant < 0.2 + 0.01
        return f

    try:
        seq, engaged = 1, False
        for _ in range(20):
            for _ in range(5):
                modes.send(grants.manual(seq - 1))
                await frame()
            for _ in range(10):
                now = time.time()
                while (sample := challenges.get_nowait()) is not None:
                    grants.saw_payload(sample.payload)
                modes.send(grants.auto(seq))
                last_grant = now
                commands.send(grants.command(m.SteerCommand(stamp=now, kind=m.VehicleKind.TRACKED, mode=m.Mode.AUTO,
                                                            valve_direction=m.ValveDirection.LEFT,
                                                            valve_flow_pct=45.5)))
                f = await frame()
                if f.message.mode is ControllerMode.AUTO:
                    engaged = True
                    break
            if engaged:
                break
            seq += 2
        assert engaged and f.message == ValveCommand(ControllerMode.AUTO, ValveSide.LEFT, 45.5)
        while True:
            sample = await asyncio.wait_for(status.get(), 5)
            published = m.decode(sample.payload, m.SteerStatus)
            if published.link_ok:
                break
        assert published.heading_deg == 87.25 and published.air_pressure_mpa == 0.42
        # Killed: the host frames stop (the controller's own 200 ms timeout takes over).
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
        while not controller.frames.empty():
            controller.frames.get_nowait()
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(controller.frames.get(), 0.3)
    finally:
        bus.close()
        controller.close()
