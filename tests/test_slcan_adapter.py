"""sim/slcan_adapter.py: the emulated slcan USB-CAN adapter on a pty, with the ECU on it.

A real python-can ``slcan`` bus (pyserial on the pty slave, in a worker thread) talks
to the adapter served by this test's asyncio loop, exactly as the bridge process will.
No sleeps: the host paces itself on the 0x006 frames it receives, and the test waits
on events and on ``recv`` timeouts.
"""

from __future__ import annotations

import asyncio
import os
import time
from dataclasses import dataclass

import can
import pytest

from rowpilot.protocol.slcan import Close, Empty, Open, SetBitrate, StatusFlag, Transmit
from rowpilot.protocol.steering_can import (
    ECU_TO_HOST_ID,
    HOST_TO_ECU_ID,
    EcuFault,
    EcuMode,
    EcuStatus,
    HostCommand,
    decode_ecu_status,
    encode_host_command,
)
from rowpilot.sim.ecu import EcuFirmware, EcuOutputs, EcuParams, EcuSensors, hall_voltage_for_angle
from rowpilot.sim.ecu_runner import EcuSimulation
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter

TIMEOUT_S = 20.0
MANUAL = encode_host_command(HostCommand(EcuMode.MANUAL, 0.0, 1))


def auto(target_deg: float) -> bytes:
    return encode_host_command(HostCommand(EcuMode.AUTO, target_deg, 255))


@dataclass
class Wheel:
    """Stand-in plant: wheel speed = duty * 45 deg/s while the clutch is closed."""

    params: EcuParams
    angle_deg: float = 0.0

    def sensors(self) -> EcuSensors:
        return EcuSensors(hall_voltage_for_angle(self.params, self.angle_deg), 0.0, 1.5, 12.4, 31.0)

    def step(self, outputs: EcuOutputs, dt_s: float) -> None:
        if outputs.clutch_closed and outputs.motor_enabled:
            self.angle_deg += outputs.pwm_duty * 45.0 * dt_s


def open_bus(path: str, bitrate: int = 500_000) -> can.BusABC:
    # sleep_after_open: a real adapter needs the default 2 s after the port opens;
    # the emulator is ready at once.
    return can.Bus(interface="slcan", channel=path, bitrate=bitrate, sleep_after_open=0)


def recv_status(bus: can.BusABC) -> EcuStatus:
    while True:
        msg = bus.recv(timeout=2.0)
        assert msg is not None, "no 0x006 from the emulated ECU"
        if msg.arbitration_id == ECU_TO_HOST_ID and not msg.is_extended_id:
            return decode_ecu_status(bytes(msg.data))


def send(bus: can.BusABC, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=HOST_TO_ECU_ID, data=data, is_extended_id=False))


@pytest.fixture
async def ecu():
    """The adapter with the emulated ECU (firmware + stand-in plant) running in real time."""
    params = EcuParams()
    sim = EcuSimulation(EcuFirmware(params), Wheel(params))
    adapter = SlcanPtyAdapter(on_frame=sim.receive)
    adapter.start()
    task = asyncio.create_task(sim.run(adapter.send))
    try:
        yield adapter, sim
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        adapter.close()


# -- raw bytes on the pty ------------------------------------------------------------------


async def _read_lines(fd: int, count: int) -> list[bytes]:
    """Read until ``count`` CR- or BELL-terminated replies arrived (or time out)."""
    loop = asyncio.get_running_loop()
    buffer = bytearray()
    done = asyncio.Event()

    def readable() -> None:
        buffer.extend(os.read(fd, 4096))
        if buffer.count(b"\r") + buffer.count(b"\a") >= count:
            done.set()

    loop.add_reader(fd, readable)
    try:
        await asyncio.wait_for(done.wait(), 5.0)
    finally:
        loop.remove_reader(fd)
    lines, line = [], bytearray()
    for byte in buffer:
        line.append(byte)
        if byte in (0x0D, 0x07):
            lines.append(bytes(line))
            line.clear()
    return lines


async def _barrier(adapter: SlcanPtyAdapter) -> None:
    """The adapter answers in order: once it has answered our V it has handled all a
    previous host wrote. (Replies that host left unread come first; skip them.)"""
    loop = asyncio.get_running_loop()
    fd = os.open(adapter.slave_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    buffer = bytearray()
    answered = asyncio.Event()

    def readable() -> None:
        buffer.extend(os.read(fd, 4096))
        if b"V1013\r" in buffer:
            answered.set()

    loop.add_reader(fd, readable)
    try:
        os.write(fd, b"V\r")
        await asyncio.wait_for(answered.wait(), 5.0)
    finally:
        loop.remove_reader(fd)
        os.close(fd)


async def test_adapter_answers_commands_and_delivers_frames_only_while_open():
    received: list[tuple[int, bytes, float]] = []
    got_frame = asyncio.Event()

    def on_frame(arbitration_id: int, data: bytes, now: float) -> None:
        received.append((arbitration_id, data, now))
        got_frame.set()

    async with SlcanPtyAdapter(on_frame) as adapter:
        fd = os.open(adapter.slave_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            assert not adapter.send(0x006, bytes(8))  # closed: nothing to the host
            os.write(fd, b"V\rN\rt0051AA\rS6\rO\r")
            assert await _read_lines(fd, 5) == [b"V1013\r", b"NRP01\r", b"\a", b"\r", b"\r"]
            assert adapter.is_open and adapter.host_bitrate == 500_000
            os.write(fd, b"t005802000000000190FF\rT000000051AA\r")
            assert await _read_lines(fd, 2) == [b"z\r", b"Z\r"]
            await asyncio.wait_for(got_frame.wait(), 5.0)
            # Only the standard frame reaches the ECU's bus; the extended one is acked.
            assert [(i, d) for i, d, _ in received] == [(0x005, bytes.fromhex("02000000000190FF"))]
            assert adapter.stats.frames_ignored == 1
            assert adapter.send(0x006, bytes(range(8)))
            assert await _read_lines(fd, 1) == [b"t00680001020304050607\r"]
            os.write(fd, b"garbage\rC\r")
            assert await _read_lines(fd, 2) == [b"\a", b"\r"]
            assert not adapter.is_open and adapter.stats.parse_errors == 1
        finally:
            os.close(fd)


# -- python-can's slcan bus against the emulated ECU ----------------------------------------


def _host_engages_then_goes_silent(path: str) -> dict:
    """The bridge's part: manual, then auto to 5 deg, then silence (a dead bridge)."""
    bus = open_bus(path)
    try:
        statuses = []
        for _ in range(5):
            statuses.append(recv_status(bus))
            send(bus, MANUAL)
        while len(statuses) < 200:
            status = recv_status(bus)
            statuses.append(status)
            if status.mode is EcuMode.AUTO and abs(status.wheel_angle_deg - 5.0) <= 0.1:
                break
            send(bus, auto(5.0))
            last_sent = time.monotonic()
        reached = statuses[-1]
        while True:
            status = recv_status(bus)
            if status.faults & EcuFault.COMMS_TIMEOUT:
                return {"statuses": statuses, "reached": reached, "timeout": status,
                        "silence_s": time.monotonic() - last_sent}
    finally:
        bus.shutdown()


async def test_python_can_slcan_bus_drives_the_emulated_ecu(ecu):
    adapter, sim = ecu
    result = await asyncio.wait_for(asyncio.to_thread(_host_engages_then_goes_silent, adapter.slave_path), TIMEOUT_S)
    await asyncio.wait_for(adapter.wait_channel(is_open=False), TIMEOUT_S)  # its C processed
    # python-can's open sequence, seen by the adapter: C, S6, (empty), O, O ...
    history = adapter.history
    assert history[:5] == (Close(), SetBitrate(6), Empty(), Open(), Open())
    assert any(isinstance(c, Transmit) and c.frame.arbitration_id == HOST_TO_ECU_ID for c in history)
    assert history[-1] == Close()  # shutdown()
    assert not adapter.is_open
    # 0x006 frames decoded on the host, counters rolling, the ECU in auto at the target.
    statuses = result["statuses"]
    assert statuses[0].mode is EcuMode.MANUAL and not statuses[0].clutch_closed
    assert result["reached"].mode is EcuMode.AUTO and result["reached"].clutch_closed
    assert result["reached"].supply_v == 12.4 and result["reached"].board_temp_c == 31.0
    assert {s.counter for s in statuses} == set(range(16))
    # The bridge went silent: the ECU left auto after its 200 ms timeout.
    timeout = result["timeout"]
    assert timeout.mode is EcuMode.MANUAL and not timeout.clutch_closed
    assert 0.2 < result["silence_s"] < 0.4
    assert sim.firmware.counters.comms_timeouts == 1


def _read_replies(fd: int, count: int) -> list[bytes]:
    """Blocking read (host thread) until ``count`` bare CR replies, frame lines kept."""
    lines, line = [], b""
    while lines.count(b"\r") < count:
        line += os.read(fd, 1)
        if line.endswith((b"\r", b"\a")):
            lines.append(line)
            line = b""
    return lines


def _two_sessions(path: str) -> tuple[EcuStatus, EcuStatus]:
    first = open_bus(path)
    try:
        a = recv_status(first)
    finally:
        first.shutdown()
    # A host that dies without sending C (kill -9): it opened the channel and the port
    # just closes; the adapter stays open and keeps queueing frames into the pty.
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"S6\rO\r")
        # Frames the adapter queued for the first session before its C arrived may still
        # be in the pty (pyserial flushes on open; a raw fd does not): skip them.
        lines = _read_replies(fd, count=2)
        assert lines[-2:] == [b"\r", b"\r"]
    finally:
        os.close(fd)
    second = open_bus(path)
    try:
        b = recv_status(second)
    finally:
        second.shutdown()
    return a, b


async def test_host_can_close_and_reopen_the_port(ecu):
    adapter, _ = ecu
    a, b = await asyncio.wait_for(asyncio.to_thread(_two_sessions, adapter.slave_path), TIMEOUT_S)
    await asyncio.wait_for(adapter.wait_channel(is_open=False), TIMEOUT_S)
    assert a.mode is EcuMode.MANUAL and b.mode is EcuMode.MANUAL
    # python-can sends O twice per session, the dead host once; its channel stayed
    # open until the next session's C closed it.
    assert [c for c in adapter.history if c == Open()] == [Open()] * 5
    assert not adapter.is_open
    assert adapter.stats.frames_to_host >= 2


def _wrong_bitrate(path: str) -> can.Message | None:
    bus = open_bus(path, bitrate=250_000)
    try:
        send(bus, MANUAL)
        return bus.recv(timeout=0.2)  # a 500 kbit/s bus stays silent at 250 kbit/s
    finally:
        bus.shutdown()


async def test_wrong_bitrate_sees_no_frames(ecu):
    adapter, sim = ecu
    assert await asyncio.wait_for(asyncio.to_thread(_wrong_bitrate, adapter.slave_path), TIMEOUT_S) is None
    await _barrier(adapter)
    assert adapter.host_bitrate == 250_000
    assert adapter.state.flags & StatusFlag.BUS_ERROR
    assert sim.firmware.counters.frames_received == 0


# -- the real-time runner ------------------------------------------------------------------


class SteppedClock:
    """A clock that advances a little on every reading, and jumps once (a loop stall)."""

    def __init__(self, step_s: float, stall_at_call: int, stall_s: float) -> None:
        self.t = 0.0
        self.calls = 0
        self.step_s, self.stall_at_call, self.stall_s = step_s, stall_at_call, stall_s

    def __call__(self) -> float:
        self.calls += 1
        self.t += self.step_s + (self.stall_s if self.calls == self.stall_at_call else 0.0)
        return self.t


async def test_runner_keeps_the_tick_grid_and_skips_a_stall():
    params = EcuParams()
    clock = SteppedClock(step_s=0.0005, stall_at_call=50, stall_s=0.5)
    sim = EcuSimulation(EcuFirmware(params), Wheel(params), clock=clock)
    sent: list[tuple[int, bytes]] = []
    enough = asyncio.Event()

    def transmit(arbitration_id: int, data: bytes) -> None:
        sent.append((arbitration_id, data))
        if len(sent) == 10:
            enough.set()

    task = asyncio.create_task(sim.run(transmit))
    try:
        await asyncio.wait_for(enough.wait(), TIMEOUT_S)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    stats = sim.stats
    assert all(i == ECU_TO_HOST_ID for i, _ in sent)
    assert stats.skipped_ticks >= 440  # the 0.5 s stall, minus the 50 ms caught up
    assert stats.max_lag_s <= 0.051
    # Every tick that ran is on the 1 kHz grid: 0x006 every 20 ticks.
    assert stats.status_sent == len(sent)
    assert stats.ticks // 20 - 1 <= stats.status_sent <= stats.ticks // 20 + 2
