"""``rowpilot bridge-can``: grant gating, the local torque trip, status, logging and
reconnects, in process on python-can's virtual bus, then as a real process over slcan
on a pty with the ECU emulator (sim/ecu.py) and a Zenoh router.

Every 0x005 is checked against the grants the test published: in process by
:class:`GrantLedger` on every frame the ECU side receives (sent less than 200 ms
after a grant), for the real process on the bridge's own candump log
(:meth:`ProcessRig.check_grants`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import os
import signal
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can
import pytest

from rowpilot.bridge import can_bridge
from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.steering_can import (
    ECU_TO_HOST_ID,
    HOST_TO_ECU_ID,
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    decode_ecu_status,
    decode_host_command,
    encode_ecu_status,
    encode_host_command,
    radps_to_rate_code,
)
from rowpilot.services.runtime.bus import FakeBus, ZenohBus
from rowpilot.services.runtime.config import VehicleConfig, ZenohSettings, default_vehicle_config, replace_section
from rowpilot.services.runtime.errors import ConfigError
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.service import serve
from rowpilot.sim.ecu import EcuFirmware, EcuOutputs, EcuParams, EcuSensors, hall_voltage_for_angle
from rowpilot.sim.ecu_runner import EcuSimulation
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter
from support.grants import TestGrants

VEHICLE = "cantest"
KEYS = KeySpace(VEHICLE)
TARGET_DEG = 12.3
RATE_RADPS = 0.4
AUTO_DATA = encode_host_command(HostCommand(EcuMode.AUTO, TARGET_DEG, radps_to_rate_code(RATE_RADPS)))
MANUAL_DATA = bytes.fromhex("0000000000019001")
# A deadline that the bridge meets at its next tick (20 ms), unless its loop is starved
# (a loaded 2-core machine). The safety bounds themselves are checked exactly.
SCHEDULING_SLACK_S = 0.1


def status_torque(data: bytes) -> float:
    return decode_ecu_status(data).torque_mv


def status_frame(torque_mv: float = 50.0, faults: EcuFault = EcuFault.NONE, counter: int = 0,
                 mode: EcuMode = EcuMode.AUTO) -> bytes:
    return encode_ecu_status(EcuStatus(mode, 3.4, torque_mv, 4.5, 38.0, 12.6, mode is EcuMode.AUTO, faults, counter))


@dataclass
class GrantLedger:
    """What the test (as supervisor) granted, by its own clock, and the check that
    no auto frame goes out without a grant published under 200 ms before it.

    ``slack_s``: the frame's stamp comes a little after the bridge's decision (the
    virtual bus stamps at send; the slcan adapter at arrival, after the pty hop).
    """

    clock: Callable[[], float] = time.time
    slack_s: float = 0.005
    last_grant_at: float = -1.0
    auto_frames: int = 0
    seq: int = 0

    def granted(self) -> None:
        self.last_grant_at = self.clock()

    def check(self, data: bytes, sent_at: float) -> None:
        if data[0] == EcuMode.AUTO:
            self.auto_frames += 1
            age = sent_at - self.last_grant_at
            assert age < 0.2 + self.slack_s, f"auto frame {age * 1000:.1f} ms after the last grant"


# -- in process: the bridge on FakeBus, the ECU side on a virtual CAN channel ---------------------


def bridge_config(channel: str, **can_changes) -> VehicleConfig:
    cfg = default_vehicle_config(VEHICLE, m.VehicleKind.WHEELED)
    c = replace_section(cfg.can, interface="virtual", channel=channel, reconnect_initial_s=0.02, **can_changes)
    key_file = Path(tempfile.mkdtemp(prefix="rowpilot-test-key-")) / "grant.key"
    return replace_section(cfg, can=c, security=replace_section(cfg.security, grant_key_file=str(key_file)))


class VirtualRig:
    """The bridge in process; this side is the supervisor, the steering service and the ECU."""

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.fake = FakeBus()
        self.grants = TestGrants(Path(cfg.security.grant_key_file), cfg.id)
        self.ledger = GrantLedger()
        self.modes = self.fake.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        self.commands = self.fake.publisher(KEYS.key(Signal.STEER_COMMAND))
        self.ecu = can.Bus(interface="virtual", channel=cfg.can.channel)
        self.reader = can.AsyncBufferedReader()
        self.notifier = can.Notifier(self.ecu, [self.reader], timeout=0.02, loop=asyncio.get_running_loop())
        self.stop = asyncio.Event()
        key = load_or_create_grant_key(cfg.security.grant_key_file)
        self.task = asyncio.create_task(serve("bridge-can", cfg, functools.partial(can_bridge.main, key=key),
                                              bus=self.fake, stop=self.stop))

    async def frame(self, timeout_s: float = 2.0) -> can.Message:
        while True:
            msg = await asyncio.wait_for(self.reader.get_message(), timeout_s)
            if msg.arbitration_id == HOST_TO_ECU_ID and not msg.is_error_frame:
                # The virtual bus stamps time.time() at send: the frame's bus time.
                self.ledger.check(bytes(msg.data), msg.timestamp)
                return msg

    def _latest_challenge(self) -> None:
        key = KEYS.key(Signal.STEER_STATUS)
        for k, payload in reversed(self.fake.published):
            if k == key:
                self.grants.saw_payload(payload)
                return

    def grant(self, seq: int, ttl_s: float = 0.2) -> None:
        self._latest_challenge()
        self.modes.send(self.grants.auto(seq, ttl_s))
        self.ledger.granted()

    def manual(self, seq: int) -> None:
        self.modes.send(self.grants.manual(seq))

    def command(self, angle_deg: float = TARGET_DEG, mode: m.Mode = m.Mode.AUTO) -> None:
        self._latest_challenge()
        self.commands.send(self.grants.command(m.SteerCommand(stamp=time.time(), kind=m.VehicleKind.WHEELED, mode=mode,
                                                              target_angle_deg=angle_deg, rate_radps=RATE_RADPS)))

    def send_status(self, data: bytes) -> None:
        self.ecu.send(can.Message(arbitration_id=ECU_TO_HOST_ID, is_extended_id=False, data=data))

    async def engage(self, seq: int) -> can.Message:
        """Manual first (the bridge joins no engagement it did not see begin), then
        grant ``seq`` on every frame until an auto frame comes back."""
        for _ in range(3):
            await self.frame()
            self.manual(seq - 1)
        for _ in range(20):
            self.grant(seq)
            self.command()
            msg = await self.frame()
            if msg.data[0] == EcuMode.AUTO:
                return msg
        raise AssertionError("the bridge never sent auto under a valid grant")

    def statuses(self) -> list[m.SteerStatus]:
        key = KEYS.key(Signal.STEER_STATUS)
        return [m.decode(p, m.SteerStatus) for k, p in self.fake.published if k == key]

    async def close(self) -> int:
        self.stop.set()
        code = await asyncio.wait_for(self.task, 5)
        self.notifier.stop()
        self.ecu.shutdown()
        return code


@contextlib.asynccontextmanager
async def virtual_rig(**can_changes):
    rig = VirtualRig(bridge_config(f"bridge-{uuid.uuid4().hex}", **can_changes))
    try:
        yield rig
    finally:
        assert await rig.close() == 0


async def test_grant_gives_auto_frames_with_the_commanded_setpoint():
    async with virtual_rig() as rig:
        first = await rig.frame()
        assert bytes(first.data) == MANUAL_DATA  # no grant yet
        msg = await rig.engage(seq=1)
        assert bytes(msg.data) == AUTO_DATA
        cmd = decode_host_command(bytes(msg.data))
        assert cmd.target_angle_deg == TARGET_DEG and cmd.rate_code == radps_to_rate_code(RATE_RADPS)
        for _ in range(10):
            rig.grant(1)
            rig.command()
            assert bytes((await rig.frame()).data) == AUTO_DATA


async def test_shutdown_sends_a_last_manual_frame():
    rig = VirtualRig(bridge_config(f"bridge-{uuid.uuid4().hex}"))
    try:
        await rig.engage(seq=1)
        rig.grant(1)
        rig.command()
        rig.stop.set()  # SIGTERM's path in the runner
        assert await asyncio.wait_for(rig.task, 5) == 0
        frames = []
        with contextlib.suppress(asyncio.TimeoutError):
            while True:
                frames.append(await rig.frame(timeout_s=0.1))
        assert frames and bytes(frames[-1].data) == MANUAL_DATA
    finally:
        rig.notifier.stop()
        rig.ecu.shutdown()


@pytest.mark.parametrize("ttl_s", [0.2, 3600.0])
async def test_withheld_grant_gives_manual_within_200_ms(ttl_s):
    """The grant is simply not renewed (a dead supervisor, a partition); with a
    grant_until an hour ahead too: the receipt age alone ends auto."""
    async with virtual_rig() as rig:
        await rig.engage(seq=1)
        rig.grant(1, ttl_s)
        last_grant = rig.ledger.last_grant_at
        while True:
            rig.command()  # the steering service is still alive
            msg = await rig.frame()
            if msg.data[0] == EcuMode.MANUAL:
                break
        # No auto frame 200 ms after the grant is checked exactly by the ledger; the first
        # manual frame is the next tick (20 ms), late only if the loop is starved.
        assert msg.timestamp - last_grant < 0.2 + SCHEDULING_SLACK_S
        assert bytes(msg.data) == MANUAL_DATA


async def test_stale_command_gives_manual():
    async with virtual_rig(command_timeout_s=0.1) as rig:
        await rig.engage(seq=1)
        last_command = time.time()
        while True:
            rig.grant(1)
            msg = await rig.frame()
            if msg.data[0] == EcuMode.MANUAL:
                break
            assert msg.timestamp - last_command < 0.1 + 0.005  # never auto on a stale command
        assert msg.timestamp - last_command < 0.1 + SCHEDULING_SLACK_S


async def test_supervisor_manual_goes_on_the_bus_at_once():
    async with virtual_rig() as rig:
        await rig.engage(seq=1)
        sent = time.time()
        rig.manual(2)
        msg = await rig.frame()
        while msg.data[0] == EcuMode.AUTO:  # a tick already in flight
            msg = await rig.frame()
        assert msg.timestamp - sent < 0.015  # before the next 20 ms tick


@pytest.mark.parametrize("status", [status_frame(torque_mv=1250.0),
                                    status_frame(torque_mv=-900.0),
                                    status_frame(torque_mv=300.0, faults=EcuFault.DRIVER_OVERRIDE,
                                                 mode=EcuMode.MANUAL)],
                         ids=["torque_left", "torque_right", "ecu_override_bit"])
async def test_local_torque_trip_is_immediate_and_latched(status):
    async with virtual_rig() as rig:
        await rig.engage(seq=3)
        rig.send_status(status_frame(torque_mv=100.0))  # below the threshold: nothing happens
        rig.grant(3)
        rig.command()
        assert (await rig.frame()).data[0] == EcuMode.AUTO
        rig.send_status(status)
        msg = await rig.frame()
        assert msg.data[0] == EcuMode.MANUAL
        # From the bridge's receipt of the status (the stamp of the steer/status it
        # published for it) to the manual frame on the bus: the < 5 ms goal.
        received = next(s.stamp for s in reversed(rig.statuses()) if s.link_ok and s.torque_mv == status_torque(status))
        latency_s = msg.timestamp - received
        assert latency_s < 0.005, f"manual {latency_s * 1000:.2f} ms after the status"
        # The supervisor has not reacted yet and keeps granting the same engagement:
        for _ in range(10):
            rig.grant(3)
            rig.command()
            assert (await rig.frame()).data[0] == EcuMode.MANUAL
        alarms = [s.alarm for s in rig.statuses() if s.link_ok]
        assert any("bridge tripped" in a for a in alarms)
        await rig.engage(seq=5)  # a new engagement


async def test_ecu_status_is_published_and_silence_reported():
    async with virtual_rig() as rig:
        await rig.frame()
        rig.send_status(status_frame(torque_mv=-321.0, faults=EcuFault.OVER_TEMPERATURE, counter=7))
        while not any(s.link_ok for s in rig.statuses()):
            await rig.frame()
        s = next(s for s in rig.statuses() if s.link_ok)
        assert (s.mode, s.wheel_angle_deg, s.torque_mv, s.motor_current_a, s.board_temp_c, s.supply_v) == (
            m.Mode.AUTO, 3.4, -321.0, 4.5, 38.0, 12.6)
        assert (s.clutch_closed, s.faults, s.counter) == (True, ["over_temperature"], 7)
        silent_from = time.time()
        for _ in range(30):  # 600 ms without a 0x006
            await rig.frame()
        late = [s for s in rig.statuses() if s.stamp > silent_from and not s.link_ok]
        assert late and "no 0x006" in late[0].alarm
        assert late[0].stamp - silent_from < 0.2 + SCHEDULING_SLACK_S


async def test_bus_off_error_frame_reconnects_and_latches():
    async with virtual_rig() as rig:
        await rig.engage(seq=1)
        rig.ecu.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
        while not any(not s.link_ok and "bus-off" in s.alarm for s in rig.statuses()):
            rig.grant(1)
            rig.command()
            await rig.frame()
        for _ in range(10):  # reconnected: manual while the old engagement is granted
            rig.grant(1)
            rig.command()
            assert (await rig.frame()).data[0] == EcuMode.MANUAL
        await rig.engage(seq=3)


async def test_error_passive_raises_an_alarm_on_status():
    async with virtual_rig() as rig:
        await rig.frame()
        rig.ecu.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0])))
        rig.send_status(status_frame())
        while not any(s.link_ok for s in rig.statuses()):
            await rig.frame()
        assert "CAN error_passive" in next(s for s in rig.statuses() if s.link_ok).alarm


async def test_candump_log_of_every_frame(tmp_path):
    path = tmp_path / "bridge.log"
    async with virtual_rig(log_file=str(path)) as rig:
        for counter in range(5):
            await rig.frame()
            rig.send_status(status_frame(counter=counter))
        while sum(s.link_ok for s in rig.statuses()) < 5:
            await rig.frame()
    frames = list(can.io.CanutilsLogReader(str(path)))
    tx = [f for f in frames if f.arbitration_id == HOST_TO_ECU_ID]
    rx = [f for f in frames if f.arbitration_id == ECU_TO_HOST_ID]
    assert len(tx) >= 5 and len(rx) == 5
    assert all(not f.is_rx for f in tx) and all(f.is_rx for f in rx)
    assert bytes(tx[0].data) == MANUAL_DATA and bytes(rx[4].data) == status_frame(counter=4)
    assert "005#0000000000019001 T" in path.read_text()


def test_cli_overrides_and_refusals():
    parser = argparse.ArgumentParser()
    can_bridge.add_arguments(parser)
    args = parser.parse_args(["--can-interface", "slcan", "--can-channel", "/dev/ttyACM0", "--bitrate", "250000",
                              "--can-log", "x.log", "--realtime-priority", "40"])
    cfg = can_bridge.with_overrides(default_vehicle_config(VEHICLE, m.VehicleKind.WHEELED), args)
    assert (cfg.can.interface, cfg.can.channel, cfg.can.bitrate, cfg.can.log_file, cfg.can.realtime_priority) == (
        "slcan", "/dev/ttyACM0", 250000, "x.log", 40)
    defaults = can_bridge.with_overrides(default_vehicle_config(VEHICLE), parser.parse_args([]))
    assert defaults.can == default_vehicle_config(VEHICLE).can
    for bad in (["--can-interface", "nonesuch"], ["--bitrate", "5"], ["--realtime-priority", "100"]):
        with pytest.raises(ConfigError):
            can_bridge.with_overrides(default_vehicle_config(VEHICLE), parser.parse_args(bad))


# -- a real bridge process, slcan over a pty, the ECU emulator -----------------------------------


@dataclass
class StandInPlant:
    """The wheel follows the PWM at up to 60 deg/s while the clutch is closed."""

    params: EcuParams
    angle_deg: float = 0.0

    def sensors(self) -> EcuSensors:
        return EcuSensors(wheel_sensor_v=hall_voltage_for_angle(self.params, self.angle_deg), torque_mv=20.0,
                          motor_current_a=2.0, supply_v=12.6, board_temp_c=35.0)

    def step(self, outputs: EcuOutputs, dt_s: float) -> None:
        if outputs.clutch_closed and outputs.motor_enabled:
            self.angle_deg = max(-40.0, min(40.0, self.angle_deg + 60.0 * outputs.pwm_duty * dt_s))


class RecordingEcu(EcuSimulation):
    """The emulator, noting when its mode changes (grid time of the tick)."""

    def __init__(self) -> None:
        params = EcuParams()
        super().__init__(EcuFirmware(params), StandInPlant(params))
        self.transitions: list[tuple[float, EcuMode]] = []
        self.left_auto = asyncio.Event()

    def tick(self, now: float) -> bytes | None:
        payload = super().tick(now)
        mode = self.firmware.mode
        if not self.transitions or self.transitions[-1][1] is not mode:
            if self.transitions and self.transitions[-1][1] is EcuMode.AUTO:
                self.left_auto.set()
            self.transitions.append((now, mode))
        return payload


@dataclass
class AdapterSide:
    """The pty adapter(s) behind a stable symlink, the ECU on their bus, and the
    0x005 frames as they arrive."""

    link: Path
    ecu: RecordingEcu = field(default_factory=RecordingEcu)
    frames: asyncio.Queue = field(default_factory=asyncio.Queue)
    adapter: SlcanPtyAdapter | None = None
    last_frame_at: float = 0.0  # monotonic, the adapter's (and the emulator's) clock

    def plug(self) -> None:
        self.adapter = SlcanPtyAdapter(self._on_frame)
        tmp = self.link.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.adapter.slave_path)
        os.replace(tmp, self.link)
        while not self.frames.empty():
            self.frames.get_nowait()  # frames from the old adapter
        self.adapter.start()

    def unplug(self) -> None:
        assert self.adapter is not None
        self.adapter.close()
        self.adapter = None
        self.link.unlink()

    def _on_frame(self, arbitration_id: int, data: bytes, now: float) -> None:
        self.ecu.receive(arbitration_id, data, now)
        if arbitration_id == HOST_TO_ECU_ID:
            self.last_frame_at = now
            self.frames.put_nowait(bytes(data))

    def transmit(self, arbitration_id: int, data: bytes) -> None:
        if self.adapter is not None:
            self.adapter.send(arbitration_id, data)


@dataclass(frozen=True)
class LoggedFrame:
    stamp: float  # the bridge's time.time(): at send (T), at the reader's receipt (R)
    can_id: int
    data: bytes
    sent: bool


def read_candump(path: Path) -> list[LoggedFrame]:
    """The bridge's --can-log, up to the last complete line (a SIGKILL cuts the rest)."""
    out = []
    for line in path.read_text().splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        stamp, _channel, frame, direction = line.split()
        can_id, data = frame.split("#")
        out.append(LoggedFrame(float(stamp.strip("()")), int(can_id, 16), bytes.fromhex(data), direction == "T"))
    return out


class ProcessRig:
    """This process plays supervisor and steering service over a real Zenoh router.

    Timing is checked on the bridge's candump log (its own send and receipt stamps),
    not on arrival at the adapter: a stalled test process reads a backlog late.
    """

    def __init__(self, side: AdapterSide, bus: ZenohBus, key_file: Path) -> None:
        self.side = side
        self.bus = bus
        self.grants: list[float] = []  # time.time() of every grant published
        self.signer = TestGrants(key_file, VEHICLE)
        self.modes = bus.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        self.commands = bus.publisher(KEYS.key(Signal.STEER_COMMAND))
        self.status = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=256)
        self.challenges = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=4)  # the newest only

    def grant(self, seq: int) -> None:
        while (sample := self.challenges.get_nowait()) is not None:
            self.signer.saw_payload(sample.payload)
        self.modes.send(self.signer.auto(seq))
        self.grants.append(time.time())

    def manual(self, seq: int) -> None:
        self.modes.send(self.signer.manual(seq))

    def command(self) -> None:
        self.commands.send(self.signer.command(m.SteerCommand(stamp=time.time(), kind=m.VehicleKind.WHEELED,
                                                              mode=m.Mode.AUTO, target_angle_deg=TARGET_DEG,
                                                              rate_radps=RATE_RADPS)))

    async def frame(self, timeout_s: float = 3.0) -> bytes:
        return await asyncio.wait_for(self.side.frames.get(), timeout_s)

    async def engage(self, seq: int) -> int:
        """Manual, then auto ``seq``, until auto frames come back (Zenoh routes take a
        moment to form); returns the seq that engaged."""
        for _ in range(20):
            for _ in range(5):
                self.manual(seq - 1)
                await self.frame(timeout_s=15.0)  # the first one waits for the process to start
            for _ in range(10):
                self.grant(seq)
                self.command()
                if (await self.frame())[0] == EcuMode.AUTO:
                    return seq
            seq += 2
        raise AssertionError("the bridge process never engaged")

    async def status_where(self, predicate, timeout_s: float = 5.0) -> m.SteerStatus:
        deadline = time.monotonic() + timeout_s
        while True:
            sample = await asyncio.wait_for(self.status.get(), max(0.01, deadline - time.monotonic()))
            status = m.decode(sample.payload, m.SteerStatus)
            if predicate(status):
                return status

    def check_grants(self, frames: list[LoggedFrame], delivery_slack_s: float = 0.05) -> int:
        """Every auto 0x005 the bridge sent came less than 200 ms after a grant was
        published (plus Zenoh's delivery time: the bridge's rule runs on receipt)."""
        auto = [f for f in frames if f.sent and f.can_id == HOST_TO_ECU_ID and f.data[0] == EcuMode.AUTO]
        for f in auto:
            before = [g for g in self.grants if g <= f.stamp]
            assert before and f.stamp - before[-1] < 0.2 + delivery_slack_s, "auto frame without a valid grant"
        return len(auto)


@pytest.mark.integration
async def test_bridge_process_end_to_end(tmp_path, router_endpoint, processes):
    side = AdapterSide(tmp_path / "ttyCAN")
    side.plug()
    ecu_task = asyncio.create_task(side.ecu.run(side.transmit))
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    rig = ProcessRig(side, bus, tmp_path / "rowpilot-grant.key")  # the bridge's default, in its cwd
    can_log = tmp_path / "can.log"
    proc = processes.rowpilot(
        "bridge-can", "--vehicle", VEHICLE, "--connect", router_endpoint, "--log-level", "WARNING",
        "--can-interface", "slcan", "--can-channel", str(side.link), "--can-log", str(can_log), cwd=tmp_path)
    try:
        # 1. Grant present -> auto frames with the commanded set-point; the ECU engages.
        seq = await rig.engage(seq=1)
        seen = []
        for _ in range(25):
            rig.grant(seq)
            rig.command()
            seen.append(await rig.frame())
        assert set(seen) <= {AUTO_DATA, MANUAL_DATA} and seen.count(AUTO_DATA) >= 20
        assert side.ecu.firmware.mode is EcuMode.AUTO

        # 2. Grant withheld -> manual within 200 ms (checked on the log below).
        withheld_at = rig.grants[-1]
        while True:
            rig.command()
            if (await rig.frame())[0] == EcuMode.MANUAL:
                break

        # 3. Local torque trip: an over-threshold 0x006 -> manual at once (checked on the log).
        seq = await rig.engage(seq + 2)
        trip_status = status_frame(torque_mv=1500.0, counter=5)
        rig.grant(seq)
        rig.command()
        side.adapter.send(ECU_TO_HOST_ID, trip_status)
        while (await rig.frame())[0] == EcuMode.AUTO:
            pass

        # 4. Adapter removed -> link_ok=False on steer/status; restored -> manual until a new grant.
        seq = await rig.engage(seq + 2)
        side.unplug()
        down = await rig.status_where(lambda s: not s.link_ok and s.alarm != "not connected yet")
        assert down.mode is m.Mode.MANUAL
        side.plug()
        for _ in range(15):  # 300 ms on the new adapter, the old engagement still granted
            rig.grant(seq)
            rig.command()
            assert (await rig.frame())[0] == EcuMode.MANUAL
        seq = await rig.engage(seq + 2)
        for _ in range(5):
            rig.grant(seq)
            rig.command()
            await rig.frame()
        assert side.ecu.firmware.mode is EcuMode.AUTO

        # The log is flushed once a second: go on until it covers steps 1-3.
        for _ in range(150):
            frames = read_candump(can_log)
            if any(not f.sent and f.data == trip_status for f in frames):
                break
            rig.grant(seq)
            rig.command()
            await rig.frame()
        assert rig.check_grants(frames) >= 20
        tx = [f for f in frames if f.sent and f.can_id == HOST_TO_ECU_ID]
        first_manual = next(f for f in tx if f.stamp > withheld_at and f.data[0] == EcuMode.MANUAL)
        assert first_manual.stamp - withheld_at < 0.2 + 0.02 + 0.01  # the first tick after 200 ms
        received = next(f for f in frames if not f.sent and f.data == trip_status)
        reaction = next(f for f in tx if f.stamp >= received.stamp)
        assert reaction.data[0] == EcuMode.MANUAL
        # On the bridge's own clock. The 5 ms goal is asserted in process above and
        # measured by `rowpilot bench steering`; a real process on a loaded 2-core machine
        # is held to docs/design.md's 20 ms (torque crossing -> manual frame).
        assert reaction.stamp - received.stamp < 0.02

        # 5. Bridge killed -> the ECU leaves auto on its own 200 ms timeout.
        side.ecu.left_auto.clear()
        os.killpg(proc.pid, signal.SIGKILL)
        await asyncio.wait_for(side.ecu.left_auto.wait(), 2.0)  # the emulator ticks on this loop
        left_at, mode = side.ecu.transitions[-1]
        assert mode is EcuMode.MANUAL and EcuFault.COMMS_TIMEOUT in side.ecu.firmware.faults
        assert 0.2 <= left_at - side.last_frame_at <= 0.2 + 0.01  # 1 ms ticks, unless the emulator lags
    finally:
        ecu_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await ecu_task
        if side.adapter is not None:
            side.adapter.close()
        bus.close()
