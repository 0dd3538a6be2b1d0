"""A real ``rowpilot bridge-isobus`` process on slcan over a pty, against the emulated
steer-ready tractor (sim/isobus_tractor.py) behind the adapter; this test plays the
supervisor and the steering service over a real Zenoh router.

One run, in order: address claim before any GSC; GSC every 100 ms; a grant ->
"intended" with the commanded curvature, and the tractor turns the right way;
the grant withheld -> "not intended" within 200 ms; an operator override at the
machine -> "not intended" at once, and not again until the reset is done and a
new engagement; an address contest lost to a lower NAME -> nothing sent; the
bridge killed -> the machine's own 200 ms timeout. Timing is judged on the
bridge's candump log (its own send and receipt stamps) and at the adapter.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from pathlib import Path

import pytest

from rowpilot.protocol import isobus_guidance as g
from rowpilot.protocol import messages as m
from rowpilot.protocol.isobus_guidance import CurvatureCommandStatus, ExitReason, IsoName
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohSettings
from rowpilot.services.runtime.stats import percentile
from rowpilot.sim.isobus_tractor import SteerReadyTractor, TractorState
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter
from support.grants import TestGrants

VEHICLE = "isoproc"
KEYS = KeySpace(VEHICLE)
CURVATURE = 0.05  # 1/m, LEFT
DT = 0.005


class TractorSide:
    """The tractor's steering controller on the adapter's bus, stepped on this loop;
    GSCs as they arrive at the adapter (monotonic)."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.tractor = SteerReadyTractor()
        self.adapter = SlcanPtyAdapter(self._on_frame, bus_bitrate=g.ISOBUS_BITRATE, extended=True)
        tmp = link.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.adapter.slave_path)
        os.replace(tmp, link)
        self.gsc: list[tuple[float, g.GuidanceSystemCommand]] = []
        self.other: list[tuple[float, int]] = []  # (time, can_id) of every non-GSC frame from the bridge
        self.exit_gmi_at: float | None = None
        self.driver_torque_nm = 0.0
        self.adapter.start()
        self.task = asyncio.create_task(self._run())

    def send(self, frames: list[g.J1939Frame]) -> None:
        for frame in frames:
            self.adapter.send(frame.can_id, frame.data)
            if frame.ident.pgn == g.PGN_GMI and self.exit_gmi_at is None:
                if g.decode_gmi(frame.data).reset_request is g.ResetRequest.REQUIRED:
                    self.exit_gmi_at = time.monotonic()

    def _on_frame(self, can_id: int, data: bytes, now: float) -> None:
        self.send(self.tractor.receive(can_id, data, now))
        if g.decode_id(can_id).pgn == g.PGN_GSC:
            self.gsc.append((now, g.decode_gsc(data)))
        else:
            self.other.append((now, can_id))

    async def _run(self) -> None:
        self.send(self.tractor.start(time.monotonic()))
        t = time.monotonic()
        while True:
            now = time.monotonic()
            if now - t > 0.5:
                t = now
            self.adapter.poll()  # what came while this loop was held off counts before any timeout
            while t <= now:
                self.send(self.tractor.step(t, DT, self.driver_torque_nm))
                t += DT
            await asyncio.sleep(max(0.0, t - time.monotonic()))

    def since(self, t0: float) -> list[tuple[float, g.GuidanceSystemCommand]]:
        return [(t, c) for t, c in self.gsc if t >= t0]

    async def close(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.adapter.close()


class Operator:
    """Supervisor and steering service, signing as they do."""

    def __init__(self, bus: ZenohBus, key_file: Path) -> None:
        self.signer = TestGrants(key_file, VEHICLE)
        self.modes = bus.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        self.commands = bus.publisher(KEYS.key(Signal.STEER_COMMAND))
        self.status = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=512)
        self.challenges = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=4)
        self.grants: list[float] = []  # monotonic
        self.statuses: list[m.SteerStatus] = []

    def _saw(self) -> None:
        while (sample := self.challenges.get_nowait()) is not None:
            self.signer.saw_payload(sample.payload)
        while (sample := self.status.get_nowait()) is not None:
            self.statuses.append(m.decode(sample.payload, m.SteerStatus))

    def grant(self, seq: int) -> None:
        self._saw()
        self.modes.send(self.signer.auto(seq))
        self.grants.append(time.monotonic())

    def manual(self, seq: int) -> None:
        self._saw()
        self.modes.send(self.signer.manual(seq))

    def command(self, curvature: float = CURVATURE) -> None:
        self._saw()
        self.commands.send(self.signer.command(m.SteerCommand(
            stamp=time.time(), kind=m.VehicleKind.ISOBUS, mode=m.Mode.AUTO, target_angle_deg=7.9,
            curvature_1pm=curvature)))

    async def hold(self, seq: int | None, seconds: float) -> None:
        """Grant ``seq`` (None: no grant) and command every 20 ms for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if seq is not None:
                self.grant(seq)
            self.command()
            await asyncio.sleep(0.02)

    async def steer(self, side: TractorSide, seq: int, count: int, timeout_s: float = 15.0) -> tuple[int, float]:
        """Engaged until ``count`` "intended" GSCs arrived in one engagement (on a loaded
        machine a grant can arrive late and the engagement drop, latched: then a new
        one); returns the seq and when the counting began."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            seq = await self.engage(side, seq)
            t0 = time.monotonic()
            while time.monotonic() < deadline:
                await self.hold(seq, 0.1)
                got = side.since(t0)
                if sum(c.status is CurvatureCommandStatus.INTENDED for _, c in got) >= count:
                    return seq, t0
                if got and all(c.status is not CurvatureCommandStatus.INTENDED for _, c in got[-4:]):
                    break  # dropped: engage again
            seq += 2
        raise AssertionError(f"no {count} 'intended' GSCs in one engagement")

    async def engage(self, side: TractorSide, seq: int) -> int:
        """Manual, then auto until an "intended" GSC arrives; returns the seq that engaged."""
        for _ in range(10):
            for _ in range(10):
                self.manual(seq - 1)
                await asyncio.sleep(0.02)
            t0 = time.monotonic()
            await self.hold(seq, 0.5)
            if any(c.status is CurvatureCommandStatus.INTENDED for _, c in side.since(t0)):
                return seq
            seq += 2
        raise AssertionError("the bridge process never sent 'intended'")


def candump(path: Path) -> list[tuple[float, int, bytes, bool]]:
    out = []
    for line in path.read_text().splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        stamp, _channel, frame, direction = line.split()
        can_id, data = frame.split("#")
        out.append((float(stamp.strip("()")), int(can_id, 16), bytes.fromhex(data), direction == "T"))
    return out


async def until(predicate, timeout_s: float, step_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(step_s)


@pytest.mark.integration
async def test_bridge_isobus_process_on_slcan(tmp_path, router_endpoint, processes):
    side = TractorSide(tmp_path / "ttyISO")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    op = Operator(bus, tmp_path / "rowpilot-grant.key")
    can_log = tmp_path / "can.log"
    proc = processes.rowpilot(
        "bridge-isobus", "--vehicle", VEHICLE, "--connect", router_endpoint, "--log-level", "WARNING",
        "--can-interface", "slcan", "--can-channel", str(side.link), "--can-log", str(can_log), cwd=tmp_path)
    try:
        # 1. The address is claimed before any GSC; then GSC every 100 ms.
        await until(lambda: len(side.gsc) >= 12 and side.tractor.state is TractorState.READY, 20.0)
        first_gsc = side.gsc[0][0]
        assert any(can_id == 0x18EEFF1C and t < first_gsc for t, can_id in side.other)
        assert all(c.status is CurvatureCommandStatus.NOT_INTENDED for _, c in side.gsc)

        # 2. A grant -> "intended" with the commanded curvature, and the tractor turns LEFT.
        seq, t0 = await op.steer(side, 1, 12)
        intended = [c for _, c in side.since(t0) if c.status is CurvatureCommandStatus.INTENDED]
        assert {c.curvature_km_right for c in intended} == {-50.0}
        assert side.tractor.state is TractorState.ENGAGED
        assert side.tractor.curvature_1pm == pytest.approx(CURVATURE, abs=0.005) and side.tractor.bicycle_angle_deg > 0

        # 3. The grant withheld (commands go on) -> "not intended" within 200 ms of the last
        #    grant (its receipt: Zenoh's delivery and two pty hops are allowed for).
        withheld = op.grants[-1]
        await op.hold(None, 0.6)
        after = side.since(withheld)
        last_intended = max((t for t, c in after if c.status is CurvatureCommandStatus.INTENDED), default=withheld)
        assert last_intended - withheld < 0.2 + 0.1, [(round(t - withheld, 3), c.status.name) for t, c in after]
        assert after and after[-1][1].status is CurvatureCommandStatus.NOT_INTENDED

        # 4. Operator override at the machine -> "not intended" at once; not again until the reset
        #    is done and a new engagement; the supervisor sees why.
        seq, _ = await op.steer(side, seq + 2, 3)
        side.exit_gmi_at = None
        side.driver_torque_nm = 5.0
        await until(lambda: side.exit_gmi_at is not None, 2.0, 0.005)
        side.driver_torque_nm = 0.0
        exit_at = side.exit_gmi_at
        await op.hold(seq, 0.6)  # the tripped engagement, still granted
        after = side.since(exit_at)
        first_not = next(t for t, c in after if c.status is CurvatureCommandStatus.NOT_INTENDED)
        in_flight = [c for t, c in after if t < first_not]
        assert len(in_flight) <= 1  # a GSC the bridge sent before the exit GMI reached it
        assert all(c.status is CurvatureCommandStatus.NOT_INTENDED for _, c in side.since(first_not))
        exit_latency = first_not - exit_at
        assert exit_latency < 0.1, exit_latency  # from the GMI's callback, not the next GSC (100 ms later)
        assert side.tractor.state is TractorState.READY and side.tractor.exit_reason == ExitReason.ALL_CLEAR
        op._saw()
        assert any("operator_override" in s.faults for s in op.statuses), sorted(
            {(tuple(s.faults), s.exit_reason, s.alarm[:30]) for s in op.statuses})
        assert any("bridge tripped" in s.alarm for s in op.statuses)
        seq = await op.engage(side, seq + 2)

        # 5. The bridge's log: every intended GSC came less than 200 ms after a grant.
        await asyncio.sleep(1.2)  # the log is flushed once a second
        frames = candump(can_log)
        sent = [(t, g.decode_gsc(d)) for t, can_id, d, tx in frames if tx and g.decode_id(can_id).pgn == g.PGN_GSC]
        assert sent
        offset = time.time() - time.monotonic()
        grants = [gt + offset for gt in op.grants]
        for t, c in sent:
            if c.status is CurvatureCommandStatus.INTENDED:
                before = [gt for gt in grants if gt <= t]
                assert before and t - before[-1] < 0.2 + 0.05, "intended without a valid grant"
        grid = [t for t, c in sent]
        log_periods = [(b - a) * 1000.0 for a, b in zip(grid, grid[1:]) if 50.0 < (b - a) * 1000.0 < 150.0]
        assert abs(percentile(sorted(log_periods), 50) - 100.0) < 2.0

        # 6. An address contest lost to a lower NAME: Cannot Claim, then nothing.
        side.adapter.send(*(lambda f: (f.can_id, f.data))(g.address_claimed_frame(IsoName(identity_number=1), 0x1C)))
        await until(lambda: any(can_id == 0x18EEFFFE for _, can_id in side.other), 2.0)
        quiet_from = time.monotonic() + 0.05
        await op.hold(seq, 0.5)
        assert side.since(quiet_from) == []
        op._saw()
        assert not op.statuses[-1].link_ok and "lost" in op.statuses[-1].alarm

        # 7. The bridge killed: the machine leaves guidance on its own 200 ms timeout.
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        await side.close()
        bus.close()


@pytest.mark.integration
async def test_killed_bridge_leaves_the_machine_to_its_timeout(tmp_path, router_endpoint, processes):
    side = TractorSide(tmp_path / "ttyISO")
    bus = await ZenohBus.connect(ZenohSettings(connect=(router_endpoint,)))
    op = Operator(bus, tmp_path / "rowpilot-grant.key")
    proc = processes.rowpilot(
        "bridge-isobus", "--vehicle", VEHICLE, "--connect", router_endpoint, "--log-level", "WARNING",
        "--can-interface", "slcan", "--can-channel", str(side.link), cwd=tmp_path)
    try:
        await until(lambda: side.tractor.state is TractorState.READY, 20.0)
        await op.engage(side, seq=1)
        await op.hold(1, 0.3)
        os.killpg(proc.pid, signal.SIGKILL)
        last = side.gsc[-1][0]
        await until(lambda: side.tractor.state is TractorState.RESET_REQUIRED, 2.0, 0.005)
        left_at = next(t for t, state, _ in reversed(side.tractor.transitions) if state is TractorState.RESET_REQUIRED)
        assert side.tractor.exit_reason == ExitReason.REMOTE_COMMAND_TIMEOUT
        assert 0.2 <= left_at - last <= 0.2 + 0.05
    finally:
        await side.close()
        bus.close()
