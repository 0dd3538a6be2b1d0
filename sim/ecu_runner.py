"""Run the emulated steering ECU against a plant, in real time, on the asyncio loop.

:class:`EcuSimulation` steps :class:`sim.ecu.EcuFirmware` and a pluggable plant
(:class:`EcuPlant`: sensors out, ECU outputs in) at the firmware's fixed control rate,
hands received CAN frames to the firmware and sends its 0x006 payloads through a
``transmit(arbitration_id, data)`` callable (e.g. ``SlcanPtyAdapter.send``, or a
python-can virtual bus in one process).

Timing: ticks sit on a fixed grid ``t0 + k * period`` of the clock; the loop wakes
every ``wake_period_s`` and runs every tick that has come due (drift-free: a late
wake-up is caught up, not lost). If the loop stalls for more than ``max_catch_up_s``
the missed ticks are skipped and counted, as a watchdog-reset MCU would lose them,
rather than replaying seconds of plant time in a burst.

:class:`WheeledEcuPlant` adapts sim.wheeled (the DC motor / clutch / worm / orbitrol
plant) to :class:`EcuPlant`. The plant module itself is owned elsewhere; only its
public functions are used here.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from rowpilot.protocol.steering_can import ECU_TO_HOST_ID
from rowpilot.sim import wheeled
from rowpilot.sim.ecu import SAFE_OUTPUTS, EcuFirmware, EcuOutputs, EcuParams, EcuSensors

__all__ = ["EcuPlant", "EcuSimulation", "RunnerStats", "Transmit", "WheeledEcuPlant", "ecu_params_for"]

Transmit = Callable[[int, bytes], object]


class EcuPlant(Protocol):
    """What the ECU is wired to: its ADC readings now, and a step under its outputs."""

    def sensors(self) -> EcuSensors: ...

    def step(self, outputs: EcuOutputs, dt_s: float) -> None: ...


@dataclass(frozen=True)
class RunnerStats:
    ticks: int = 0
    skipped_ticks: int = 0  # lost to a loop stall longer than max_catch_up_s
    status_sent: int = 0
    max_lag_s: float = 0.0  # worst lateness of a tick behind its grid time


class EcuSimulation:
    """Firmware + plant on a fixed-rate real-time loop; see the module docstring."""

    def __init__(
        self,
        firmware: EcuFirmware,
        plant: EcuPlant,
        *,
        clock: Callable[[], float] = time.monotonic,
        wake_period_s: float = 0.002,
        max_catch_up_s: float = 0.05,
    ) -> None:
        if wake_period_s <= 0.0 or max_catch_up_s <= 0.0:
            raise ValueError("wake_period_s and max_catch_up_s must be positive")
        self.firmware = firmware
        self.plant = plant
        self._clock = clock
        self._wake_period_s = wake_period_s
        self._max_catch_up_s = max_catch_up_s
        self._stats = RunnerStats()
        self._outputs = SAFE_OUTPUTS

    @property
    def stats(self) -> RunnerStats:
        return self._stats

    @property
    def outputs(self) -> EcuOutputs:
        return self._outputs

    def receive(self, arbitration_id: int, data: bytes, now: float) -> None:
        """A frame from the bus (the adapter's ``on_frame``)."""
        self.firmware.receive(arbitration_id, data, now)

    def tick(self, now: float) -> bytes | None:
        """One control period at grid time ``now``; returns a due 0x006 payload."""
        period = self.firmware.params.control_period_s
        self._outputs = self.firmware.control(self.plant.sensors(), now)
        self.plant.step(self._outputs, period)
        self._stats = replace(self._stats, ticks=self._stats.ticks + 1)
        return self.firmware.status_due(now)

    async def run(self, transmit: Transmit) -> None:
        """Run until cancelled, sending 0x006 payloads with ``transmit``."""
        period = self.firmware.params.control_period_s
        next_tick = self._clock()
        while True:
            now = self._clock()
            if now - next_tick > self._max_catch_up_s:
                skipped = int((now - next_tick) / period)
                self._stats = replace(self._stats, skipped_ticks=self._stats.skipped_ticks + skipped)
                next_tick += skipped * period
            while next_tick <= now:
                self._note_lag(now - next_tick)
                payload = self.tick(next_tick)
                if payload is not None:
                    transmit(ECU_TO_HOST_ID, payload)
                    self._stats = replace(self._stats, status_sent=self._stats.status_sent + 1)
                next_tick += period
            wake_at = max(next_tick, now + self._wake_period_s)
            await asyncio.sleep(max(0.0, wake_at - self._clock()))

    def _note_lag(self, lag_s: float) -> None:
        if lag_s > self._stats.max_lag_s:
            self._stats = replace(self._stats, max_lag_s=lag_s)


# -- sim.wheeled behind the ECU's sensor interface --------------------------------------


def ecu_params_for(plant: wheeled.WheeledParams, base: EcuParams | None = None) -> EcuParams:
    """ECU parameters after the installation calibration on this plant: the Hall
    sensor's zero (mid-range mounting plus the mounting error) is measured with the
    wheels straight and stored, as a technician would."""
    sensors = plant.sensors
    zero_deg = sensors.hall_zero_deg + sensors.hall_mount_offset_deg
    return replace(base if base is not None else EcuParams(), angle_zero_deg=zero_deg)


class WheeledEcuPlant:
    """sim.wheeled's plant as an :class:`EcuPlant`.

    ``environment`` carries what the ECU does not drive (the driver's torque on the
    wheel, vehicle speed, terrain roll); its pwm/clutch/bridge fields are overwritten
    by the ECU's outputs each step.
    """

    def __init__(
        self,
        params: wheeled.WheeledParams,
        rng: np.random.Generator,
        state: wheeled.WheeledState | None = None,
        environment: wheeled.WheeledInputs | None = None,
    ) -> None:
        self.params = params
        self.rng = rng
        self.state = state if state is not None else wheeled.WheeledState.initial(params)
        self.environment = environment if environment is not None else wheeled.WheeledInputs()

    def sensors(self) -> EcuSensors:
        reading = wheeled.measure(self.params, self.state, self.rng)
        sp = self.params.sensors
        # The ECU sees ADC counts; convert back to the sensor's own volts.
        sensor_deg = wheeled.hall_counts_to_sensor_deg(sp, reading.hall_counts)
        return EcuSensors(
            wheel_sensor_v=sensor_deg / sp.hall_range_deg * sp.hall_full_scale_v,
            torque_mv=reading.torque_mv,
            motor_current_a=reading.motor_current_a,
            supply_v=reading.supply_v,
            board_temp_c=reading.board_temp_c,
        )

    def step(self, outputs: EcuOutputs, dt_s: float) -> None:
        inputs = replace(
            self.environment,
            pwm_duty=outputs.pwm_duty,
            clutch_closed=outputs.clutch_closed,
            bridge_enabled=outputs.motor_enabled,
        )
        self.state = wheeled.step(self.params, self.state, inputs, dt_s, self.rng)

    @property
    def right_wheel_deg(self) -> float:
        return self.state.right_wheel_deg(self.params.geometry)
