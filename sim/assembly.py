"""A simulated vehicle put together: plant, world, and the devices it carries.

Used by the real-time simulator (sim/realtime.py: the devices' bytes go to
pseudo-terminals) and by the lockstep runner. Pure apart from the seeded random
generators: time is passed in.

Geometry shared by both vehicles: the plant integrates the control point (the
midpoint between the tracks; the rear-axle centre of the wheeled vehicle). The
GNSS antenna sits at the configured lever arm (``forward_m``, ``left_m``) and
height ``height_m`` above it, so on sloping ground it moves sideways by
``h sin(roll)`` (roll positive right side down: the antenna moves right) and
back by ``h sin(pitch)`` (pitch positive nose up). The navigator undoes this
with the compass attitude (services/navigator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import GgaFixQuality, SimTruth, VehicleKind
from rowpilot.sim import tracked, wheeled
from rowpilot.sim.ecu import EcuFirmware
from rowpilot.sim.ecu_runner import EcuSimulation, WheeledEcuPlant, ecu_params_for
from rowpilot.sim.compass_emulator import TcmEmulator, TcmEmulatorParams
from rowpilot.sim.gnss_emulator import CorrectionsParams, GnssEmulator, GnssEmulatorParams, TrueAntenna
from rowpilot.sim.tracked_controller import TrackedControllerEmulator, TrackedControllerParams
from rowpilot.sim.world import Terrain


@dataclass(frozen=True)
class SimSettings:
    kind: VehicleKind = VehicleKind.TRACKED
    seed: int = 1
    speed_mps: float = 2.0 / 3.6  # the paper's best trade-off, 2 km/h
    start_east_m: float = 0.0
    start_north_m: float = 0.0
    start_heading_deg: float = 0.0
    origin_lat_deg: float = 39.9  # a point near the paper's test site region (assumed)
    origin_lon_deg: float = 116.3
    origin_alt_m: float = 50.0
    antenna_height_m: float = 1.4
    antenna_forward_m: float = 0.0
    antenna_left_m: float = 0.0
    terrain_slope_deg: float = 0.0  # amplitude of a random rolling terrain; 0 = flat
    side_slope_deg: float = 0.0
    noise: bool = True
    dt_s: float = 0.005
    # The NTRIP caster emulator on 127.0.0.1:<caster_port> (0: none). With it the
    # receiver depends on the RTCM written to its port (sim/gnss_emulator.py
    # CorrectionsModel): fixed only with fresh corrections.
    caster_port: int = 0
    corrections_max_age_s: float = 5.0
    corrections_convergence_s: float = 5.0


def antenna_position(east_m: float, north_m: float, heading_deg: float, roll_deg: float, pitch_deg: float,
                     settings: SimSettings) -> tuple[float, float, float]:
    """Where the antenna is (east, north, up) for a control point pose and attitude."""
    psi = math.radians(heading_deg)
    fwd = (math.sin(psi), math.cos(psi))  # unit forward in east/north
    right = (math.cos(psi), -math.sin(psi))
    h = settings.antenna_height_m
    along = settings.antenna_forward_m - h * math.sin(math.radians(pitch_deg))
    side_right = -settings.antenna_left_m + h * math.sin(math.radians(roll_deg))
    east = east_m + along * fwd[0] + side_right * right[0]
    north = north_m + along * fwd[1] + side_right * right[1]
    up = h * math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg))
    return east, north, up


@dataclass
class Faults:
    """Injected faults and scenario state (sim/control)."""

    gnss_silent: bool = False
    compass_silent: bool = False
    steering_silent: bool = False
    driver_torque_nm: float = 0.0


class VehicleAssembly:
    """What both vehicles share: world, terrain, the GNSS receiver and the compass.

    Subclasses provide ``pose()`` (control point east, north, heading, speed).
    """

    def __init__(self, settings: SimSettings) -> None:
        self.settings = settings
        seeds = np.random.SeedSequence(settings.seed).spawn(5)
        self._plant_rng = np.random.default_rng(seeds[0])
        self._sensor_rng = np.random.default_rng(seeds[1])
        self.terrain = (Terrain.random(np.random.default_rng(seeds[2]), slope_amplitude_deg=settings.terrain_slope_deg,
                                       side_slope_deg=settings.side_slope_deg)
                        if settings.terrain_slope_deg > 0 or settings.side_slope_deg > 0 else Terrain.flat())
        self.frame = LocalFrame(settings.origin_lat_deg, settings.origin_lon_deg, settings.origin_alt_m)
        self.gnss = GnssEmulator(GnssEmulatorParams(noise=settings.noise), self.frame,
                                 np.random.default_rng(seeds[3]))
        if settings.caster_port:
            self.gnss.model_corrections(CorrectionsParams(max_age_s=settings.corrections_max_age_s,
                                                          convergence_s=settings.corrections_convergence_s))
        self.caster = None  # the running CasterEmulator, set by sim.realtime.gnss_loop
        compass_params = TcmEmulatorParams() if settings.noise else TcmEmulatorParams(
            heading_noise_deg=0.0, pitch_noise_deg=0.0, roll_noise_deg=0.0)
        self.compass = TcmEmulator(compass_params, np.random.default_rng(seeds[4]))
        self.faults = Faults()
        self.speed_cmd_mps = settings.speed_mps
        self.time_s = 0.0

    def pose(self) -> tuple[float, float, float, float]:
        raise NotImplementedError

    def attitude(self) -> tuple[float, float, float]:
        """(heading, pitch, roll) in degrees, the true attitude of the chassis."""
        x, y, heading, _speed = self.pose()
        roll, pitch = self.terrain.terrain_attitude(x, y, heading)
        return heading, pitch, roll

    def true_antenna(self) -> TrueAntenna:
        x, y, heading, speed = self.pose()
        _, pitch, roll = self.attitude()
        e, n, u = antenna_position(x, y, heading, roll, pitch, self.settings)
        course = heading if speed >= 0 else (heading + 180.0) % 360.0
        return TrueAntenna(e, n, u, abs(speed), course, heading)

    def truth(self, stamp: float) -> SimTruth:
        x, y, heading, speed = self.pose()
        _, pitch, roll = self.attitude()
        return SimTruth(stamp=stamp, east_m=x, north_m=y, heading_deg=heading % 360.0, speed_mps=speed,
                        roll_deg=roll, pitch_deg=pitch, wheel_angle_deg=self.wheel_angle_deg(),
                        sim_time_s=self.time_s)

    def wheel_angle_deg(self) -> float | None:
        return None

    def compass_input(self, data: bytes, now: float) -> bytes:
        reply = self.compass.receive(data, now, self.attitude())
        return b"" if self.faults.compass_silent else reply

    def compass_output(self, now: float) -> bytes:
        out = self.compass.poll(now, self.attitude())
        return b"" if self.faults.compass_silent else out

    def gnss_epoch(self, t_unix: float) -> bytes:
        if self.faults.gnss_silent:
            return b""
        return self.gnss.epoch(t_unix, self.true_antenna())

    def set_gnss_quality(self, quality: int) -> None:
        self.gnss.set_quality(GgaFixQuality(quality))

    def gnss_rtcm(self, data: bytes, now: float) -> int:
        """Bytes the gnss service wrote to the receiver (corrections)."""
        return self.gnss.rtcm_in(data, now)

    def set_corrections_max_age(self, max_age_s: float) -> None:
        c = self.gnss.corrections
        if c is not None:
            c.params = replace(c.params, max_age_s=max_age_s)


class TrackedAssembly(VehicleAssembly):
    """The orchard sprayer: tracked plant, its steering controller, GNSS and compass."""

    def __init__(self, settings: SimSettings) -> None:
        super().__init__(settings)
        base = tracked.TrackedParams()
        self.params = base if settings.noise else base.without_noise()
        self.state = tracked.TrackedState.initial(x_m=settings.start_east_m, y_m=settings.start_north_m,
                                                  heading_deg=settings.start_heading_deg,
                                                  speed_mps=settings.speed_mps)
        self.controller = TrackedControllerEmulator(TrackedControllerParams())

    def pose(self) -> tuple[float, float, float, float]:
        return self.state.x_m, self.state.y_m, self.state.heading_deg, self.state.speed_mps

    def _controller_heading(self) -> float:
        # The controller reads its own compass: the TCM's 0.3 deg RMS noise.
        noise = self._sensor_rng.normal(0.0, 0.3) if self.settings.noise else 0.0
        return (self.state.heading_deg + noise) % 360.0

    def steering_input(self, data: bytes, now: float) -> None:
        if not self.faults.steering_silent:
            self.controller.receive(data, now, self._controller_heading())

    def step(self, now: float) -> tuple[bytes, bytes]:
        """Advance one fixed step; returns (steering controller output, compass output)."""
        dt = self.settings.dt_s
        drive = self.controller.control(now, self._controller_heading(), self.state.pneumatics.tank_mpa)
        roll = self.attitude()[2]
        self.state = tracked.step(self.params, self.state,
                                  tracked.TrackedInputs(drive.direction, drive.flow_pct, self.speed_cmd_mps, roll),
                                  dt, self._plant_rng)
        self.time_s += dt
        pneu = self.state.pneumatics
        status = self.controller.status_due(now, self._controller_heading(), pneu.tank_mpa, pneu.pump_on,
                                            pneu.left_travel, pneu.right_travel) or b""
        if self.faults.steering_silent:
            status = b""
        return status, self.compass_output(now)


class WheeledAssembly(VehicleAssembly):
    """The tractor: steering chain plant driven by the emulated CAN ECU, GNSS, compass.

    The geometry comes from the vehicle config (so the steering service's
    Ackermann conversion and the plant agree); the ECU is installed with its
    Hall-sensor zero measured on this plant, as a technician would.
    """

    def __init__(self, settings: SimSettings, wheelbase_m: float, kingpin_track_m: float) -> None:
        super().__init__(settings)
        base = wheeled.WheeledParams()
        base = replace(base, geometry=replace(base.geometry, wheelbase_m=wheelbase_m,
                                              kingpin_track_m=kingpin_track_m))
        self.params = base if settings.noise else base.without_noise()
        state = wheeled.WheeledState.initial(self.params, x_m=settings.start_east_m, y_m=settings.start_north_m,
                                             heading_deg=settings.start_heading_deg)
        self.plant = WheeledEcuPlant(self.params, self._plant_rng, state,
                                     wheeled.WheeledInputs(speed_mps=settings.speed_mps))
        self.firmware = EcuFirmware(ecu_params_for(self.params))
        self.ecu = EcuSimulation(self.firmware, self.plant)

    @property
    def dt_s(self) -> float:
        return self.firmware.params.control_period_s

    def pose(self) -> tuple[float, float, float, float]:
        st = self.plant.state
        return st.x_m, st.y_m, st.heading_deg, self.plant.environment.speed_mps

    def wheel_angle_deg(self) -> float | None:
        return self.plant.right_wheel_deg

    def can_input(self, arbitration_id: int, data: bytes, now: float) -> None:
        if not self.faults.steering_silent:
            self.ecu.receive(arbitration_id, data, now)

    def step(self, now: float) -> bytes | None:
        """One ECU control period (1 kHz); returns a due 0x006 payload."""
        env = self.plant.environment
        roll = self.attitude()[2]
        if (env.driver_torque_nm, env.speed_mps, env.roll_deg) != (self.faults.driver_torque_nm, self.speed_cmd_mps,
                                                                   roll):
            self.plant.environment = replace(env, driver_torque_nm=self.faults.driver_torque_nm,
                                             speed_mps=self.speed_cmd_mps, roll_deg=roll)
        payload = self.ecu.tick(now)
        self.time_s += self.dt_s
        return None if self.faults.steering_silent else payload
