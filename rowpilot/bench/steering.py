"""``rowpilot bench steering``: the wheeled steering chain through the real bridge.

Set-up: a Zenoh router in this process; ``rowpilot bridge-can`` as a real process
on python-can's slcan interface, opened on a pseudo-terminal whose other end is
:class:`sim.slcan_adapter.SlcanPtyAdapter` with the ECU emulator
(:mod:`sim.ecu` firmware on :mod:`sim.wheeled`'s plant, via :mod:`sim.ecu_runner`)
on its bus. This process plays the supervisor (an auto grant at 50 Hz) and the
steering service (``steer/command`` at 50 Hz). A busy-loop process loads the
second core for the whole run (``--no-load`` to skip). ``--realtime-priority N``
runs the bridge SCHED_FIFO (bridge/realtime.py). This process (the adapter and the
ECU: the hardware side) runs at normal priority, so on a busy machine its own
scheduling shows in the arrival stamps; ``bridge_tx_period_ms`` is the bridge's
own measurement of its sends.

Figures:

- ``steps``: ±20° steps (-20 -> +20 and back) at the low, middle and top angular
  speed codes (1, 128, 255 by default). Measured on the ECU's own wheel-angle
  reading (as the paper measured on its sensor), from the moment the command is
  published (so the bridge's tick and both pty hops are included):
  ``response_time_s`` until within 2 % of the step of the target,
  ``overshoot_pct`` of the step, and the steady-state error (mean and max of
  |error|) over the last ``--steady-s`` of the hold. ``steady_error_truth_*``: the
  same against the plant's true right-wheel angle (includes the Hall sensor's
  non-linearity, which no controller on that sensor can remove).
- ``tx_period_ms``: periods between consecutive 0x005 frames as they arrive at
  the adapter during the steps (p50, p99, max; also p1 and min).
- ``local_trip_ms``: an over-threshold 0x006 injected at the adapter -> the
  bridge's manual 0x005 back at the adapter (the bridge's second line of
  defence, docs/bridges.md).
- ``bridge_tx_period_ms``: the bridge's own measurement of its loop (diag/bridge-can).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.grant import GrantSigner, StandInSupervisor
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.steering_can import (
    ECU_TO_HOST_ID,
    HOST_TO_ECU_ID,
    RATE_CODE_MAX,
    EcuFault,
    EcuMode,
    EcuStatus,
    encode_ecu_status,
    rate_code_to_radps,
)
from rowpilot.services.runtime.stats import percentile, summary
from rowpilot.services.runtime.bus import ZenohBus
from rowpilot.services.runtime.config import ZenohMode, ZenohSettings
from rowpilot.services.runtime.grant_key import load_or_create_grant_key
from rowpilot.services.runtime.zenoh_session import open_session
from rowpilot.sim import wheeled
from rowpilot.sim.ecu import EcuFirmware
from rowpilot.sim.ecu_runner import EcuSimulation, WheeledEcuPlant, ecu_params_for
from rowpilot.sim.slcan_adapter import SlcanPtyAdapter

KEYS = KeySpace("benchsteer")
PUBLISH_PERIOD_S = 0.02  # supervisor/mode and steer/command at 50 Hz
RESPONSE_BAND = 0.02  # "reached": within 2 % of the step size of the target
POSITION_TOLERANCE_DEG = 0.3
ENGAGE_TIMEOUT_S = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate-codes", default="1,128,255",
                        help="angular speed codes (Data[7]) of the steps, comma-separated (default 1,128,255)")
    parser.add_argument("--step-deg", type=float, default=20.0, help="steps go from -STEP to +STEP and back")
    parser.add_argument("--hold-s", type=float, default=1.5, help="hold after the ramp's nominal end")
    parser.add_argument("--steady-s", type=float, default=1.0, help="steady-state window at the end of the hold")
    parser.add_argument("--trips", type=int, default=10, help="local torque trips to time")
    parser.add_argument("--no-load", action="store_true", help="do not load the second core")
    parser.add_argument("--seed", type=int, default=1, help="plant noise seed")
    parser.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                        help="run the bridge SCHED_FIFO at priority N (needs CAP_SYS_NICE; default 0: normal)")
    parser.add_argument("--vehicle", choices=("wheeled", "isobus"), default="wheeled",
                        help="wheeled: the ECU through bridge-can (default); isobus: the steer-ready tractor "
                             "through bridge-isobus (rowpilot/bench/steering_isobus.py)")
    from rowpilot.bench import steering_isobus

    steering_isobus.add_arguments(parser)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_load() -> subprocess.Popen:
    """A busy loop on the second core (the last CPU when there are more)."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(proc.pid, {cpus[-1]})
    return proc


async def run(args: argparse.Namespace) -> dict:
    if getattr(args, "vehicle", "wheeled") == "isobus":
        from rowpilot.bench import steering_isobus

        return await steering_isobus.run(args)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode=ZenohMode.ROUTER, connect=(), listen=(endpoint,)))
    load = None if args.no_load else _start_load()
    try:
        bench = _SteeringBench(args, endpoint)
        return await bench.run()
    finally:
        if load is not None:
            load.kill()
            load.wait()
        router.close()


class _RecordingEcu(EcuSimulation):
    """The emulator, sampling the ECU's and the plant's wheel angle at every tick."""

    def __init__(self, firmware: EcuFirmware, plant: WheeledEcuPlant) -> None:
        super().__init__(firmware, plant)
        self.wheel_plant = plant
        self.samples: list[tuple[float, float, float]] | None = None

    def tick(self, now: float) -> bytes | None:
        payload = super().tick(now)
        if self.samples is not None:
            self.samples.append((now, self.firmware.wheel_angle_deg, self.wheel_plant.right_wheel_deg))
        return payload


@dataclass
class _Commanded:
    target_deg: float = 0.0
    rate_code: int = RATE_CODE_MAX
    seq: int = 0
    auto: bool = False


@dataclass
class _Frames:
    """0x005 arrivals at the adapter (its monotonic clock)."""

    arrivals: list[float] | None = None
    waiters: list[tuple[asyncio.Future, bytes]] = field(default_factory=list)

    def note(self, data: bytes, now: float) -> None:
        if self.arrivals is not None:
            self.arrivals.append(now)
        for fut, mode in list(self.waiters):
            if data[0] in mode and not fut.done():
                fut.set_result(now)


class _SteeringBench:
    def __init__(self, args: argparse.Namespace, endpoint: str) -> None:
        self.args = args
        self.endpoint = endpoint
        params = wheeled.WheeledParams()
        plant = WheeledEcuPlant(params, np.random.default_rng(args.seed),
                                environment=wheeled.WheeledInputs(speed_mps=1.0))
        self.ecu = _RecordingEcu(EcuFirmware(ecu_params_for(params)), plant)
        self.frames = _Frames()
        self.adapter = SlcanPtyAdapter(self._on_frame)
        self.commanded = _Commanded()
        self.last_diag: m.Diagnostics | None = None

    def _on_frame(self, arbitration_id: int, data: bytes, now: float) -> None:
        self.ecu.receive(arbitration_id, data, now)
        if arbitration_id == HOST_TO_ECU_ID:
            self.frames.note(bytes(data), now)

    async def run(self) -> dict:
        self.adapter.start()
        bus = await ZenohBus.connect(ZenohSettings(connect=(self.endpoint,)))
        # The bridge's grant key in a scratch directory (its cwd): the bench plays the
        # supervisor, signing grants that answer the bridge's challenges.
        work = Path(tempfile.mkdtemp(prefix="rowpilot-bench-steering-"))
        self.grants = StandInSupervisor(GrantSigner(load_or_create_grant_key(work / "rowpilot-grant.key"), KEYS.vehicle))
        bridge = subprocess.Popen(
            [sys.executable, "-m", "rowpilot", "bridge-can", "--vehicle", KEYS.vehicle, "--connect", self.endpoint,
             "--log-level", "WARNING", "--can-interface", "slcan", "--can-channel", self.adapter.slave_path,
             "--realtime-priority", str(self.args.realtime_priority)],
            start_new_session=True, cwd=work)
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self.ecu.run(self.adapter.send)),
                         tg.create_task(self._publish(bus)),
                         tg.create_task(self._watch_diag(bus))]
                try:
                    return await self._measure()
                finally:
                    for task in tasks:
                        task.cancel()
        finally:
            bridge.kill()
            bridge.wait()
            bus.close()
            self.adapter.close()
            shutil.rmtree(work, ignore_errors=True)

    # -- supervisor and steering ------------------------------------------------------------

    async def _publish(self, bus: ZenohBus) -> None:
        modes = bus.publisher(KEYS.key(Signal.SUPERVISOR_MODE))
        commands = bus.publisher(KEYS.key(Signal.STEER_COMMAND))
        challenges = bus.subscribe(KEYS.key(Signal.STEER_STATUS), maxsize=4)
        while True:
            c = self.commanded
            now = time.time()
            while (sample := challenges.get_nowait()) is not None:
                with contextlib.suppress(MessageDecodeError):
                    self.grants.saw(m.decode(sample.payload, m.SteerStatus, sample.key))
            if c.auto:
                modes.send(self.grants.auto(c.seq, time.monotonic(), 0.2))
            else:
                modes.send(self.grants.manual(c.seq, time.monotonic()))
            commands.send(m.SteerCommand(stamp=now, kind=m.VehicleKind.WHEELED, mode=m.Mode.AUTO,
                                         target_angle_deg=c.target_deg, rate_radps=rate_code_to_radps(c.rate_code)))
            await asyncio.sleep(PUBLISH_PERIOD_S)

    async def _watch_diag(self, bus: ZenohBus) -> None:
        async for sample in bus.subscribe(KEYS.diagnostics("bridge-can"), maxsize=4):
            self.last_diag = m.decode(sample.payload, m.Diagnostics)

    async def _engage(self) -> None:
        """Manual (a new seq), then auto (the next), until the ECU is in auto: the
        bridge and the ECU both want to see manual before auto, and at start-up the
        bridge process may not hear us yet."""
        deadline = time.monotonic() + ENGAGE_TIMEOUT_S
        while time.monotonic() < deadline:
            self.commanded.auto = False
            self.commanded.seq += 1
            await asyncio.sleep(0.2)
            self.commanded.seq += 1
            self.commanded.auto = True
            for _ in range(50):
                await asyncio.sleep(0.02)
                if self.ecu.firmware.mode is EcuMode.AUTO:
                    return
        fw = self.ecu.firmware
        raise RuntimeError(f"the ECU never engaged through the bridge (mode {fw.mode.name}, faults {fw.faults!r}, "
                           f"{fw.counters})")

    # -- measurements -----------------------------------------------------------------------

    async def _measure(self) -> dict:
        await self._engage()
        codes = [int(c) for c in self.args.rate_codes.split(",") if c.strip()]
        step = self.args.step_deg
        self.frames.arrivals = []
        steps = []
        for code in codes:
            await self._position(-step)
            steps.append(await self._step(-step, step, code))
            steps.append(await self._step(step, -step, code))
        arrivals = self.frames.arrivals
        self.frames.arrivals = None
        periods = sorted((b - a) * 1000.0 for a, b in zip(arrivals, arrivals[1:]))
        trips = await self._local_trips(self.args.trips)
        doc = {
            "steps": steps,
            "tx_period_ms": {
                "n": len(periods),
                "p50": round(percentile(periods, 50), 3),
                "p99": round(percentile(periods, 99), 3),
                "max": round(periods[-1], 3) if periods else math.nan,
                "p1": round(percentile(periods, 1), 3),
                "min": round(periods[0], 3) if periods else math.nan,
            },
            "local_trip_ms": summary(trips),
            "load": not self.args.no_load,
            "realtime_priority": self.args.realtime_priority,
        }
        if self.last_diag is not None:
            counters = self.last_diag.counters
            doc["bridge_tx_period_ms"] = {name: counters[f"tx_period_{name}_us"] / 1000.0
                                          for name in ("p1", "p50", "p99", "max")
                                          if f"tx_period_{name}_us" in counters}
        return doc

    async def _position(self, angle_deg: float) -> None:
        """Move to ``angle_deg`` at the top speed and let it settle."""
        self.commanded.target_deg, self.commanded.rate_code = angle_deg, RATE_CODE_MAX
        settled_since = None
        deadline = time.monotonic() + ENGAGE_TIMEOUT_S
        while time.monotonic() < deadline:
            await asyncio.sleep(0.02)
            if abs(self.ecu.firmware.wheel_angle_deg - angle_deg) <= POSITION_TOLERANCE_DEG:
                settled_since = settled_since or time.monotonic()
                if time.monotonic() - settled_since >= 0.3:
                    return
            else:
                settled_since = None
        raise RuntimeError(f"the wheel did not reach {angle_deg:+.1f} deg")

    async def _step(self, from_deg: float, to_deg: float, code: int) -> dict:
        rate_radps = rate_code_to_radps(code)
        ramp_s = abs(to_deg - from_deg) / math.degrees(rate_radps)
        self.ecu.samples = []
        t0 = time.monotonic()
        self.commanded.target_deg, self.commanded.rate_code = to_deg, code
        await asyncio.sleep(ramp_s + self.args.hold_s)
        samples, self.ecu.samples = self.ecu.samples, None
        return _step_figures(samples, t0, from_deg, to_deg, code, self.args.steady_s)

    async def _local_trips(self, n: int) -> list[float]:
        """Inject an over-threshold 0x006; time the manual 0x005 coming back."""
        out = []
        loop = asyncio.get_running_loop()
        for k in range(n):
            await self._engage()
            await asyncio.sleep(0.1)
            fut: asyncio.Future = loop.create_future()
            self.frames.waiters.append((fut, bytes((EcuMode.MANUAL,))))
            injected = time.monotonic()
            status = EcuStatus(EcuMode.AUTO, 0.0, 1500.0, 2.0, 35.0, 12.6, True, EcuFault.NONE, k % 16)
            self.adapter.send(ECU_TO_HOST_ID, encode_ecu_status(status))
            arrived = await asyncio.wait_for(fut, 2.0)
            self.frames.waiters.clear()
            out.append((arrived - injected) * 1000.0)
        self.commanded.auto = False
        return out


def _step_figures(samples: list[tuple[float, float, float]], t0: float, from_deg: float, to_deg: float,
                  code: int, steady_s: float) -> dict:
    """Response time, overshoot and steady-state error of one step (see module doc)."""
    rate_radps = rate_code_to_radps(code)
    size = to_deg - from_deg
    direction = math.copysign(1.0, size)
    band = RESPONSE_BAND * abs(size)
    response = next((t - t0 for t, angle, _ in samples if t >= t0 and abs(angle - to_deg) <= band), math.nan)
    beyond = max((direction * (angle - to_deg) for t, angle, _ in samples if t >= t0), default=0.0)
    end = samples[-1][0] if samples else t0
    steady = [(angle, truth) for t, angle, truth in samples if t >= end - steady_s]
    errors = [abs(angle - to_deg) for angle, _ in steady]
    truth_errors = [abs(truth - to_deg) for _, truth in steady]
    return {
        "rate_code": code,
        "rate_radps": round(rate_radps, 4),
        "from_deg": from_deg,
        "to_deg": to_deg,
        "response_time_s": round(response, 3),
        "overshoot_pct": round(max(beyond, 0.0) / abs(size) * 100.0, 3),
        "steady_error_mean_deg": round(sum(errors) / len(errors), 4) if errors else math.nan,
        "steady_error_max_deg": round(max(errors), 4) if errors else math.nan,
        "steady_error_truth_mean_deg": round(sum(truth_errors) / len(truth_errors), 4) if truth_errors else math.nan,
    }
