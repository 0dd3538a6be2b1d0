"""Message types for every key of the design's table, and their JSON encoding.

Payloads are JSON objects (readable by any Zenoh tool, ``z_sub`` included); field
names carry their units. Every message has ``stamp``: UNIX seconds when the data
was taken or received (docs/design.md, "Key space").

Types are ``msgspec.Struct`` (frozen): msgspec validates types and ranges while it
decodes and reports the path of the offending field, which is what a decode error
must name. Unknown fields are ignored, so a newer publisher can add fields without
breaking an older subscriber. Decoding goes through :func:`decode` only; it raises
:class:`~protocol.errors.MessageDecodeError` (key, field, reason) and nothing else.
"""

from __future__ import annotations

import enum
import re
from typing import Annotated, Any, Final, TypeVar

import msgspec

from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal

# -- constrained scalar types ------------------------------------------------------

Latitude = Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
Longitude = Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]
Heading = Annotated[float, msgspec.Meta(ge=0.0, lt=360.0)]
SignedAngle = Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
NonNegativeInt = Annotated[int, msgspec.Meta(ge=0)]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Percent = Annotated[float, msgspec.Meta(ge=0.0, le=100.0)]
GgaQuality = Annotated[int, msgspec.Meta(ge=0, le=9)]
Stamp = Annotated[float, msgspec.Meta(ge=0.0)]
Nonce = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]  # a bridge's grant challenge (protocol/grant.py)


class Mode(str, enum.Enum):
    """Steering mode (supervisor, bridge and ECU speak the same two words)."""

    MANUAL = "manual"
    AUTO = "auto"


class VehicleKind(str, enum.Enum):
    WHEELED = "wheeled"
    TRACKED = "tracked"
    # A steer-ready tractor: its own steering controller takes ISO 11783-7 curvature
    # commands over ISOBUS (docs/isobus.md).
    ISOBUS = "isobus"


class ValveDirection(str, enum.Enum):
    """Which 5/2 valve is energised on the tracked sprayer (which clutch is pulled)."""

    NONE = "none"
    LEFT = "left"
    RIGHT = "right"


class Severity(str, enum.Enum):
    INFO = "info"
    WARNING = "warning"
    CRITICAL = "critical"


class GgaFixQuality(enum.IntEnum):
    """GGA fix quality (NMEA 0183 field 6); the values gnss/fix carries."""

    INVALID = 0
    GPS = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    DEAD_RECKONING = 6
    MANUAL = 7
    SIMULATION = 8
    SBAS = 9  # not in NMEA itself; some vendors (ComNav, NovAtel) use 9 for SBAS/WAAS


class NavEventKind(str, enum.Enum):
    MISSION_LOADED = "mission_loaded"
    ROW_STARTED = "row_started"
    ROW_FINISHED = "row_finished"
    TURN_STARTED = "turn_started"
    TURN_FINISHED = "turn_finished"
    MISSION_COMPLETE = "mission_complete"


class Message(msgspec.Struct, frozen=True, kw_only=True):
    """Base of every payload. ``stamp``: UNIX seconds when taken or received."""

    stamp: Stamp


# -- gnss ----------------------------------------------------------------------------


class GnssFix(Message, frozen=True, kw_only=True):
    """One receiver epoch: GGA merged with RMC/VTG (and GST) of the same epoch.

    ``east_m``/``north_m``/``up_m`` are in the local tangent plane about the
    configured origin (None until the origin is known, e.g. while waiting for the
    first RTK-fixed position when none is configured).
    """

    lat_deg: Latitude
    lon_deg: Longitude
    alt_m: float | None = None  # above MSL; None when the receiver gives none (never 0 for "unknown")
    quality: GgaQuality
    sats: NonNegativeInt | None = None  # None: the receiver did not say
    hdop: NonNegative | None = None
    east_m: float | None = None
    north_m: float | None = None
    up_m: float | None = None
    speed_mps: NonNegative | None = None
    course_deg: Heading | None = None
    utc_tod_s: Annotated[float, msgspec.Meta(ge=0.0, lt=86401.0)] | None = None
    receiver_time_s: Stamp | None = None
    diff_age_s: NonNegative | None = None
    sigma_east_m: NonNegative | None = None
    sigma_north_m: NonNegative | None = None
    sigma_up_m: NonNegative | None = None
    antenna: str = "primary"
    # GSA / GSV (also on gnss/sky), GST's error ellipse, GBS's integrity, GNS's modes.
    pdop: NonNegative | None = None
    vdop: NonNegative | None = None
    sats_in_view: NonNegativeInt | None = None
    sigma_major_m: NonNegative | None = None
    sigma_minor_m: NonNegative | None = None
    sigma_orientation_deg: Heading | None = None
    integrity_north_m: float | None = None  # GBS expected errors, as sent (some receivers sign them)
    integrity_east_m: float | None = None
    integrity_up_m: float | None = None
    modes: str | None = None  # GNS: one mode letter per constellation ("RR", "FN"...)


class SkySatellite(msgspec.Struct, frozen=True, kw_only=True):
    """One satellite in view (GSV), ``used`` when a GSA lists it."""

    system: str  # the GSV talker: GP, GL, GA, GB, GQ, GI
    svid: NonNegativeInt
    elevation_deg: Annotated[int, msgspec.Meta(ge=-90, le=90)] | None = None
    azimuth_deg: Annotated[int, msgspec.Meta(ge=0, lt=360)] | None = None
    snr_dbhz: Annotated[int, msgspec.Meta(ge=0, le=99)] | None = None
    used: bool = False


class GnssSky(Message, frozen=True, kw_only=True):
    """gnss/sky: satellites and DOPs of one receiver epoch (GSA, GSV), once per
    epoch that carries them."""

    utc_tod_s: Annotated[float, msgspec.Meta(ge=0.0, lt=86401.0)] | None = None
    sats_in_view: NonNegativeInt | None = None
    sats_used: NonNegativeInt | None = None
    fix_type: Annotated[int, msgspec.Meta(ge=1, le=3)] | None = None  # GSA: 1 none, 2 2D, 3 3D
    pdop: NonNegative | None = None
    hdop: NonNegative | None = None
    vdop: NonNegative | None = None
    satellites: tuple[SkySatellite, ...] = ()


class RtcmFrames(Message, frozen=True, kw_only=True):
    """gnss/rtcm: whole RTCM 3 frames (preamble to CRC-24Q, each checked), for
    ``rowpilot gnss`` to write to the receiver; bytes are base64 in the JSON.
    ``seq`` counts the publisher's messages, so a reader sees a gap."""

    source: str = ""
    seq: NonNegativeInt = 0
    frames: tuple[bytes, ...] = ()


class GnssCorrections(Message, frozen=True, kw_only=True):
    """gnss/corrections: the state of the corrections link, once a second and
    on every change. ``age_s``: time since the last RTCM frame at ``stamp``
    (None: none yet); ``message_types``: frames counted by RTCM message number."""

    source: str  # "ntrip", "serial", "file", "base"
    state: str  # "connecting", "streaming", "stalled", "backoff", "refused", "stopped"
    connected: bool = False
    caster: str = ""
    mountpoint: str = ""
    age_s: NonNegative | None = None
    bytes_per_s: NonNegative = 0.0
    frames: NonNegativeInt = 0
    bad_frames: NonNegativeInt = 0
    message_types: dict[str, int] = {}
    gga_sent: NonNegativeInt = 0
    reconnects: NonNegativeInt = 0
    retry_in_s: NonNegative | None = None
    error: str = ""


class GnssHeading(Message, frozen=True, kw_only=True):
    """Dual-antenna heading (true, clockwise from north)."""

    heading_deg: Heading
    quality: NonNegativeInt
    pitch_deg: SignedAngle | None = None
    roll_deg: SignedAngle | None = None
    baseline_m: NonNegative | None = None
    source: str = ""


# -- compass -------------------------------------------------------------------------


class CompassAttitude(Message, frozen=True, kw_only=True):
    """Tilt-compensated compass output with mounting offset and declination applied.

    ``reference`` says which north ``heading_deg`` is relative to ("true" once the
    declination has been applied, or when the device reports true heading); the
    two corrections applied here are carried so that a reader can undo them.
    ``source`` names the device protocol ("tcm", "nmea-hdt", "nmea-hdg").
    """

    heading_deg: Heading
    pitch_deg: SignedAngle | None = None  # None for heading-only (NMEA HDT/HDG) compasses
    roll_deg: SignedAngle | None = None
    reference: str = "true"
    declination_deg: SignedAngle = 0.0
    mount_offset_deg: SignedAngle = 0.0
    heading_status: int | None = None
    source: str = ""


# -- nav -------------------------------------------------------------------------------


class NavState(Message, frozen=True, kw_only=True):
    """Tracking state, once per fix. ``xte_m`` > 0 when the vehicle is left of the path."""

    xte_m: float
    heading_error_deg: SignedAngle
    segment: NonNegativeInt
    progress: Fraction
    done: bool
    ready: bool = True
    reason: str = ""
    segment_kind: str = ""
    row: NonNegativeInt | None = None
    distance_to_turn_m: NonNegative | None = None
    speed_mps: NonNegative | None = None
    controller: str = ""
    # The line's nudge (supervisor/nudge): the whole mission shifted by this, metres.
    nudge_east_m: float = 0.0
    nudge_north_m: float = 0.0


class SteerRequest(Message, frozen=True, kw_only=True):
    """What the navigator wants: bicycle angle (positive left) or, for the tracked
    vehicle, the heading change."""

    angle_deg: SignedAngle
    rate_radps: NonNegative
    controller: str = ""
    curvature_1pm: float | None = None


class NavEvent(Message, frozen=True, kw_only=True):
    kind: NavEventKind
    segment: NonNegativeInt = 0
    row: NonNegativeInt | None = None
    detail: str = ""


class PlanSegment(msgspec.Struct, frozen=True, kw_only=True):
    kind: str
    points: list[tuple[float, float]]
    row: NonNegativeInt | None = None


class NavPlan(Message, frozen=True, kw_only=True):
    """The mission plan in the local frame, for monitors to draw."""

    mission_id: str
    segments: list[PlanSegment]
    origin_lat_deg: Latitude | None = None
    origin_lon_deg: Longitude | None = None


# -- steer -----------------------------------------------------------------------------


class SteerCommand(Message, frozen=True, kw_only=True):
    """Actuator command, 50 Hz.

    Wheeled: ``target_angle_deg`` is the right-front-wheel set-point the ECU
    closes on (after Ackermann conversion), ``rate_radps`` its angular speed.
    Tracked: ``valve_direction``/``valve_flow_pct`` drive the clutch cylinders and
    ``target_angle_deg`` is the desired heading change. ISOBUS: ``curvature_1pm``
    (1/m, positive left) is the commanded curvature and ``target_angle_deg`` the
    bicycle angle it means (docs/isobus.md).
    """

    kind: VehicleKind
    mode: Mode
    target_angle_deg: SignedAngle = 0.0
    rate_radps: NonNegative | None = None
    target_heading_deg: Heading | None = None
    valve_direction: ValveDirection | None = None
    valve_flow_pct: Percent | None = None
    curvature_1pm: Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)] | None = None  # ISOBUS, + left
    seq: NonNegativeInt = 0
    # Actuator faults the steering service has latched ("stuck", "runaway"): the
    # supervisor trips on a non-empty list.
    faults: list[str] = []
    nonce: Nonce | None = None  # the bridge challenge it answers (protocol/grant.py)
    sig: Annotated[str, msgspec.Meta(max_length=64)] = ""


class SteerStatus(Message, frozen=True, kw_only=True):
    """What the ECU / steering controller reports (via the bridge), 50 Hz."""

    mode: Mode
    link_ok: bool = True
    wheel_angle_deg: SignedAngle | None = None
    torque_mv: float | None = None
    motor_current_a: float | None = None
    board_temp_c: float | None = None
    supply_v: NonNegative | None = None
    clutch_closed: bool | None = None
    faults: list[str] = []
    heading_deg: Heading | None = None
    air_pressure_mpa: NonNegative | None = None
    valve_direction: ValveDirection | None = None
    valve_flow_pct: Percent | None = None
    # ISOBUS (the steering controller's Guidance Machine Info, docs/isobus.md): the
    # estimated curvature (1/m, + left), whether it can execute commands, its limit
    # status and its exit/reason code by name ("operator_override", ...).
    curvature_1pm: float | None = None
    machine_ready: bool | None = None
    limit_status: str | None = None
    exit_reason: str | None = None
    counter: NonNegativeInt | None = None
    alarm: str = ""
    nonce: Nonce | None = None  # the bridge's grant challenge (protocol/grant.py)


# -- supervisor ------------------------------------------------------------------------


class SupervisorMode(Message, frozen=True, kw_only=True):
    """The mode and the auto grant (protocol/grant.py). ``grant_until``: UNIX
    seconds until which the supervisor means the grant (for people and monitors;
    a bridge times the grant on its own clock); None in manual. ``nonce``: the
    bridge challenge it answers (the latest steer/status nonce); ``sig``: the
    HMAC tag over vehicle, mode, seq and nonce."""

    mode: Mode
    reason: str = ""
    grant_until: Stamp | None = None
    seq: NonNegativeInt = 0
    nonce: Nonce | None = None
    sig: Annotated[str, msgspec.Meta(max_length=64)] = ""


class SupervisorAlarm(Message, frozen=True, kw_only=True):
    code: str
    severity: Severity
    message: str
    active: bool
    latched: bool = False


class SupervisorEvent(Message, frozen=True, kw_only=True):
    """One line of the supervisor's event log (also published)."""

    kind: str
    detail: dict[str, Any] = {}


class EngageRequest(msgspec.Struct, frozen=True, kw_only=True):
    """Payload of a query to supervisor/engage."""

    mode: Mode
    requester: str = ""


class EngageReply(msgspec.Struct, frozen=True, kw_only=True):
    accepted: bool
    reason: str
    mode: Mode


class NudgeAction(str, enum.Enum):
    SHIFT = "shift"  # move the active line sideways by offset_m (+ left of its direction of travel)
    RETURN = "return"  # back to the line as planned (no nudge)


class NudgeRequest(msgspec.Struct, frozen=True, kw_only=True):
    """Payload of a query to supervisor/nudge: shift the active line (GNSS drift between days)."""

    action: NudgeAction = NudgeAction.SHIFT
    offset_m: float = 0.0
    requester: str = ""


class NudgeReply(msgspec.Struct, frozen=True, kw_only=True):
    accepted: bool
    reason: str
    total_m: float = 0.0  # the sum of the accepted shifts since the last return


class LineShift(Message, frozen=True, kw_only=True):
    """supervisor/line_shift: a nudge the supervisor accepted, for the navigator (and monitors)."""

    action: NudgeAction
    offset_m: float = 0.0
    total_m: float = 0.0
    requester: str = ""


# -- sim / diagnostics -----------------------------------------------------------------


class SimTruth(Message, frozen=True, kw_only=True):
    east_m: float
    north_m: float
    heading_deg: Heading
    speed_mps: float = 0.0
    xte_m: float | None = None
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    wheel_angle_deg: float | None = None
    sim_time_s: NonNegative = 0.0


class DeviceInfo(msgspec.Struct, frozen=True, kw_only=True):
    device: str
    protocol: str
    path: str


class SimDevices(Message, frozen=True, kw_only=True):
    devices: list[DeviceInfo]


class SimControl(Message, frozen=True, kw_only=True):
    """Scenario and fault injection for the simulator (``sim/control``); every
    field left None is unchanged."""

    gnss_quality: GgaQuality | None = None
    gnss_silent: bool | None = None
    compass_silent: bool | None = None
    steering_silent: bool | None = None  # the ECU / steering controller stops answering
    driver_torque_nm: float | None = None  # wheeled: driver's torque on the steering wheel
    speed_mps: NonNegative | None = None
    # The NTRIP caster emulator: "up", "down" (refuses connections), "stall"
    # (accepts, sends nothing), "wrong_password" (refuses every login),
    # "no_mountpoint" (the mountpoint disappears from the sourcetable).
    caster: str | None = None
    # The receiver emulator's corrections: older than this falls to RTK float.
    corrections_max_age_s: NonNegative | None = None


class Diagnostics(Message, frozen=True, kw_only=True):
    """Once-a-second service diagnostics on ``diag/<service>``."""

    service: str
    uptime_s: NonNegative
    status: str = "ok"
    rates_hz: dict[str, float] = {}
    drops: dict[str, int] = {}
    decode_errors: dict[str, int] = {}
    counters: dict[str, int] = {}


# -- registry and codec ----------------------------------------------------------------

SIGNAL_TYPES: Final[dict[Signal, type[msgspec.Struct]]] = {
    Signal.GNSS_FIX: GnssFix,
    Signal.GNSS_HEADING: GnssHeading,
    Signal.GNSS_SKY: GnssSky,
    Signal.GNSS_RTCM: RtcmFrames,
    Signal.GNSS_CORRECTIONS: GnssCorrections,
    Signal.COMPASS_ATTITUDE: CompassAttitude,
    Signal.NAV_STATE: NavState,
    Signal.NAV_STEER_REQUEST: SteerRequest,
    Signal.NAV_EVENTS: NavEvent,
    Signal.NAV_PLAN: NavPlan,
    Signal.SUPERVISOR_LINE_SHIFT: LineShift,
    Signal.STEER_COMMAND: SteerCommand,
    Signal.STEER_STATUS: SteerStatus,
    Signal.SUPERVISOR_MODE: SupervisorMode,
    Signal.SUPERVISOR_ALARM: SupervisorAlarm,
    Signal.SUPERVISOR_ENGAGE: EngageRequest,
    Signal.SUPERVISOR_NUDGE: NudgeRequest,
    Signal.SUPERVISOR_EVENTS: SupervisorEvent,
    Signal.SIM_TRUTH: SimTruth,
    Signal.SIM_DEVICES: SimDevices,
    Signal.SIM_CONTROL: SimControl,
}

T = TypeVar("T", bound=msgspec.Struct)

# -- what decode accepts at most ------------------------------------------------------------

MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Payload cap of every message type but those in :data:`PAYLOAD_LIMITS`. The
largest ordinary message (a busy service's Diagnostics, a SupervisorEvent) is a
few KiB; a sensor or command message a few hundred bytes."""

PAYLOAD_LIMITS: Final[dict[type, int]] = {
    # nav/plan carries the whole mission for monitors: about 3.3 KB per wheeled
    # row (its two ends and an omega turn drawn every 5 deg), 0.35 KB per tracked
    # row; 4 MiB holds some 1200 wheeled rows (a field 3.6 km wide at 3 m).
    NavPlan: 4 * 1024 * 1024,
}

MAX_DEPTH: Final = 32
"""Nesting cap (objects and arrays, checked before JSON decoding). The deepest
message is NavPlan's ``{"segments": [{"points": [[e, n]]}]}``, 4 levels; msgspec
recurses once per level (unknown fields included, which it skips recursively),
so a payload nested about 1000 deep would raise RecursionError inside it."""

_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[type, msgspec.json.Decoder] = {}
_PATH_RE = re.compile(r"^(?P<reason>.*?)(?: - at `(?P<path>[^`]*)`)?$", re.DOTALL)
_NOT_STRUCTURE = bytes(b for b in range(256) if b not in b'"[]{}')


def payload_limit(msg_type: type) -> int:
    """The largest payload :func:`decode` accepts as ``msg_type``, in bytes."""
    return PAYLOAD_LIMITS.get(msg_type, MAX_PAYLOAD_BYTES)


def nesting_exceeds(data: bytes, limit: int = MAX_DEPTH) -> bool:
    """Whether the JSON text ``data`` nests objects/arrays deeper than ``limit``
    (brackets inside strings do not count). Brackets that do not pair up within
    ``limit`` levels count as too deep: such a payload is not valid JSON anyway.

    Without recursion and at C speed: a payload with at most ``limit`` opening
    brackets cannot be too deep (every message but a big nav/plan). Otherwise the
    escaped backslashes and quotes go (left to right, as JSON lexes them), then
    everything but quotes and brackets; the pieces between quote pairs are the
    strings' contents, dropped; each pass then removes one level of innermost pairs."""
    if data.count(b"[") + data.count(b"{") <= limit:
        return False
    if b"\\" in data:
        data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    skeleton = data.translate(None, _NOT_STRUCTURE)
    brackets = b"".join(skeleton.split(b'"')[::2])
    for _ in range(limit):
        if not brackets:
            return False
        # "." keeps a removed pair from making a new one in the same pass ("{[]}").
        shorter = brackets.replace(b"[]", b".").replace(b"{}", b".").translate(None, b".")
        if len(shorter) == len(brackets):
            break  # nothing pairs up: unbalanced
        brackets = shorter
    return b"[" in brackets or b"{" in brackets


def encode(msg: msgspec.Struct) -> bytes:
    """JSON bytes of a message (NaN/inf become null and are refused on decode)."""
    return _ENCODER.encode(msg)


def decode(payload: bytes | bytearray | memoryview, msg_type: type[T], key: str = "") -> T:
    """Decode and validate ``payload`` as ``msg_type``.

    Total: whatever the bytes, it returns a valid message or raises
    :class:`MessageDecodeError` naming ``key`` and the offending field, and
    nothing else. A payload over :func:`payload_limit` or nested deeper than
    :data:`MAX_DEPTH` is refused before the JSON decoder sees it; any other
    exception of decoding (RecursionError, MemoryError, ...) is translated too.
    """
    where = key or msg_type.__name__
    if isinstance(payload, (bytes, str)):
        data = payload
    elif isinstance(payload, (bytearray, memoryview)):
        data = bytes(payload)
    else:
        raise MessageDecodeError(where, "$", f"payload is {type(payload).__name__}, not bytes")
    limit = payload_limit(msg_type)
    if len(data) > limit:
        raise MessageDecodeError(where, "$", f"payload of {len(data)} bytes is over the {limit}-byte limit "
                                             f"of {msg_type.__name__}")
    try:
        too_deep = nesting_exceeds(data.encode("utf-8", "replace") if isinstance(data, str) else data)
    except Exception as err:  # noqa: BLE001 - decode is total
        raise MessageDecodeError(where, "$", f"cannot scan the payload: {type(err).__name__}: {err}") from err
    if too_deep:
        raise MessageDecodeError(where, "$", f"nested deeper than {MAX_DEPTH} levels (or unbalanced brackets)")
    try:
        decoder = _DECODERS.get(msg_type)
        if decoder is None:
            decoder = _DECODERS[msg_type] = msgspec.json.Decoder(msg_type)
        return decoder.decode(data)
    except msgspec.ValidationError as err:
        reason, field = _split_msgspec_error(str(err))
        raise MessageDecodeError(where, field, reason) from err
    except msgspec.DecodeError as err:
        raise MessageDecodeError(where, "$", f"not valid JSON: {err}") from err
    except RecursionError as err:  # the depth check above makes this unreachable; kept as the backstop
        raise MessageDecodeError(where, "$", "nested too deep to decode") from err
    except Exception as err:  # noqa: BLE001 - MemoryError, TypeError, ...: decode is total
        raise MessageDecodeError(where, "$", f"{type(err).__name__}: {err}") from err


def decode_signal(signal: Signal, payload: bytes | bytearray | memoryview, key: str = "") -> msgspec.Struct:
    """Decode a payload received on ``signal``'s key."""
    return decode(payload, SIGNAL_TYPES[signal], key or signal.path)


def _split_msgspec_error(text: str) -> tuple[str, str]:
    """'Expected `float`, got `str` - at `$.lat_deg`' -> ('Expected ...', 'lat_deg')."""
    match = _PATH_RE.match(text)
    assert match is not None  # the pattern matches any string
    path = match.group("path")
    if path is None:
        # "Object missing required field `lat_deg`" has no path suffix at top level.
        missing = re.search(r"missing required field `([^`]+)`", text)
        return text, missing.group(1) if missing else "$"
    field = path[2:] if path.startswith("$.") else path
    missing = re.search(r"missing required field `([^`]+)`", text)
    if missing:
        field = f"{field}.{missing.group(1)}" if field and field != "$" else missing.group(1)
    return match.group("reason"), field or "$"
