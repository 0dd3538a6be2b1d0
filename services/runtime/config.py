"""Vehicle configuration: one TOML file per vehicle (deploy/vehicles/), loaded here only.

Each section is declared once, below, as a frozen msgspec Struct: every key's type,
default and range side by side (``Annotated[float, Meta(ge=..., le=...)]``), and in
``__post_init__`` the few rules one range cannot say (min speed below max speed). The
cores build their parameters from these sections (``SupervisorParams.from_config``,
``NavigatorParams.from_config``, ``services.steering.core.*_params_from_config``)
and declare no defaults of their own.

No file can switch a safety rule off: every float key has finite bounds, so ``inf``
and ``nan`` are refused, except where the declaration says what nan means
(``Meta(extra={"nan": ...})``; gnss.origin_lat_deg / origin_lon_deg: take the first
RTK fix). An unknown key, a wrong type or an out-of-range value is refused with one
:class:`ConfigError` line naming the file, the dotted key and what it must be,
before any service starts. Sections a vehicle does not use keep their defaults.
"""

from __future__ import annotations

import enum
import functools
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec
import msgspec.inspect
import msgspec.structs
from msgspec import Meta

from rowpilot.protocol.safety import COMMAND_TIMEOUT_MAX_S, GRANT_MAX_AGE_S, STEERING_LINK_TIMEOUT_S
from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import validate_vehicle_id
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.errors import ConfigError

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohMode(str, enum.Enum):
    CLIENT = "client"
    PEER = "peer"
    ROUTER = "router"


class CompassProtocol(str, enum.Enum):
    TCM = "tcm"
    NMEA = "nmea"


class InvalidValue(ValueError):
    """A section's ``__post_init__`` refusing ``key`` (a rule one range cannot say);
    the loader turns it into a ConfigError naming the file and ``section.key``."""

    def __init__(self, key: str, value: Any, what: str) -> None:
        super().__init__(f"{key} = {value!r} must be {what}")
        self.key = key
        self.value = value
        self.what = what


_NON_BLANK = r"\S"
_SERVICE_NAME = r"^[^*$/?# ]+$"


class ZenohSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """How a service joins Zenoh. Multicast scouting is always off unless the
    JSON5 ``config_file`` turns it on explicitly (loopback-only machines, and a
    vehicle network should not be flooded by discovery traffic)."""

    mode: ZenohMode = ZenohMode.CLIENT
    # Empty: the JSON5 file's endpoints, else (client) DEFAULT_ROUTER_ENDPOINT /
    # (router) listen on DEFAULT_ROUTER_ENDPOINT (services/runtime/zenoh_session.py).
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str = ""
    # Link lease: how long a frozen peer keeps its liveliness token (docs/design.md:
    # 10 s by default in Zenoh; the supervisor's own deadlines catch hangs).
    lease_ms: Annotated[int, Meta(description="0 (Zenoh default) or at least 100 ms")] = 0

    def __post_init__(self) -> None:
        if self.lease_ms != 0 and self.lease_ms < 100:
            raise InvalidValue("lease_ms", self.lease_ms, "0 (Zenoh default) or at least 100 ms")


class WheeledGeometry(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Wheeled vehicle geometry (docs/paper-wheeled-steering.md: sprayer chassis / tractor)."""

    wheelbase_m: Annotated[float, Meta(ge=0.5, le=10.0)] = 2.8
    kingpin_track_m: Annotated[float, Meta(ge=0.3, le=5.0)] = 1.6
    max_wheel_angle_deg: Annotated[float, Meta(gt=0.0, le=40.0, description="the ECU protocol's range")] = 40.0
    min_turn_radius_m: Annotated[float, Meta(gt=0.0, le=100.0)] = 4.5


class TrackedGeometry(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Tracked orchard sprayer (docs/paper-orchard-navigation.md: L = 1 m, 1.9 x 1.8 m)."""

    track_distance_m: Annotated[float, Meta(ge=0.2, le=5.0)] = 1.0
    length_m: Annotated[float, Meta(gt=0.0, le=20.0)] = 1.9
    width_m: Annotated[float, Meta(gt=0.0, le=10.0)] = 1.8


class AntennaConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Primary antenna relative to the control point (lever arm), metres."""

    height_m: Annotated[float, Meta(ge=0.0, le=10.0)] = 1.5
    forward_m: Annotated[float, Meta(ge=-10.0, le=10.0)] = 0.0
    left_m: Annotated[float, Meta(ge=-10.0, le=10.0)] = 0.0


class GnssConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    port: str = "/dev/ttyUSB0"
    baud: Annotated[int, Meta(gt=0, description="a baud rate")] = 115200
    rate_hz: Annotated[float, Meta(gt=0.0, le=100.0)] = 10.0
    # Base station (docs/ntrip.md): publish the RTCM 3 frames the receiver
    # sends among its NMEA on gnss/rtcm (source "base"), for rovers on the farm
    # network. A base does not also take gnss/rtcm in (it would echo its own).
    base_station: bool = False
    # Local frame origin; NaN = take the first RTK-fixed position (checked below:
    # a range would refuse the NaN).
    origin_lat_deg: Annotated[float, Meta(extra={"nan": "take the first RTK fix"})] = math.nan
    origin_lon_deg: Annotated[float, Meta(extra={"nan": "take the first RTK fix"})] = math.nan
    origin_alt_m: Annotated[float, Meta(ge=-1000.0, le=10000.0)] = 0.0

    def __post_init__(self) -> None:
        for key, limit, what in (("origin_lat_deg", 90.0, "a latitude"), ("origin_lon_deg", 180.0, "a longitude")):
            value = getattr(self, key)
            if not (math.isnan(value) or -limit <= value <= limit):
                raise InvalidValue(key, value, f"{what} in [-{limit:g}, {limit:g}] deg,"
                                               " or nan (take the first RTK fix)")


class CompassConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    port: str = "/dev/ttyUSB1"
    baud: Annotated[int, Meta(gt=0, description="a baud rate")] = 38400
    protocol: CompassProtocol = CompassProtocol.TCM
    rate_hz: Annotated[float, Meta(gt=0.0, le=100.0)] = 20.0
    mount_offset_deg: Annotated[float, Meta(ge=-360.0, le=360.0)] = 0.0
    declination_deg: Annotated[float, Meta(ge=-180.0, le=180.0)] = 0.0


class CanConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot bridge-can`` (docs/bridges.md): the python-can bus to the ECU.

    ``interface``: any python-can interface (socketcan, slcan, pcan, kvaser,
    virtual, ...). ``log_file``: candump-format log of every frame ("" = off).
    ``slcan_sleep_after_open_s``: python-can waits 2 s after opening an slcan
    port by default (for adapters that reset on open); USB-CAN dongles speaking
    slcan (CANable, CANUSB) need none, and every second spent here is a second
    the ECU runs on its own 200 ms timeout after a reconnect.
    """

    interface: Annotated[str, Meta(pattern=_NON_BLANK, description="a python-can interface name")] = "socketcan"
    channel: Annotated[str, Meta(pattern=_NON_BLANK, description="a non-empty channel")] = "can0"
    bitrate: Annotated[int, Meta(ge=10_000, le=1_000_000, description="10 kbit/s to 1 Mbit/s")] = 500_000
    log_file: str = ""
    # spec: 0x005 at 50 Hz
    rate_hz: Annotated[float, Meta(ge=10.0, le=200.0, description="the ECU times out after 200 ms")] = 50.0
    # A steer/command older than this (by receipt) is not sent as auto: 5 periods
    # of the steering service's 50 Hz.
    command_timeout_s: Annotated[float, Meta(ge=0.02, le=COMMAND_TIMEOUT_MAX_S)] = 0.1
    reconnect_initial_s: Annotated[float, Meta(ge=0.01, le=10.0)] = 0.1
    reconnect_max_s: Annotated[float, Meta(ge=0.01, le=60.0)] = 2.0
    slcan_sleep_after_open_s: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.0
    # SCHED_FIFO priority of the bridge process, 1..99 (0 = normal scheduling);
    # bridge/realtime.py says why and what it needs.
    realtime_priority: Annotated[int, Meta(ge=0, le=99, description="0 = normal scheduling, else SCHED_FIFO")] = 0


class SerialSteeringConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot bridge-serial`` (docs/bridges.md, docs/protocol-rs232.md)."""

    port: str = "/dev/ttyS0"
    baud: Annotated[int, Meta(gt=0, description="a baud rate")] = 115200
    # docs/protocol-rs232.md: 50 Hz default, 10 Hz minimum
    rate_hz: Annotated[float, Meta(ge=10.0, le=200.0, description="docs/protocol-rs232.md: 10 Hz minimum")] = 50.0
    command_timeout_s: Annotated[float, Meta(ge=0.02, le=COMMAND_TIMEOUT_MAX_S)] = 0.1
    reconnect_initial_s: Annotated[float, Meta(ge=0.01, le=10.0)] = 0.1
    reconnect_max_s: Annotated[float, Meta(ge=0.01, le=60.0)] = 2.0
    realtime_priority: Annotated[int, Meta(ge=0, le=99, description="0 = normal scheduling, else SCHED_FIFO")] = 0


class IsobusConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot bridge-isobus`` (docs/isobus.md): ISO 11783-7 guidance to a
    steer-ready tractor's steering controller over python-can.

    ``address``: the bridge's source address (0x1C = 28, where AgOpenGPS and the
    PVED-CL's ISO mapping put the navigation controller); ``steering_address``:
    the steering controller's (0x13 = 19, the PVED-CL's), 255 = send the GSC to
    the global address and take GMI from any source. ``name_*``: the bridge's
    ISO NAME (ISO 11783-5); with ``self_configurable`` false the bridge keeps
    ``address`` or, losing it to a lower NAME, sends nothing at all.
    ``rate_hz``: GSC rate (ISO 11783-7: every 100 ms; the PVED-CL accepts faster).
    ``machine_timeout_s``: no GMI this long is a lost machine (trip, latched).
    """

    interface: Annotated[str, Meta(pattern=_NON_BLANK, description="a python-can interface name")] = "socketcan"
    channel: Annotated[str, Meta(pattern=_NON_BLANK, description="a non-empty channel")] = "can1"
    bitrate: Annotated[int, Meta(ge=10_000, le=1_000_000, description="10 kbit/s to 1 Mbit/s")] = 250_000
    log_file: str = ""
    address: Annotated[int, Meta(ge=0, le=253, description="a J1939 unicast address")] = 0x1C
    steering_address: Annotated[int, Meta(ge=0, le=255, description="a J1939 address, 255 = global")] = 0x13
    name_identity: Annotated[int, Meta(ge=0, le=2**21 - 1)] = 0x0A0F1
    name_manufacturer: Annotated[int, Meta(ge=0, le=2047)] = 0
    name_function_instance: Annotated[int, Meta(ge=0, le=31)] = 0
    name_ecu_instance: Annotated[int, Meta(ge=0, le=7)] = 0
    self_configurable: bool = False
    rate_hz: Annotated[float, Meta(ge=10.0, le=50.0, description="ISO 11783-7: at least every 100 ms")] = 10.0
    command_timeout_s: Annotated[float, Meta(ge=0.02, le=COMMAND_TIMEOUT_MAX_S)] = 0.1
    machine_timeout_s: Annotated[float, Meta(ge=0.1, le=STEERING_LINK_TIMEOUT_S * 2.5)] = 0.3
    reconnect_initial_s: Annotated[float, Meta(ge=0.01, le=10.0)] = 0.1
    reconnect_max_s: Annotated[float, Meta(ge=0.01, le=60.0)] = 2.0
    slcan_sleep_after_open_s: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.0
    realtime_priority: Annotated[int, Meta(ge=0, le=99, description="0 = normal scheduling, else SCHED_FIFO")] = 0

    def __post_init__(self) -> None:
        if self.steering_address == self.address:
            raise InvalidValue("steering_address", self.steering_address, "another address than isobus.address")


class CurvatureConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The steer-ready tractor's limits, for the steering service's curvature path
    (docs/isobus.md): ``max_1pm`` the largest curvature commanded (1/m, either way;
    0.2 = a 5 m radius), ``rate_1pms`` how fast the command may change (1/m per s).
    The bicycle geometry (``[wheeled] wheelbase_m``) turns the navigator's angle
    into a curvature."""

    max_1pm: Annotated[float, Meta(gt=0.0, le=1.0, description="1/m; 0.2 is a 5 m radius")] = 0.2
    rate_1pms: Annotated[float, Meta(gt=0.0, le=5.0, description="1/m per second")] = 0.15


class NavigatorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Navigator (docs/navigation.md). ``controller``: a name in
    services.navigator.controllers.CONTROLLERS; ``mission``: a mission file.
    (The RTK float grace is the supervisor's ``rtk_float_grace_s``: one number.)"""

    controller: str = "rowpilot"
    mission: str = ""
    max_fix_age_s: Annotated[float, Meta(gt=0.0, le=5.0)] = 0.35
    # Segment switching: advance early (corner cutting) only within this distance
    # of the segment's end; at most this many segments per fix.
    switch_window_m: Annotated[float, Meta(ge=0.0, le=10.0)] = 1.0
    max_segment_advance: Annotated[int, Meta(ge=1, le=50)] = 4


class SteeringConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The steering service (docs/steering.md).

    WAS calibration (wheel-angle sensor on the right front kingpin): the true
    wheel angle is ``was_gain * sensor_deg + was_zero_offset_deg``; measured by
    ``rowpilot calibrate was``. ``heading_*``: the tracked sprayer's heading PID
    (u in %, error in deg; services/steering/heading_pid.py, built by
    HeadingPidParams.from_config). ``monitor_*``: the actuator stuck/runaway monitor.
    """

    rate_hz: Annotated[float, Meta(ge=1.0, le=200.0)] = 50.0
    was_zero_offset_deg: Annotated[float, Meta(ge=-10.0, le=10.0, description="a worse mounting must be fixed")] = 0.0
    was_gain: Annotated[float, Meta(ge=0.5, le=2.0)] = 1.0
    # A nav/steer_request older than this (by receipt) is stale: wheeled holds the
    # last set-point in manual, tracked releases both clutches in manual.
    request_timeout_s: Annotated[float, Meta(ge=0.05, le=5.0)] = 0.5
    heading_timeout_s: Annotated[float, Meta(ge=0.05, le=5.0)] = 0.25  # 5 periods of the 20 Hz compass
    # Fitted with sim.tracked in the lockstep simulator (docs/simulation.md, Calibration):
    # a +-10 deg step at 2 km/h overshoots ~15 % and peaks at ~0.55 s (paper: 15.3 %,
    # 0.54 s).
    heading_kp: Annotated[float, Meta(ge=0.0, le=100.0, description="%/deg")] = 10.0
    heading_ki: Annotated[float, Meta(ge=0.0, le=100.0, description="%/(deg s)")] = 0.0
    heading_kd: Annotated[float, Meta(ge=0.0, le=100.0, description="% s/deg")] = 0.3
    heading_integral_limit_pct: Annotated[float, Meta(ge=0.0, le=100.0)] = 30.0
    # docs/steering.md "Small corrections": 0.25 deg + 0.15 deg (was 0.5 + 0.3, which
    # ignored every correction under 0.8 deg: a +-15 cm limit cycle on the rows), and a
    # 30 % flow floor that crosses the clutch's free travel in 0.11 s (was 15 %: 0.22 s).
    heading_deadband_deg: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.25
    heading_hysteresis_deg: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.15
    heading_min_flow_pct: Annotated[float, Meta(ge=0.0, le=100.0)] = 30.0
    heading_max_flow_pct: Annotated[float, Meta(gt=0.0, le=100.0)] = 100.0
    heading_derivative_filter_s: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.05
    monitor_error_deg: Annotated[float, Meta(ge=0.5, le=20.0)] = 2.0
    monitor_stuck_motion_deg: Annotated[float, Meta(gt=0.0, le=5.0)] = 0.5
    monitor_stuck_window_s: Annotated[float, Meta(ge=0.1, le=10.0)] = 1.0
    monitor_ramp_margin_s: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.5
    monitor_runaway_away_deg: Annotated[float, Meta(ge=0.5, le=20.0)] = 3.0
    monitor_runaway_window_s: Annotated[float, Meta(ge=0.05, le=5.0)] = 0.5
    monitor_reversal_s: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.2
    monitor_tracking_lag_s: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.3


class SupervisorConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Safety thresholds (docs/design.md, Safety rules; docs/paper-wheeled-steering.md override).

    Every one has a finite upper bound: no value in a file turns a rule off.
    """

    torque_threshold_mv: Annotated[float, Meta(gt=0.0, le=5000.0)] = 800.0
    status_timeout_s: Annotated[float, Meta(gt=0.0, le=5.0)] = STEERING_LINK_TIMEOUT_S
    # Stale = older than this many periods of the stream (gnss at gnss.rate_hz, ...).
    stale_periods: Annotated[float, Meta(ge=1.0, le=20.0)] = 3.0
    # RTK float is tolerated this long, by the supervisor and the navigator alike.
    rtk_float_grace_s: Annotated[float, Meta(ge=0.0, le=10.0)] = 2.0
    safe_distance_m: Annotated[float, Meta(gt=0.0, le=5.0)] = 0.3
    # On headland segments and turns (no tree rows beside the path) the corridor
    # is the headland's: a wider limit (assumed: 1 m inside an 8 m headland).
    headland_safe_distance_m: Annotated[float, Meta(gt=0.0, le=5.0)] = 1.0
    min_speed_mps: Annotated[float, Meta(ge=0.0, le=15.0)] = 0.1
    max_speed_mps: Annotated[float, Meta(gt=0.0, le=15.0)] = 4.0
    grant_ttl_s: Annotated[float, Meta(gt=0.0, le=GRANT_MAX_AGE_S, description="the bridge's 200 ms rule")] = GRANT_MAX_AGE_S
    mode_rate_hz: Annotated[float, Meta(ge=20.0, le=1000.0, description="docs/design.md: at least 20 Hz")] = 50.0
    event_log: Annotated[str, Meta(pattern=_NON_BLANK, description="a non-empty path")] = "rowpilot-events.jsonl"
    event_log_max_bytes: Annotated[int, Meta(ge=4096)] = 10_000_000
    # Engage only with the driver's hands off: below the +-400 mV a steering
    # driver produces (docs/paper-wheeled-steering.md "Driver override"; the PVED-CL waits
    # for "not intended to steer" likewise). Must not exceed torque_threshold_mv.
    engage_torque_max_mv: Annotated[float, Meta(gt=0.0, le=5000.0)] = 200.0
    # After engaging, the ECU / controller may report manual this long before it
    # counts as a disagreeing mode (docs/design.md "an ECU mode that disagrees").
    ecu_settle_s: Annotated[float, Meta(ge=0.0, le=2.0)] = 0.3
    # Speed below min_speed_mps (or unknown) is tolerated this long in auto
    # (a slow headland turn); above max_speed_mps trips at once.
    low_speed_grace_s: Annotated[float, Meta(ge=0.0, le=60.0)] = 2.0
    # Services whose health/<name> liveliness token must be present; empty = the
    # vehicle kind's set (services.supervisor.core.DEFAULT_REQUIRED_SERVICES).
    required_services: Annotated[
        tuple[Annotated[str, Meta(pattern=_SERVICE_NAME, description="a service name (no spaces or * $ / ? #)")], ...],
        Meta(description="a list of service names"),
    ] = ()
    # Engage only on a fix from enough satellites with a good geometry (an RTK
    # fixed solution needs 5; HDOP above ~2.5 means poorly spread satellites).
    engage_min_sats: Annotated[int, Meta(ge=4, le=64, description="a 3D fix needs 4 satellites")] = 5
    engage_max_hdop: Annotated[float, Meta(gt=0.0, le=20.0)] = 2.5
    # Corrections (RTCM over NTRIP, a radio, a base): engage only when the
    # receiver's correction age (GGA) or, without it, gnss/corrections' is below
    # engage_max_correction_age_s; an alarm past correction_alarm_age_s.
    engage_max_correction_age_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 5.0
    correction_alarm_age_s: Annotated[float, Meta(gt=0.0, le=120.0)] = 10.0

    def __post_init__(self) -> None:
        # Rules across keys.
        if not self.min_speed_mps < self.max_speed_mps:
            raise InvalidValue("min_speed_mps", self.min_speed_mps,
                               f"below supervisor.max_speed_mps = {self.max_speed_mps!r}")
        if self.engage_torque_max_mv > self.torque_threshold_mv:
            raise InvalidValue("engage_torque_max_mv", self.engage_torque_max_mv,
                               f"at most supervisor.torque_threshold_mv = {self.torque_threshold_mv!r}")
        if self.engage_max_correction_age_s > self.correction_alarm_age_s:
            raise InvalidValue("engage_max_correction_age_s", self.engage_max_correction_age_s,
                               f"at most supervisor.correction_alarm_age_s = {self.correction_alarm_age_s!r}")


class NtripConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot ntrip`` (docs/ntrip.md): RTCM corrections from an NTRIP caster.

    ``caster``: HOST:PORT ("" = none configured). ``mountpoint``: the stream; with
    ``nearest`` the sourcetable's nearest RTCM 3 stream to the vehicle's fix is
    taken instead (when ``mountpoint`` is empty, or always). ``revision``: 1
    (HTTP/1.0-style, GGA in the body) or 2 (HTTP/1.1 chunked, ``Ntrip-GGA``
    header). ``gga_interval_s``: GGA upload from the latest fix (VRS casters drop
    clients that send none; 0 = never). ``stall_timeout_s``: no bytes this long
    reconnects. Reconnects back off from ``backoff_initial_s`` to
    ``backoff_max_s``; after ``failures_before_slow`` failures in a row never
    faster than every ``slow_retry_s`` (public casters ban fast reconnects).
    """

    caster: Annotated[str, Meta(pattern=r"^$|^\S+:\d{1,5}$", description="HOST:PORT, e.g. caster.example:2101")] = ""
    mountpoint: Annotated[str, Meta(pattern=r"^[^\s/?#]*$", description="a mountpoint name (no blanks, / ? #)")] = ""
    nearest: bool = False
    user: str = ""
    password: str = ""
    tls: bool = False
    tls_ca_file: str = ""  # "" = the system's certificate authorities
    revision: Annotated[int, Meta(ge=1, le=2, description="1 or 2")] = 2
    gga_interval_s: Annotated[float, Meta(ge=0.0, le=600.0)] = 10.0
    stall_timeout_s: Annotated[float, Meta(ge=1.0, le=120.0)] = 10.0
    connect_timeout_s: Annotated[float, Meta(ge=0.5, le=60.0)] = 10.0
    backoff_initial_s: Annotated[float, Meta(ge=0.1, le=60.0)] = 1.0
    backoff_max_s: Annotated[float, Meta(ge=10.0, le=600.0, description="public casters ban fast reconnects")] = 60.0
    failures_before_slow: Annotated[int, Meta(ge=1, le=20)] = 3
    slow_retry_s: Annotated[float, Meta(ge=10.0, le=600.0, description="at least 10 s")] = 10.0

    def __post_init__(self) -> None:
        if self.backoff_initial_s > self.backoff_max_s:
            raise InvalidValue("backoff_initial_s", self.backoff_initial_s,
                               f"at most ntrip.backoff_max_s = {self.backoff_max_s!r}")


class RtcmSerialConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot rtcm-serial`` (docs/ntrip.md): RTCM 3 from a radio modem or a base
    receiver on a serial port ("" = none configured) onto gnss/rtcm."""

    port: str = ""
    baud: Annotated[int, Meta(gt=0, description="a baud rate")] = 57600
    stall_timeout_s: Annotated[float, Meta(ge=1.0, le=120.0)] = 10.0


class LaunchConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """What ``rowpilot up`` starts."""

    services: tuple[str, ...] = ()


class SecurityConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Who may steer (docs/security.md). ``grant_key_file``: the vehicle's grant key,
    created (0600) by the first of the supervisor and the bridges to start; only
    they may read it: the supervisor signs its auto grants with it, the bridges
    check them."""

    grant_key_file: Annotated[str, Meta(pattern=_NON_BLANK, description="a non-empty path")] = "rowpilot-grant.key"


class WebConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """``rowpilot web``, the cab display (docs/web.md).

    ``http``: where the page is served (localhost unless told otherwise).
    ``password`` / ``token``: the secrets a login takes (either; "" = none): with
    neither, the page is view-only. A config holding one must be readable only
    by the web server's user. ``view_login``: viewing needs a login too.
    ``implement_width_m``: the swath drawn behind the vehicle (0: its own width).
    """

    http: Annotated[str, Meta(pattern=r"^\S+:\d{1,5}$", description="HOST:PORT, e.g. 127.0.0.1:8080")] = \
        "127.0.0.1:8080"
    password: str = ""
    token: str = ""
    view_login: bool = False
    push_hz: Annotated[float, Meta(ge=0.5, le=10.0, description="the page is pushed at most 10 Hz")] = 10.0
    session_ttl_s: Annotated[float, Meta(ge=60.0, le=7 * 86400.0)] = 12 * 3600.0
    engage_timeout_s: Annotated[float, Meta(gt=0.0, le=10.0)] = 2.0
    implement_width_m: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.0
    # One press of a nudge button (supervisor/nudge; the supervisor's own limits decide).
    nudge_step_m: Annotated[float, Meta(gt=0.0, le=0.5)] = 0.05

    def __post_init__(self) -> None:
        for key in ("password", "token"):
            value = getattr(self, key)
            if value and (len(value) < 8 or value != value.strip()):
                raise InvalidValue(key, "***", "at least 8 characters without surrounding blanks, or empty (none)")


class VehicleConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The whole file: ``id`` and ``kind`` from its ``[vehicle]`` table, one field per section."""

    id: str
    kind: VehicleKind
    zenoh: ZenohSettings = ZenohSettings()
    wheeled: WheeledGeometry = WheeledGeometry()
    tracked: TrackedGeometry = TrackedGeometry()
    antenna: AntennaConfig = AntennaConfig()
    gnss: GnssConfig = GnssConfig()
    compass: CompassConfig = CompassConfig()
    can: CanConfig = CanConfig()
    serial_steering: SerialSteeringConfig = SerialSteeringConfig()
    isobus: IsobusConfig = IsobusConfig()
    curvature: CurvatureConfig = CurvatureConfig()
    navigator: NavigatorConfig = NavigatorConfig()
    steering: SteeringConfig = SteeringConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    launch: LaunchConfig = LaunchConfig()
    security: SecurityConfig = SecurityConfig()
    ntrip: NtripConfig = NtripConfig()
    rtcm_serial: RtcmSerialConfig = RtcmSerialConfig()
    web: WebConfig = WebConfig()


T = TypeVar("T", bound=msgspec.Struct)


def load_vehicle_config(path: str | Path) -> VehicleConfig:
    """Read and validate a vehicle TOML file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read vehicle config: {err.strerror or err}") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    return vehicle_config_from_dict(data, source=str(path))


def vehicle_config_from_dict(data: dict[str, Any], source: str = "<config>") -> VehicleConfig:
    """Build a :class:`VehicleConfig` from a parsed TOML document.

    The ``[vehicle]`` table carries ``id`` and ``kind``; every other table maps to
    the section of the same name.
    """
    flat = dict(data)
    vehicle = flat.pop("vehicle", None)
    if not isinstance(vehicle, dict):
        raise ConfigError(f"{source}: missing [vehicle] table with 'id' and 'kind'")
    for key in ("id", "kind"):
        if key not in vehicle:
            raise ConfigError(f"{source}: vehicle.{key} is required")
    extra = set(vehicle) - {"id", "kind"}
    if extra:
        raise ConfigError(f"{source}: vehicle: unknown key(s) {', '.join(sorted(extra))}")
    try:
        VehicleKind(vehicle["kind"])
    except ValueError as err:
        allowed = ", ".join(repr(k.value) for k in VehicleKind)
        raise ConfigError(f"{source}: vehicle.kind = {vehicle['kind']!r} must be one of {allowed}") from err
    flat["id"] = vehicle["id"]
    flat["kind"] = vehicle["kind"]
    cfg = _convert(flat, VehicleConfig, source)
    try:
        validate_vehicle_id(cfg.id)
    except InvalidKeyError as err:
        raise ConfigError(f"{source}: vehicle.id: {err}") from err
    return cfg


def default_vehicle_config(vehicle: str, kind: VehicleKind = VehicleKind.TRACKED) -> VehicleConfig:
    """Defaults for everything, for running a service with no config file."""
    try:
        validate_vehicle_id(vehicle)
    except InvalidKeyError as err:
        raise ConfigError(f"--vehicle: {err}") from err
    return VehicleConfig(id=vehicle, kind=kind)


def replace_section(cfg: T, *, source: str = "override", **changes: Any) -> T:
    """``cfg`` (the VehicleConfig or one section) with ``changes`` (CLI overrides),
    checked against the declaration as a file is: a ConfigError names ``source``
    and the dotted key. ``replace_section(cfg)`` checks ``cfg`` as it is."""
    data = msgspec.to_builtins(cfg)
    data.update(msgspec.to_builtins(changes))
    return _convert(data, type(cfg), source)


# -- msgspec's errors, as one line naming the file and the dotted key --------------------


def _convert(data: dict[str, Any], cls: type[T], source: str) -> T:
    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as err:
        raise ConfigError(_describe_error(err, data, cls, source)) from err


@functools.cache
def _section_names() -> dict[type, str]:
    return {f.type: f.name for f in msgspec.structs.fields(VehicleConfig) if isinstance(f.type, type)}


_AT = re.compile(r"^(?P<text>.*) - at `\$(?P<path>[^`]*)`$", re.DOTALL)
_STEP = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")
_UNITS = {"s": "s", "ms": "ms", "m": "m", "mv": "mV", "hz": "Hz", "deg": "deg", "pct": "%", "mps": "m/s",
          "periods": "periods", "bytes": "bytes"}
_TOML_TYPES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "a table"}


def _describe_error(err: msgspec.ValidationError, data: Any, cls: type, source: str) -> str:
    match = _AT.match(str(err))
    text, path = (match["text"], match["path"]) if match else (str(err), "")
    steps: list[str | int] = [name if name else int(index) for name, index in _STEP.findall(path)]
    section = _section_names().get(cls)  # a section converted on its own (replace_section)
    names = ([section] if section else []) + steps
    dotted = "".join(f"[{s}]" if isinstance(s, int) else f".{s}" for s in names).lstrip(".")
    if dotted in ("id", "kind"):
        dotted = f"vehicle.{dotted}"
    info, description = _type_at(msgspec.inspect.type_info(cls), steps)
    value = _value_at(data, steps)

    cause = err.__cause__
    if isinstance(cause, InvalidValue):  # a section's own rule (__post_init__)
        return f"{source}: {dotted}.{cause.key} = {cause.value!r} must be {cause.what}"
    if text.startswith("Object contains unknown field") and isinstance(info, msgspec.inspect.StructType) \
            and isinstance(value, dict):
        fields = {f.name for f in info.fields}
        known = sorted(fields - {"id", "kind"} if info.cls is VehicleConfig else fields)
        at = f"{dotted}." if dotted else ""
        keys = ", ".join(at + k for k in sorted(set(value) - fields))
        return f"{source}: unknown key(s) {keys} (known: {', '.join(known)})"
    missing = re.match(r"Object missing required field `([^`]*)`", text)
    if missing:
        return f"{source}: {dotted + '.' if dotted else ''}{missing[1]} is required"
    if info is None:  # not expected: msgspec named a path this module cannot follow
        return f"{source}: {dotted}: {text}"
    key = next((s for s in reversed(steps) if isinstance(s, str)), "")
    got = ""
    if text.startswith("Expected `") and ", got `" in text:
        got = f" ({_TOML_TYPES.get(type(value), type(value).__name__)})"
    return f"{source}: {dotted} = {value!r}{got} must be {_what(info, description, key)}"


def _type_at(info: Any, steps: list[str | int]) -> tuple[Any, str]:
    """The declared type at ``steps`` below ``info`` and the nearest description."""
    description = ""
    for step in [None, *steps]:
        if isinstance(step, str) and isinstance(info, msgspec.inspect.StructType):
            found = [f.type for f in info.fields if f.name == step]
            if not found:
                return None, ""
            info, description = found[0], ""
        elif isinstance(step, int) and isinstance(info, (msgspec.inspect.VarTupleType, msgspec.inspect.ListType)):
            info = info.item_type
        elif step is not None:
            return None, ""
        while isinstance(info, msgspec.inspect.Metadata):
            description = (info.extra_json_schema or {}).get("description", description)
            info = info.type
    return info, description


def _value_at(data: Any, steps: list[str | int]) -> Any:
    for step in steps:
        try:
            data = data[step]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def _what(info: Any, description: str, key: str) -> str:
    """What a value of the declared type ``info`` must be, in words."""
    if isinstance(info, (msgspec.inspect.FloatType, msgspec.inspect.IntType)):
        noun = "a number" if isinstance(info, msgspec.inspect.FloatType) else "an integer"
        limits = _range_text(info, _UNITS.get(key.rsplit("_", 1)[-1], ""))
        if not limits:
            return description or noun
        return f"{noun} {limits}" + (f" ({description})" if description else "")
    if isinstance(info, msgspec.inspect.EnumType):
        return "one of " + ", ".join(repr(m.value) for m in info.cls)
    if isinstance(info, msgspec.inspect.BoolType):
        return "true or false"
    if isinstance(info, msgspec.inspect.StrType):
        return description or "a string"
    if isinstance(info, (msgspec.inspect.VarTupleType, msgspec.inspect.ListType)):
        return description or "a list"
    if isinstance(info, msgspec.inspect.StructType):
        return "a table"
    return description or type(info).__name__


def _range_text(info: Any, unit: str) -> str:
    unit = f" {unit}" if unit else ""
    low = info.gt if info.gt is not None else info.ge
    high = info.lt if info.lt is not None else info.le
    if low is not None and high is not None:
        return (f"in {'(' if info.gt is not None else '['}{_number(low)}, {_number(high)}"
                f"{')' if info.lt is not None else ']'}{unit}")
    if low is not None:
        return f"{'above' if info.gt is not None else 'at least'} {_number(low)}{unit}"
    if high is not None:
        return f"{'below' if info.lt is not None else 'at most'} {_number(high)}{unit}"
    return ""


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))
