"""Vehicle configuration: one TOML file per vehicle (deploy/vehicles/), loaded here only.

The file is read into frozen dataclasses. Every key is checked: an unknown key, a
wrong type or an out-of-range value is refused with a :class:`ConfigError` that
names the file, the dotted key and what is wrong, before any service starts.
Sections a vehicle does not use keep their defaults.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from rowpilot.protocol.errors import InvalidKeyError
from rowpilot.protocol.keys import validate_vehicle_id
from rowpilot.protocol.messages import VehicleKind
from rowpilot.services.runtime.errors import ConfigError

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohMode(str, enum.Enum):
    CLIENT = "client"
    PEER = "peer"
    ROUTER = "router"


@dataclass(frozen=True)
class ZenohSettings:
    """How a service joins Zenoh. Multicast scouting is always off unless the
    JSON5 ``config_file`` turns it on explicitly (loopback-only machines, and a
    vehicle network should not be flooded by discovery traffic)."""

    mode: ZenohMode = ZenohMode.CLIENT
    # Empty: the JSON5 file's endpoints, else (client) DEFAULT_ROUTER_ENDPOINT /
    # (router) listen on DEFAULT_ROUTER_ENDPOINT (services/runtime/zenoh_session.py).
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str = ""
    # Link lease: how long a frozen peer keeps its liveliness token (DESIGN.md:
    # 10 s by default in Zenoh; the supervisor's own deadlines catch hangs).
    lease_ms: int = 0


@dataclass(frozen=True)
class WheeledGeometry:
    """Wheeled vehicle geometry (wheeled-steering.md: sprayer chassis / tractor)."""

    wheelbase_m: float = 2.8
    kingpin_track_m: float = 1.6
    max_wheel_angle_deg: float = 40.0  # the ECU protocol's range
    min_turn_radius_m: float = 4.5


@dataclass(frozen=True)
class TrackedGeometry:
    """Tracked orchard sprayer (orchard-navigation.md: L = 1 m, 1.9 x 1.8 m)."""

    track_distance_m: float = 1.0
    length_m: float = 1.9
    width_m: float = 1.8


@dataclass(frozen=True)
class AntennaConfig:
    """Primary antenna relative to the control point (lever arm), metres."""

    height_m: float = 1.5
    forward_m: float = 0.0
    left_m: float = 0.0


@dataclass(frozen=True)
class GnssConfig:
    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    rate_hz: float = 10.0
    # Local frame origin; NaN = take the first RTK-fixed position.
    origin_lat_deg: float = math.nan
    origin_lon_deg: float = math.nan
    origin_alt_m: float = 0.0


class CompassProtocol(str, enum.Enum):
    TCM = "tcm"
    NMEA = "nmea"


@dataclass(frozen=True)
class CompassConfig:
    port: str = "/dev/ttyUSB1"
    baud: int = 38400
    protocol: CompassProtocol = CompassProtocol.TCM
    rate_hz: float = 20.0
    mount_offset_deg: float = 0.0
    declination_deg: float = 0.0


@dataclass(frozen=True)
class CanConfig:
    """``rowpilot bridge-can`` (docs/bridges.md): the python-can bus to the ECU.

    ``interface``: any python-can interface (socketcan, slcan, pcan, kvaser,
    virtual, ...). ``log_file``: candump-format log of every frame ("" = off).
    ``slcan_sleep_after_open_s``: python-can waits 2 s after opening an slcan
    port by default (for adapters that reset on open); USB-CAN dongles speaking
    slcan (CANable, CANUSB) need none, and every second spent here is a second
    the ECU runs on its own 200 ms timeout after a reconnect.
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 500_000
    log_file: str = ""
    rate_hz: float = 50.0  # spec: 0x005 at 50 Hz
    # A steer/command older than this (by receipt) is not sent as auto: 5 periods
    # of the steering service's 50 Hz.
    command_timeout_s: float = 0.1
    reconnect_initial_s: float = 0.1
    reconnect_max_s: float = 2.0
    slcan_sleep_after_open_s: float = 0.0
    # SCHED_FIFO priority of the bridge process, 1..99 (0 = normal scheduling);
    # bridge/realtime.py says why and what it needs.
    realtime_priority: int = 0


@dataclass(frozen=True)
class SerialSteeringConfig:
    """``rowpilot bridge-serial`` (docs/bridges.md, docs/protocol-rs232.md)."""

    port: str = "/dev/ttyS0"
    baud: int = 115200
    rate_hz: float = 50.0  # docs/protocol-rs232.md: 50 Hz default, 10 Hz minimum
    command_timeout_s: float = 0.1
    reconnect_initial_s: float = 0.1
    reconnect_max_s: float = 2.0
    realtime_priority: int = 0  # as can.realtime_priority


@dataclass(frozen=True)
class NavigatorConfig:
    """Navigator (docs/navigation.md). ``controller``: a name in
    services.navigator.controllers.CONTROLLERS; ``mission``: a mission file."""

    controller: str = "rowpilot"
    mission: str = ""
    max_fix_age_s: float = 0.35
    # Segment switching: advance early (corner cutting) only within this distance
    # of the segment's end; at most this many segments per fix.
    switch_window_m: float = 1.0
    max_segment_advance: int = 4


@dataclass(frozen=True)
class SteeringConfig:
    """The steering service (docs/steering.md).

    WAS calibration (wheel-angle sensor on the right front kingpin): the true
    wheel angle is ``was_gain * sensor_deg + was_zero_offset_deg``; measured by
    ``rowpilot calibrate was``. ``heading_*``: the tracked sprayer's heading PID
    (u in %, error in deg). ``monitor_*``: the actuator stuck/runaway monitor.
    """

    rate_hz: float = 50.0
    was_zero_offset_deg: float = 0.0
    was_gain: float = 1.0
    # A nav/steer_request older than this (by receipt) is stale: wheeled holds the
    # last set-point in manual, tracked releases both clutches in manual.
    request_timeout_s: float = 0.5
    heading_timeout_s: float = 0.25  # 5 periods of the 20 Hz compass
    # Fitted with sim.tracked in the lockstep simulator (docs/simulation.md, Calibration):
    # a +-10 deg step at 2 km/h overshoots ~15 % and peaks at ~0.55 s (paper: 15.3 %,
    # 0.54 s). Keep in agreement with services/steering/heading_pid.py HeadingPidParams.
    heading_kp: float = 10.0
    heading_ki: float = 0.0
    heading_kd: float = 0.3
    heading_integral_limit_pct: float = 30.0
    # docs/steering.md "Small corrections": 0.25 deg + 0.15 deg (was 0.5 + 0.3, which
    # ignored every correction under 0.8 deg: a +-15 cm limit cycle on the rows), and a
    # 30 % flow floor that crosses the clutch's free travel in 0.11 s (was 15 %: 0.22 s).
    heading_deadband_deg: float = 0.25
    heading_hysteresis_deg: float = 0.15
    heading_min_flow_pct: float = 30.0
    heading_max_flow_pct: float = 100.0
    heading_derivative_filter_s: float = 0.05
    monitor_error_deg: float = 2.0
    monitor_stuck_motion_deg: float = 0.5
    monitor_stuck_window_s: float = 1.0
    monitor_ramp_margin_s: float = 0.5
    monitor_runaway_away_deg: float = 3.0
    monitor_runaway_window_s: float = 0.5
    monitor_reversal_s: float = 0.2
    monitor_tracking_lag_s: float = 0.3


@dataclass(frozen=True)
class SupervisorConfig:
    """Safety thresholds (DESIGN.md, Safety rules; wheeled-steering.md override)."""

    torque_threshold_mv: float = 800.0
    status_timeout_s: float = 0.2
    stale_periods: float = 3.0
    rtk_float_grace_s: float = 2.0
    safe_distance_m: float = 0.3
    # On headland segments and turns (no tree rows beside the path) the corridor
    # is the headland's: a wider limit (assumed: 1 m inside an 8 m headland).
    headland_safe_distance_m: float = 1.0
    min_speed_mps: float = 0.1
    max_speed_mps: float = 4.0
    grant_ttl_s: float = 0.2
    mode_rate_hz: float = 50.0
    event_log: str = "rowpilot-events.jsonl"
    event_log_max_bytes: int = 10_000_000
    # Engage only with the driver's hands off: below the +-400 mV a steering
    # driver produces (wheeled-steering.md "Driver override"; the PVED-CL waits
    # for "not intended to steer" likewise). Must not exceed torque_threshold_mv.
    engage_torque_max_mv: float = 200.0
    # After engaging, the ECU / controller may report manual this long before it
    # counts as a disagreeing mode (DESIGN.md "an ECU mode that disagrees").
    ecu_settle_s: float = 0.3
    # Speed below min_speed_mps (or unknown) is tolerated this long in auto
    # (a slow headland turn); above max_speed_mps trips at once.
    low_speed_grace_s: float = 2.0
    # Services whose health/<name> liveliness token must be present; empty = the
    # vehicle kind's set (services.supervisor.core.DEFAULT_REQUIRED_SERVICES).
    required_services: tuple[str, ...] = ()


@dataclass(frozen=True)
class LaunchConfig:
    """What ``rowpilot up`` starts."""

    services: tuple[str, ...] = ()


@dataclass(frozen=True)
class VehicleConfig:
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
    navigator: NavigatorConfig = NavigatorConfig()
    steering: SteeringConfig = SteeringConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    launch: LaunchConfig = LaunchConfig()


# Range checks beyond the type: (dotted key) -> (predicate, what it must be).
_CHECKS: dict[str, tuple[typing.Callable[[Any], bool], str]] = {
    "wheeled.wheelbase_m": (lambda v: 0.5 <= v <= 10.0, "between 0.5 and 10 m"),
    "wheeled.kingpin_track_m": (lambda v: 0.3 <= v <= 5.0, "between 0.3 and 5 m"),
    "wheeled.max_wheel_angle_deg": (lambda v: 0.0 < v <= 40.0, "in (0, 40] deg (the ECU protocol's range)"),
    "wheeled.min_turn_radius_m": (lambda v: v > 0.0, "positive"),
    "tracked.track_distance_m": (lambda v: 0.2 <= v <= 5.0, "between 0.2 and 5 m"),
    "gnss.baud": (lambda v: v > 0, "a positive baud rate"),
    "gnss.rate_hz": (lambda v: 0.0 < v <= 100.0, "in (0, 100] Hz"),
    "gnss.origin_lat_deg": (lambda v: math.isnan(v) or -90.0 <= v <= 90.0, "a latitude in [-90, 90]"),
    "gnss.origin_lon_deg": (lambda v: math.isnan(v) or -180.0 <= v <= 180.0, "a longitude in [-180, 180]"),
    "compass.baud": (lambda v: v > 0, "a positive baud rate"),
    "compass.rate_hz": (lambda v: 0.0 < v <= 100.0, "in (0, 100] Hz"),
    "can.bitrate": (lambda v: 10_000 <= v <= 1_000_000, "between 10 kbit/s and 1 Mbit/s"),
    "can.interface": (lambda v: bool(v.strip()), "a python-can interface name"),
    "can.channel": (lambda v: bool(v.strip()), "a non-empty channel"),
    "can.rate_hz": (lambda v: 10.0 <= v <= 200.0, "in [10, 200] Hz (the ECU times out after 200 ms)"),
    "can.command_timeout_s": (lambda v: 0.02 <= v <= 0.2, "in [0.02, 0.2] s"),
    "can.reconnect_initial_s": (lambda v: 0.01 <= v <= 10.0, "in [0.01, 10] s"),
    "can.reconnect_max_s": (lambda v: 0.01 <= v <= 60.0, "in [0.01, 60] s"),
    "can.slcan_sleep_after_open_s": (lambda v: 0.0 <= v <= 5.0, "in [0, 5] s"),
    "can.realtime_priority": (lambda v: 0 <= v <= 99, "0 (normal scheduling) or a SCHED_FIFO priority 1..99"),
    "serial_steering.baud": (lambda v: v > 0, "a positive baud rate"),
    "serial_steering.rate_hz": (lambda v: 10.0 <= v <= 200.0, "in [10, 200] Hz (docs/protocol-rs232.md: 10 Hz minimum)"),
    "serial_steering.command_timeout_s": (lambda v: 0.02 <= v <= 0.2, "in [0.02, 0.2] s"),
    "serial_steering.reconnect_initial_s": (lambda v: 0.01 <= v <= 10.0, "in [0.01, 10] s"),
    "serial_steering.reconnect_max_s": (lambda v: 0.01 <= v <= 60.0, "in [0.01, 60] s"),
    "serial_steering.realtime_priority": (lambda v: 0 <= v <= 99, "0 (normal scheduling) or a SCHED_FIFO priority 1..99"),
    "navigator.max_fix_age_s": (lambda v: 0.0 < v <= 5.0, "in (0, 5] s"),
    "navigator.switch_window_m": (lambda v: 0.0 <= v <= 10.0, "in [0, 10] m"),
    "navigator.max_segment_advance": (lambda v: 1 <= v <= 50, "between 1 and 50"),
    "steering.rate_hz": (lambda v: 1.0 <= v <= 200.0, "in [1, 200] Hz"),
    "steering.was_gain": (lambda v: 0.5 <= v <= 2.0, "between 0.5 and 2"),
    "steering.was_zero_offset_deg": (lambda v: -10.0 <= v <= 10.0, "within +-10 deg (a worse mounting must be fixed)"),
    "steering.request_timeout_s": (lambda v: 0.05 <= v <= 5.0, "in [0.05, 5] s"),
    "steering.heading_timeout_s": (lambda v: 0.05 <= v <= 5.0, "in [0.05, 5] s"),
    "steering.heading_kp": (lambda v: 0.0 <= v <= 100.0, "in [0, 100] %/deg"),
    "steering.heading_ki": (lambda v: 0.0 <= v <= 100.0, "in [0, 100] %/(deg s)"),
    "steering.heading_kd": (lambda v: 0.0 <= v <= 100.0, "in [0, 100] % s/deg"),
    "steering.heading_integral_limit_pct": (lambda v: 0.0 <= v <= 100.0, "in [0, 100] %"),
    "steering.heading_deadband_deg": (lambda v: 0.0 <= v <= 10.0, "in [0, 10] deg"),
    "steering.heading_hysteresis_deg": (lambda v: 0.0 <= v <= 5.0, "in [0, 5] deg"),
    "steering.heading_min_flow_pct": (lambda v: 0.0 <= v <= 100.0, "in [0, 100] %"),
    "steering.heading_max_flow_pct": (lambda v: 0.0 < v <= 100.0, "in (0, 100] %"),
    "steering.heading_derivative_filter_s": (lambda v: 0.0 <= v <= 1.0, "in [0, 1] s"),
    "steering.monitor_error_deg": (lambda v: 0.5 <= v <= 20.0, "in [0.5, 20] deg"),
    "steering.monitor_stuck_motion_deg": (lambda v: 0.0 < v <= 5.0, "in (0, 5] deg"),
    "steering.monitor_stuck_window_s": (lambda v: 0.1 <= v <= 10.0, "in [0.1, 10] s"),
    "steering.monitor_ramp_margin_s": (lambda v: 0.0 <= v <= 10.0, "in [0, 10] s"),
    "steering.monitor_runaway_away_deg": (lambda v: 0.5 <= v <= 20.0, "in [0.5, 20] deg"),
    "steering.monitor_runaway_window_s": (lambda v: 0.05 <= v <= 5.0, "in [0.05, 5] s"),
    "steering.monitor_reversal_s": (lambda v: 0.0 <= v <= 2.0, "in [0, 2] s"),
    "steering.monitor_tracking_lag_s": (lambda v: 0.0 <= v <= 2.0, "in [0, 2] s"),
    "supervisor.torque_threshold_mv": (lambda v: 0.0 < v <= 5000.0, "in (0, 5000] mV"),
    "supervisor.status_timeout_s": (lambda v: 0.0 < v <= 5.0, "in (0, 5] s"),
    "supervisor.stale_periods": (lambda v: v >= 1.0, "at least 1"),
    "supervisor.rtk_float_grace_s": (lambda v: v >= 0.0, "non-negative"),
    "supervisor.safe_distance_m": (lambda v: v > 0.0, "positive"),
    "supervisor.headland_safe_distance_m": (lambda v: v > 0.0, "positive"),
    "supervisor.grant_ttl_s": (lambda v: 0.0 < v <= 0.2, "in (0, 0.2] s (the bridge's 200 ms rule)"),
    "supervisor.mode_rate_hz": (lambda v: v >= 20.0, "at least 20 Hz (DESIGN.md)"),
    "supervisor.min_speed_mps": (lambda v: v >= 0.0, "non-negative"),
    "supervisor.max_speed_mps": (lambda v: 0.0 < v <= 15.0, "in (0, 15] m/s"),
    "supervisor.event_log": (lambda v: bool(v.strip()), "a non-empty path"),
    "supervisor.event_log_max_bytes": (lambda v: v >= 4096, "at least 4096 bytes"),
    "supervisor.engage_torque_max_mv": (lambda v: 0.0 < v <= 5000.0, "in (0, 5000] mV"),
    "supervisor.ecu_settle_s": (lambda v: 0.0 <= v <= 2.0, "in [0, 2] s"),
    "supervisor.low_speed_grace_s": (lambda v: 0.0 <= v <= 60.0, "in [0, 60] s"),
    "supervisor.required_services": (
        lambda v: all(bool(s) and not set(s) & set("*$/?# ") for s in v),
        "a list of service names (no spaces or key metacharacters)",
    ),
    "zenoh.lease_ms": (lambda v: v == 0 or v >= 100, "0 (Zenoh default) or at least 100 ms"),
}

T = TypeVar("T")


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
    data = dict(data)
    vehicle = data.pop("vehicle", None)
    if not isinstance(vehicle, dict):
        raise ConfigError(f"{source}: missing [vehicle] table with 'id' and 'kind'")
    flat = dict(data)
    for key in ("id", "kind"):
        if key not in vehicle:
            raise ConfigError(f"{source}: vehicle.{key} is required")
    extra = set(vehicle) - {"id", "kind"}
    if extra:
        raise ConfigError(f"{source}: vehicle: unknown key(s) {', '.join(sorted(extra))}")
    flat["id"] = vehicle["id"]
    try:
        flat["kind"] = VehicleKind(vehicle["kind"])
    except ValueError as err:
        allowed = ", ".join(repr(k.value) for k in VehicleKind)
        raise ConfigError(f"{source}: vehicle.kind = {vehicle['kind']!r} must be one of {allowed}") from err
    cfg = _build(VehicleConfig, flat, source, "")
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


def replace_section(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` for config objects (CLI overrides)."""
    return dataclasses.replace(cfg, **changes)  # type: ignore[type-var]


def _build(cls: type[T], data: Any, source: str, prefix: str) -> T:
    where = prefix.rstrip(".") or "top level"
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: [{where}] must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(
            f"{source}: unknown key(s) {', '.join(prefix + k for k in sorted(unknown))}"
            f" (known: {', '.join(sorted(fields))})"
        )
    values: dict[str, Any] = {}
    for name, f in fields.items():
        dotted = prefix + name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{source}: {dotted} is required")
            continue
        values[name] = _convert(hints[name], data[name], source, dotted)
        check = _CHECKS.get(dotted)
        if check is not None and not check[0](values[name]):
            raise ConfigError(f"{source}: {dotted} = {data[name]!r} must be {check[1]}")
    return cls(**values)


def _convert(tp: Any, value: Any, source: str, dotted: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, source, dotted + ".")
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _convert(arg, value, source, dotted)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{source}: {dotted}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{source}: {dotted} must be a list, got {type(value).__name__} {value!r}")
        (item_tp, _ellipsis) = typing.get_args(tp)
        return tuple(_convert(item_tp, v, source, f"{dotted}[{i}]") for i, v in enumerate(value))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        try:
            return tp(value)
        except ValueError as err:
            allowed = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(f"{source}: {dotted} = {value!r} must be one of {allowed}") from err
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {dotted} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {dotted} must be an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {dotted} must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {dotted} must be a string, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"{source}: {dotted}: unsupported config type {tp!r}")  # a bug in this module
