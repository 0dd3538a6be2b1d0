"""PNI TCM binary protocol: frames, payload codecs and a resynchronising framer.

The orchard sprayer's compass is a PNI TCM5 (docs/paper-orchard-navigation.md:
heading 0.3 deg RMS, pitch 0.2, roll 0.5, resolution 0.1 deg, 20 Hz). It speaks
PNI's binary protocol over RS232 (8N1). Every datagram is, big-endian::

    ByteCount (UInt16) | Frame ID (UInt8) | payload (0..4091 bytes) | CRC-16 (UInt16)

``ByteCount`` counts the whole datagram, itself and the CRC included, so the
smallest frame is 5 bytes. The CRC is CRC-16/XMODEM (poly 0x1021, init 0x0000,
no reflection, no final xor) over ``ByteCount .. last payload byte``.

Sources, checked byte for byte in tests/test_compass_tcm.py and listed in
docs/compass-tcm.md: PNI "TCM User Manual" DOC#1014688 r06 (July 2013) and
r09.2 (datagram structure, Table 7-2 command set, Table 7-3 component ids,
kSetAcqParams), PNI "TCM3 & TCM5 User Manual" Doc #1007537 r12, PNI "TRAX User
Manual" DOC#1016505 r06 (kHeadingStatus, kQuaternion, gyro ids, config table),
and public drivers (a FieldforceTCM python driver using crcmod
poly 0x11021 init 0; Robotics at Maryland's ``pni_binary.h`` and ``IMU.h``).

This module is pure: bytes in, frozen dataclasses out, and back. The
:class:`TcmFramer` is sans-IO: the compass service feeds it whatever the serial
port returned and gets whole, CRC-checked, decoded frames.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import astuple, dataclass
from enum import Enum, IntEnum
from types import MappingProxyType
from typing import ClassVar, Final, Mapping, Self, TypeAlias, Union

from rowpilot.protocol.errors import CompassFrameError

# --------------------------------------------------------------------------- #
# Datagram constants (TCM manual DOC#1014688 r06 section 7.1, Figure 7-1)
# --------------------------------------------------------------------------- #

BYTE_COUNT_BYTES: Final = 2
FRAME_ID_BYTES: Final = 1
CRC_BYTES: Final = 2
#: ByteCount + Frame ID + CRC, no payload (kGetModInfo is ``00 05 01 EF D4``).
MIN_FRAME_BYTES: Final = BYTE_COUNT_BYTES + FRAME_ID_BYTES + CRC_BYTES
#: The manual allows a packet frame (id + payload) of 1..4092 bytes.
PROTOCOL_MAX_FRAME_BYTES: Final = BYTE_COUNT_BYTES + 4092 + CRC_BYTES
#: The longest frame of the TCM command set: kGetFIRFiltersResp with 32
#: Float64 taps (2 filter-id bytes + count + 256) = 264 bytes. The framer waits
#: for at most this many bytes behind a header, which bounds both its buffer and
#: how long a garbage header can hold frames back. A DataResp carrying every
#: known component once is 94 bytes.
DEFAULT_MAX_FRAME_BYTES: Final = MIN_FRAME_BYTES + 2 + 1 + 32 * 8

# Feed input to the scanner in slices of this size so a huge read never makes
# the buffer (or the cost of trimming it) grow with the read.
_FEED_SLICE_BYTES: Final = 4096


def crc16_xmodem(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/XMODEM: poly 0x1021, init 0x0000, MSB first, no final xor.

    The manual calls it "CRC-16"; its example frames (``00 05 01 EF D4``,
    ``00 05 04 BF 71``, ``00 09 0A 00 00 00 14 5C F9``) are reproduced exactly by
    this variant. ``binascii.crc_hqx`` with init 0 is that algorithm (stdlib, C).
    """
    return binascii.crc_hqx(data, 0)


# --------------------------------------------------------------------------- #
# Identifiers
# --------------------------------------------------------------------------- #


class FrameId(IntEnum):
    """Frame ids used here (TCM manual DOC#1014688 Table 7-2; same numbers in TRAX)."""

    GET_MOD_INFO = 1
    GET_MOD_INFO_RESP = 2  # "kModInfoResp" in the TCM3/TCM5 manual
    SET_DATA_COMPONENTS = 3
    GET_DATA = 4
    GET_DATA_RESP = 5  # "kDataResp" in the TCM3/TCM5 manual
    SET_CONFIG = 6
    GET_CONFIG = 7
    GET_CONFIG_RESP = 8
    SAVE = 9
    SAVE_DONE = 16
    SET_CONFIG_DONE = 19
    START_CONTINUOUS_MODE = 21  # "kStartIntervalMode" in the TCM3/TCM5 manual
    STOP_CONTINUOUS_MODE = 22
    SET_ACQ_PARAMS = 24
    GET_ACQ_PARAMS = 25
    SET_ACQ_PARAMS_DONE = 26
    GET_ACQ_PARAMS_RESP = 27


class ValueFormat(Enum):
    """Wire formats of component and configuration values (manual section 7.2)."""

    FLOAT32 = "Float32"  # IEEE-754 single, big-endian
    FLOAT32X4 = "4x Float32"  # kQuaternion
    BOOLEAN = "Boolean"  # one byte that MUST be 0 or 1
    UINT8 = "UInt8"
    UINT32 = "UInt32"


_FORMAT_SIZES: Final[Mapping[ValueFormat, int]] = MappingProxyType(
    {
        ValueFormat.FLOAT32: 4,
        ValueFormat.FLOAT32X4: 16,
        ValueFormat.BOOLEAN: 1,
        ValueFormat.UINT8: 1,
        ValueFormat.UINT32: 4,
    }
)


def format_size_bytes(value_format: ValueFormat) -> int:
    """Bytes a value of ``value_format`` takes on the wire."""
    return _FORMAT_SIZES[value_format]


class ComponentId(IntEnum):
    """Data component ids for kSetDataComponents / kGetDataResp.

    5, 7, 8, 9, 21-25, 27-29: TCM manual Table 7-3 (the TCM3/TCM5 manual names
    21-23 kPCalibrated/kRCalibrated/kIZCalibrated and 27-29 kX/Y/ZAligned, same
    ids and formats). 74-77 and 79: TRAX manual Table 7-5; the TCM table does not
    list them, but their sizes are known, so a frame carrying them still parses.
    """

    HEADING = 5
    TEMPERATURE = 7
    DISTORTION = 8
    CAL_STATUS = 9
    ACCEL_X = 21
    ACCEL_Y = 22
    ACCEL_Z = 23
    PITCH = 24
    ROLL = 25
    MAG_X = 27
    MAG_Y = 28
    MAG_Z = 29
    GYRO_X = 74
    GYRO_Y = 75
    GYRO_Z = 76
    QUATERNION = 77
    HEADING_STATUS = 79


COMPONENT_FORMATS: Final[Mapping[ComponentId, ValueFormat]] = MappingProxyType(
    {
        ComponentId.HEADING: ValueFormat.FLOAT32,  # degrees, 0.0 .. 359.9
        ComponentId.TEMPERATURE: ValueFormat.FLOAT32,  # deg C, +-3 C accuracy
        ComponentId.DISTORTION: ValueFormat.BOOLEAN,  # a mag axis beyond +-125 uT
        ComponentId.CAL_STATUS: ValueFormat.BOOLEAN,  # True = user calibrated
        ComponentId.ACCEL_X: ValueFormat.FLOAT32,  # g
        ComponentId.ACCEL_Y: ValueFormat.FLOAT32,
        ComponentId.ACCEL_Z: ValueFormat.FLOAT32,
        ComponentId.PITCH: ValueFormat.FLOAT32,  # degrees, -90 .. +90
        ComponentId.ROLL: ValueFormat.FLOAT32,  # degrees, -180 .. +180
        ComponentId.MAG_X: ValueFormat.FLOAT32,  # uT
        ComponentId.MAG_Y: ValueFormat.FLOAT32,
        ComponentId.MAG_Z: ValueFormat.FLOAT32,
        ComponentId.GYRO_X: ValueFormat.FLOAT32,  # rad/s (TRAX)
        ComponentId.GYRO_Y: ValueFormat.FLOAT32,
        ComponentId.GYRO_Z: ValueFormat.FLOAT32,
        ComponentId.QUATERNION: ValueFormat.FLOAT32X4,  # Q0..Q3, Q3 scalar (TRAX)
        ComponentId.HEADING_STATUS: ValueFormat.UINT8,  # see HeadingStatus (TRAX)
    }
)


class HeadingStatus(IntEnum):
    """kHeadingStatus (component 79), the heading's uncertainty class (TRAX manual).

    ``UNKNOWN`` (0) is not in the manual; Robotics at Maryland's driver notes the
    device "may give other values (I have known it to give the value 0)", so 0
    is accepted rather than rejecting an otherwise good frame.
    """

    UNKNOWN = 0
    GOOD = 1  # uncertainty < 2 deg
    FAIR = 2  # about 2 .. 10 deg
    POOR = 3  # > 10 deg


class ConfigId(IntEnum):
    """Configuration ids for kSetConfig / kGetConfig / kGetConfigResp.

    1, 2, 6, 10, 12, 13: TRAX manual Table 7-3 (the TCM manual's kSetConfig
    example uses id 1, declination, Float32). 18, 19: TCM manual r09.2 Table 7-7,
    whose example frames are reproduced in the tests. 14, 15, 16: public driver
    headers (pni_binary.h); not re-checked against a TCM manual page.
    """

    DECLINATION = 1
    TRUE_NORTH = 2
    BIG_ENDIAN = 6
    MOUNTING_REF = 10
    USER_CAL_NUM_POINTS = 12
    USER_CAL_AUTO_SAMPLING = 13
    BAUD_RATE = 14
    MIL_OUT = 15
    HPR_DURING_CAL = 16
    MAG_COEFF_SET = 18
    ACCEL_COEFF_SET = 19


CONFIG_FORMATS: Final[Mapping[ConfigId, ValueFormat]] = MappingProxyType(
    {
        ConfigId.DECLINATION: ValueFormat.FLOAT32,  # -180 .. +180 deg
        ConfigId.TRUE_NORTH: ValueFormat.BOOLEAN,
        ConfigId.BIG_ENDIAN: ValueFormat.BOOLEAN,
        ConfigId.MOUNTING_REF: ValueFormat.UINT8,
        ConfigId.USER_CAL_NUM_POINTS: ValueFormat.UINT32,
        ConfigId.USER_CAL_AUTO_SAMPLING: ValueFormat.BOOLEAN,
        ConfigId.BAUD_RATE: ValueFormat.UINT8,
        ConfigId.MIL_OUT: ValueFormat.BOOLEAN,
        ConfigId.HPR_DURING_CAL: ValueFormat.BOOLEAN,
        ConfigId.MAG_COEFF_SET: ValueFormat.UINT32,
        ConfigId.ACCEL_COEFF_SET: ValueFormat.UINT32,
    }
)


class AcquisitionMode(IntEnum):
    """kSetAcqParams' AcquisitionMode byte, as the TCM manual DOC#1014688 defines it.

    r09.2: "default value is 0 (FALSE), indicating Polled Mode ... Continuous
    Mode (value 1 as TRUE)"; r06: "Continuous Mode is TRUE". CAUTION: the TRAX
    manual and the older TCM3/TCM5 manual (field "PollingMode") define the
    opposite (TRUE = polled). If a unit stays silent after kStartContinuousMode,
    read the flag back with kGetAcqParams and see docs/compass-tcm.md.
    """

    POLLED = 0
    CONTINUOUS = 1


# --------------------------------------------------------------------------- #
# Errors (both stay inside the protocol.errors hierarchy)
# --------------------------------------------------------------------------- #


class TcmUnknownFrameError(CompassFrameError):
    """A CRC-valid frame whose frame id this codec does not decode."""

    def __init__(self, frame_id: int) -> None:
        self.frame_id = frame_id
        super().__init__(f"unknown TCM frame id {frame_id}")


class TcmRangeError(CompassFrameError):
    """A value outside its documented range (heading 0..360, pitch +-90, roll +-180)."""


# --------------------------------------------------------------------------- #
# Value helpers
# --------------------------------------------------------------------------- #

# Documented output ranges (TCM manual section 7.3.3). Heading's top is 360
# inclusive because 359.99.. rounds to 360.0 in Float32.
HEADING_RANGE_DEG: Final = (0.0, 360.0)
PITCH_RANGE_DEG: Final = (-90.0, 90.0)
ROLL_RANGE_DEG: Final = (-180.0, 180.0)
DECLINATION_RANGE_DEG: Final = (-180.0, 180.0)

_ANGLE_RANGES_DEG: Final[Mapping[ComponentId, tuple[float, float]]] = MappingProxyType(
    {
        ComponentId.HEADING: HEADING_RANGE_DEG,
        ComponentId.PITCH: PITCH_RANGE_DEG,
        ComponentId.ROLL: ROLL_RANGE_DEG,
    }
)

_F32: Final = struct.Struct(">f")
_U16: Final = struct.Struct(">H")
_U32: Final = struct.Struct(">I")
_UINT32_MAX: Final = 0xFFFF_FFFF


def _as_float32(value: object, what: str) -> float:
    """``value`` rounded to the Float32 the wire carries; finite values only.

    Rounding on construction makes every dataclass equal to its own decoded
    encoding, and the range checks then apply to what the device would see.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CompassFrameError(f"{what}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise TcmRangeError(f"{what}: {value!r} is not finite")
    try:
        rounded: float = _F32.unpack(_F32.pack(value))[0]
    except (OverflowError, struct.error) as err:
        raise TcmRangeError(f"{what}: {value!r} does not fit a Float32") from err
    if not math.isfinite(rounded):
        raise TcmRangeError(f"{what}: {value!r} does not fit a Float32")
    return rounded


def _check_range(value: float, bounds: tuple[float, float], what: str) -> None:
    low, high = bounds
    if not low <= value <= high:
        raise TcmRangeError(f"{what}: {value!r} outside [{low}, {high}]")


def _as_bool(value: object, what: str) -> bool:
    if not isinstance(value, bool):
        raise CompassFrameError(f"{what}: expected a bool, got {value!r}")
    return value


def _as_uint(value: object, maximum: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CompassFrameError(f"{what}: expected an int, got {value!r}")
    if not 0 <= value <= maximum:
        raise CompassFrameError(f"{what}: {value!r} outside [0, {maximum}]")
    return int(value)


def _decode_bool(raw: int, what: str) -> bool:
    # Section 7.2: "Boolean is a 1-byte parameter that MUST have the value 0 or 1".
    if raw not in (0, 1):
        raise CompassFrameError(f"{what}: Boolean byte {raw:#04x} is neither 0 nor 1")
    return raw == 1


def _expect_length(payload: bytes, expected: int, frame: str) -> None:
    if len(payload) != expected:
        raise CompassFrameError(
            f"{frame}: payload is {len(payload)} bytes, expected {expected}"
        )


def _ascii4(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise CompassFrameError(f"{what}: expected a str, got {value!r}")
    try:
        encoded = value.encode("ascii")
    except UnicodeEncodeError as err:
        raise CompassFrameError(f"{what}: {value!r} is not ASCII") from err
    if len(encoded) != 4:
        raise CompassFrameError(f"{what}: {value!r} is not 4 characters")
    return value


# --------------------------------------------------------------------------- #
# Typed values: components, configuration, acquisition parameters
# --------------------------------------------------------------------------- #

Quaternion: TypeAlias = tuple[float, float, float, float]
ComponentScalar: TypeAlias = Union[float, bool, HeadingStatus, Quaternion]
ConfigScalar: TypeAlias = Union[float, bool, int]


def _normalise_component(component: ComponentId, value: object) -> ComponentScalar:
    """Check ``value`` against the component's format and range; Float32-round it."""
    what = component.name.lower()
    value_format = COMPONENT_FORMATS[component]
    if value_format is ValueFormat.FLOAT32:
        number = _as_float32(value, what)
        bounds = _ANGLE_RANGES_DEG.get(component)
        if bounds is not None:
            _check_range(number, bounds, what)
        return number
    if value_format is ValueFormat.BOOLEAN:
        return _as_bool(value, what)
    if value_format is ValueFormat.UINT8:  # only HEADING_STATUS has this format
        if isinstance(value, bool) or not isinstance(value, int):
            raise CompassFrameError(f"{what}: expected a HeadingStatus, got {value!r}")
        try:
            return HeadingStatus(value)
        except ValueError as err:
            raise CompassFrameError(f"{what}: {value!r} is not a heading status") from err
    # FLOAT32X4: the quaternion
    if not isinstance(value, tuple) or len(value) != 4:
        raise CompassFrameError(f"{what}: expected 4 floats, got {value!r}")
    q0, q1, q2, q3 = (_as_float32(q, f"{what}[{i}]") for i, q in enumerate(value))
    return (q0, q1, q2, q3)


def _encode_component(component: ComponentId, value: ComponentScalar) -> bytes:
    value_format = COMPONENT_FORMATS[component]
    if value_format is ValueFormat.FLOAT32:
        return _F32.pack(value)
    if value_format is ValueFormat.FLOAT32X4:
        assert isinstance(value, tuple)
        return b"".join(_F32.pack(q) for q in value)
    return bytes((int(value),))  # BOOLEAN or UINT8


def _decode_component(component: ComponentId, raw: bytes) -> ComponentScalar:
    what = component.name.lower()
    value_format = COMPONENT_FORMATS[component]
    if value_format is ValueFormat.FLOAT32:
        return _normalise_component(component, _F32.unpack(raw)[0])
    if value_format is ValueFormat.FLOAT32X4:
        return _normalise_component(component, struct.unpack(">4f", raw))
    if value_format is ValueFormat.BOOLEAN:
        return _decode_bool(raw[0], what)
    return _normalise_component(component, raw[0])


@dataclass(frozen=True)
class ComponentValue:
    """One (component id, value) pair of a kGetDataResp, checked and Float32-rounded.

    ``value`` is a float for Float32 components (degrees, deg C, g, uT, rad/s),
    a bool for Boolean ones, a :class:`HeadingStatus` for kHeadingStatus and a
    4-tuple of floats for kQuaternion.
    """

    component: ComponentId
    value: ComponentScalar

    def __post_init__(self) -> None:
        try:
            component = ComponentId(self.component)
        except ValueError as err:
            raise CompassFrameError(f"unknown component id {self.component!r}") from err
        object.__setattr__(self, "component", component)
        object.__setattr__(self, "value", _normalise_component(component, self.value))


def _normalise_config(config_id: ConfigId, value: object) -> ConfigScalar:
    what = config_id.name.lower()
    value_format = CONFIG_FORMATS[config_id]
    if value_format is ValueFormat.FLOAT32:
        number = _as_float32(value, what)
        if config_id is ConfigId.DECLINATION:
            _check_range(number, DECLINATION_RANGE_DEG, what)
        return number
    if value_format is ValueFormat.BOOLEAN:
        return _as_bool(value, what)
    if value_format is ValueFormat.UINT8:
        return _as_uint(value, 0xFF, what)
    return _as_uint(value, _UINT32_MAX, what)


def _encode_config_value(config_id: ConfigId, value: ConfigScalar) -> bytes:
    value_format = CONFIG_FORMATS[config_id]
    if value_format is ValueFormat.FLOAT32:
        return _F32.pack(value)
    if value_format is ValueFormat.UINT32:
        return _U32.pack(value)
    return bytes((int(value),))


def _decode_config(payload: bytes, frame: str) -> tuple[ConfigId, ConfigScalar]:
    """Parse ``config id | id-specific value`` (kSetConfig and kGetConfigResp)."""
    if not payload:
        raise CompassFrameError(f"{frame}: empty payload, expected a config id")
    config_id = _config_id(payload[0], frame)
    value_format = CONFIG_FORMATS[config_id]
    _expect_length(payload, 1 + format_size_bytes(value_format), frame)
    raw = payload[1:]
    if value_format is ValueFormat.FLOAT32:
        value: ConfigScalar = _F32.unpack(raw)[0]
    elif value_format is ValueFormat.UINT32:
        value = _U32.unpack(raw)[0]
    elif value_format is ValueFormat.BOOLEAN:
        value = _decode_bool(raw[0], config_id.name.lower())
    else:
        value = raw[0]
    return config_id, _normalise_config(config_id, value)


def _config_id(raw: object, frame: str) -> ConfigId:
    try:
        return ConfigId(raw)
    except ValueError as err:
        raise CompassFrameError(f"{frame}: unknown config id {raw!r}") from err


@dataclass(frozen=True)
class AcqParams:
    """kSetAcqParams / kGetAcqParamsResp payload (TCM manual section 7.3.24).

    Wire layout: AcquisitionMode UInt8, FlushFilter UInt8, AcquireDelay Float32,
    SampleDelay Float32 (10 bytes). ``sample_delay_s`` is the pause between the
    end of one data frame and the start of the next in continuous mode, so the
    real rate is a little below ``1 / sample_delay_s`` (the manual: "the inverse
    of the SampleDelay is somewhat greater than the actual sample rate").
    TRAX calls AcquireDelay "PNIReserved" and recommends 0.
    """

    mode: AcquisitionMode
    flush_filter: bool
    acquire_delay_s: float
    sample_delay_s: float

    WIRE: ClassVar[struct.Struct] = struct.Struct(">BBff")

    def __post_init__(self) -> None:
        try:
            mode = AcquisitionMode(self.mode)
        except ValueError as err:
            raise CompassFrameError(f"acquisition mode {self.mode!r} is not 0 or 1") from err
        object.__setattr__(self, "mode", mode)
        _as_bool(self.flush_filter, "flush_filter")
        for name in ("acquire_delay_s", "sample_delay_s"):
            delay = _as_float32(getattr(self, name), name)
            if delay < 0.0:
                raise TcmRangeError(f"{name}: {delay!r} is negative")
            object.__setattr__(self, name, delay)

    def encode(self) -> bytes:
        return self.WIRE.pack(
            int(self.mode), int(self.flush_filter), self.acquire_delay_s, self.sample_delay_s
        )

    @classmethod
    def decode(cls, payload: bytes, frame: str) -> AcqParams:
        _expect_length(payload, cls.WIRE.size, frame)
        mode, flush, acquire_delay_s, sample_delay_s = cls.WIRE.unpack(payload)
        return cls(
            mode=AcquisitionMode(_decode_bool(mode, "acquisition_mode")),
            flush_filter=_decode_bool(flush, "flush_filter"),
            acquire_delay_s=acquire_delay_s,
            sample_delay_s=sample_delay_s,
        )


@dataclass(frozen=True)
class CompassData:
    """The attitude the compass service publishes (docs/design.md compass/attitude).

    Headings are degrees clockwise from north (magnetic unless kTrueNorth is
    set). ``heading_status`` is None when the unit does not report kHeadingStatus
    (it is a TRAX component, absent from the TCM's Table 7-3); the optional
    fields are None when the component was not requested.
    """

    heading_deg: float
    pitch_deg: float
    roll_deg: float
    heading_status: HeadingStatus | None = None
    temperature_c: float | None = None
    distortion: bool | None = None
    calibrated: bool | None = None

    def __post_init__(self) -> None:
        for name, component in _COMPASS_DATA_FIELDS.items():
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _normalise_component(component, value))
        for name in ("heading_deg", "pitch_deg", "roll_deg"):
            if getattr(self, name) is None:
                raise CompassFrameError(f"{name} is required")


# CompassData field -> the component that carries it.
_COMPASS_DATA_FIELDS: Final[Mapping[str, ComponentId]] = MappingProxyType(
    {
        "heading_deg": ComponentId.HEADING,
        "pitch_deg": ComponentId.PITCH,
        "roll_deg": ComponentId.ROLL,
        "heading_status": ComponentId.HEADING_STATUS,
        "temperature_c": ComponentId.TEMPERATURE,
        "distortion": ComponentId.DISTORTION,
        "calibrated": ComponentId.CAL_STATUS,
    }
)

#: What the compass service asks for: the attitude plus the TCM's own health
#: flags, all in the TCM manual's Table 7-3 (kHeadingStatus is not, so it is
#: not requested by default). DataResp payload 1 + 4*5 + 2*2 = 25 bytes, a
#: 30-byte frame: 7.8 ms at the TCM's default 38400 baud.
DEFAULT_COMPONENTS: Final[tuple[ComponentId, ...]] = (
    ComponentId.HEADING,
    ComponentId.PITCH,
    ComponentId.ROLL,
    ComponentId.TEMPERATURE,
    ComponentId.DISTORTION,
    ComponentId.CAL_STATUS,
)


# --------------------------------------------------------------------------- #
# Frames: one frozen dataclass per frame type
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class _EmptyFrame:
    """Base of the frames without payload."""

    FRAME_ID: ClassVar[FrameId]

    def encode_payload(self) -> bytes:
        return b""

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _expect_length(payload, 0, cls.__name__)
        return cls()


@dataclass(frozen=True)
class GetModInfo(_EmptyFrame):
    """kGetModInfo (1): ask for the module type and firmware revision."""

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_MOD_INFO


@dataclass(frozen=True)
class ModInfoResp:
    """kGetModInfoResp (2): Type and Revision, 4 ASCII characters each.

    The manual's example ``00 0D 02 54 43 4D 35 31 32 30 38 C7 87`` reads
    "TCM5", "1208"; a TCM XB reports "TCM6".
    """

    module_type: str
    revision: str

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_MOD_INFO_RESP

    def __post_init__(self) -> None:
        _ascii4(self.module_type, "module_type")
        _ascii4(self.revision, "revision")

    def encode_payload(self) -> bytes:
        return self.module_type.encode("ascii") + self.revision.encode("ascii")

    @classmethod
    def decode_payload(cls, payload: bytes) -> ModInfoResp:
        _expect_length(payload, 8, cls.__name__)
        try:
            return cls(payload[:4].decode("ascii"), payload[4:].decode("ascii"))
        except UnicodeDecodeError as err:
            raise CompassFrameError(f"ModInfoResp: non-ASCII type/revision {payload!r}") from err


@dataclass(frozen=True)
class SetDataComponents:
    """kSetDataComponents (3): ``count | id 1 .. id count``; sets what kGetDataResp carries.

    kGetDataResp lists the components in this order. The TCM sends no reply.
    """

    components: tuple[ComponentId, ...]

    FRAME_ID: ClassVar[FrameId] = FrameId.SET_DATA_COMPONENTS

    def __post_init__(self) -> None:
        if not isinstance(self.components, (tuple, list)):
            raise CompassFrameError(f"components: expected a tuple, got {self.components!r}")
        components = tuple(_component_id(c, "SetDataComponents") for c in self.components)
        _check_component_list(components, "SetDataComponents")
        object.__setattr__(self, "components", components)

    def encode_payload(self) -> bytes:
        return bytes((len(self.components), *self.components))

    @classmethod
    def decode_payload(cls, payload: bytes) -> SetDataComponents:
        if not payload:
            raise CompassFrameError("SetDataComponents: empty payload")
        _expect_length(payload, 1 + payload[0], cls.__name__)
        return cls(tuple(_component_id(c, cls.__name__) for c in payload[1:]))


def _component_id(raw: object, frame: str) -> ComponentId:
    try:
        return ComponentId(raw)
    except ValueError as err:
        # An unknown id has an unknown size, so nothing after it can be located.
        raise CompassFrameError(f"{frame}: unknown component id {raw!r}") from err


def _check_component_list(components: tuple[ComponentId, ...], frame: str) -> None:
    if not 1 <= len(components) <= 0xFF:
        raise CompassFrameError(f"{frame}: {len(components)} components, expected 1..255")
    if len(set(components)) != len(components):
        raise CompassFrameError(f"{frame}: repeated component ids {components}")


@dataclass(frozen=True)
class GetData(_EmptyFrame):
    """kGetData (4): poll one data set (``00 05 04 BF 71``)."""

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_DATA


@dataclass(frozen=True)
class DataResp:
    """kGetDataResp (5): ``count | (id, value) * count``, in kSetDataComponents order.

    It answers kGetData and is also what continuous mode streams. Ids are
    unique; every id's size comes from :data:`COMPONENT_FORMATS`, and a frame
    with an id outside it is rejected (its size, hence the next id, is unknown).
    """

    components: tuple[ComponentValue, ...]

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_DATA_RESP

    def __post_init__(self) -> None:
        if not isinstance(self.components, (tuple, list)) or not all(
            isinstance(c, ComponentValue) for c in self.components
        ):
            raise CompassFrameError(f"DataResp: expected ComponentValues, got {self.components!r}")
        components = tuple(self.components)
        _check_component_list(tuple(c.component for c in components), "DataResp")
        object.__setattr__(self, "components", components)

    def value_of(self, component: ComponentId) -> ComponentScalar | None:
        """The value of ``component``, or None when the frame does not carry it."""
        for item in self.components:
            if item.component == component:
                return item.value
        return None

    def to_compass_data(self) -> CompassData:
        """The attitude; raises CompassFrameError if heading, pitch or roll is missing."""
        heading = self.value_of(ComponentId.HEADING)
        pitch = self.value_of(ComponentId.PITCH)
        roll = self.value_of(ComponentId.ROLL)
        if heading is None or pitch is None or roll is None:
            raise CompassFrameError("DataResp lacks heading, pitch or roll")
        return CompassData(
            heading_deg=heading,  # type: ignore[arg-type]  # checked by ComponentValue
            pitch_deg=pitch,  # type: ignore[arg-type]
            roll_deg=roll,  # type: ignore[arg-type]
            heading_status=self.value_of(ComponentId.HEADING_STATUS),  # type: ignore[arg-type]
            temperature_c=self.value_of(ComponentId.TEMPERATURE),  # type: ignore[arg-type]
            distortion=self.value_of(ComponentId.DISTORTION),  # type: ignore[arg-type]
            calibrated=self.value_of(ComponentId.CAL_STATUS),  # type: ignore[arg-type]
        )

    @classmethod
    def from_compass_data(
        cls, data: CompassData, components: tuple[ComponentId, ...] = DEFAULT_COMPONENTS
    ) -> DataResp:
        """A DataResp carrying ``components`` of ``data`` (what the emulator sends)."""
        if not isinstance(data, CompassData):
            raise CompassFrameError(f"expected CompassData, got {data!r}")
        by_component = {c: name for name, c in _COMPASS_DATA_FIELDS.items()}
        items = []
        for component in components:
            name = by_component.get(component)
            value = None if name is None else getattr(data, name)
            if value is None:
                raise CompassFrameError(f"CompassData has no value for {component.name}")
            items.append(ComponentValue(component, value))
        return cls(tuple(items))

    def encode_payload(self) -> bytes:
        parts = [bytes((len(self.components),))]
        for item in self.components:
            parts.append(bytes((item.component,)))
            parts.append(_encode_component(item.component, item.value))
        return b"".join(parts)

    @classmethod
    def decode_payload(cls, payload: bytes) -> DataResp:
        if not payload:
            raise CompassFrameError("DataResp: empty payload")
        count, offset, items = payload[0], 1, []
        for index in range(count):
            if offset >= len(payload):
                raise CompassFrameError(f"DataResp: ends before component {index + 1} of {count}")
            component = _component_id(payload[offset], cls.__name__)
            size = format_size_bytes(COMPONENT_FORMATS[component])
            raw = payload[offset + 1 : offset + 1 + size]
            if len(raw) != size:
                raise CompassFrameError(f"DataResp: {component.name} value is truncated")
            items.append(ComponentValue(component, _decode_component(component, raw)))
            offset += 1 + size
        if offset != len(payload):
            raise CompassFrameError(f"DataResp: {len(payload) - offset} bytes after {count} components")
        return cls(tuple(items))


@dataclass(frozen=True)
class SetConfig:
    """kSetConfig (6): ``config id | value``, one setting per frame; answered by kSetConfigDone.

    Setting kBigEndian to False is refused: it would switch every multi-byte
    value (not ByteCount or CRC) to little-endian and this codec reads big-endian.
    """

    config_id: ConfigId
    value: ConfigScalar

    FRAME_ID: ClassVar[FrameId] = FrameId.SET_CONFIG

    def __post_init__(self) -> None:
        config_id = _config_id(self.config_id, "SetConfig")
        object.__setattr__(self, "config_id", config_id)
        object.__setattr__(self, "value", _normalise_config(config_id, self.value))
        if config_id is ConfigId.BIG_ENDIAN and self.value is False:
            raise CompassFrameError("SetConfig: this codec only reads big-endian frames")

    def encode_payload(self) -> bytes:
        return bytes((self.config_id,)) + _encode_config_value(self.config_id, self.value)

    @classmethod
    def decode_payload(cls, payload: bytes) -> SetConfig:
        return cls(*_decode_config(payload, cls.__name__))


@dataclass(frozen=True)
class GetConfig:
    """kGetConfig (7): ask for one setting; answered by kGetConfigResp."""

    config_id: ConfigId

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_CONFIG

    def __post_init__(self) -> None:
        object.__setattr__(self, "config_id", _config_id(self.config_id, "GetConfig"))

    def encode_payload(self) -> bytes:
        return bytes((self.config_id,))

    @classmethod
    def decode_payload(cls, payload: bytes) -> GetConfig:
        _expect_length(payload, 1, cls.__name__)
        return cls(_config_id(payload[0], cls.__name__))


@dataclass(frozen=True)
class GetConfigResp:
    """kGetConfigResp (8): ``config id | value`` (kBigEndian False is reported as is)."""

    config_id: ConfigId
    value: ConfigScalar

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_CONFIG_RESP

    def __post_init__(self) -> None:
        config_id = _config_id(self.config_id, "GetConfigResp")
        object.__setattr__(self, "config_id", config_id)
        object.__setattr__(self, "value", _normalise_config(config_id, self.value))

    def encode_payload(self) -> bytes:
        return bytes((self.config_id,)) + _encode_config_value(self.config_id, self.value)

    @classmethod
    def decode_payload(cls, payload: bytes) -> GetConfigResp:
        return cls(*_decode_config(payload, cls.__name__))


@dataclass(frozen=True)
class Save(_EmptyFrame):
    """kSave (9): write configuration and calibration to non-volatile memory."""

    FRAME_ID: ClassVar[FrameId] = FrameId.SAVE


@dataclass(frozen=True)
class SaveDone:
    """kSaveDone (16): UInt16 error code, 0 = saved, 1 = save failed (TRAX manual, pni_binary.h)."""

    error_code: int

    FRAME_ID: ClassVar[FrameId] = FrameId.SAVE_DONE

    def __post_init__(self) -> None:
        _as_uint(self.error_code, 0xFFFF, "error_code")

    @property
    def ok(self) -> bool:
        return self.error_code == 0

    def encode_payload(self) -> bytes:
        return _U16.pack(self.error_code)

    @classmethod
    def decode_payload(cls, payload: bytes) -> SaveDone:
        _expect_length(payload, _U16.size, cls.__name__)
        return cls(_U16.unpack(payload)[0])


@dataclass(frozen=True)
class SetConfigDone(_EmptyFrame):
    """kSetConfigDone (19): acknowledges kSetConfig (``00 05 13 DD A7``)."""

    FRAME_ID: ClassVar[FrameId] = FrameId.SET_CONFIG_DONE


@dataclass(frozen=True)
class StartContinuousMode(_EmptyFrame):
    """kStartContinuousMode (21): stream kGetDataResp; no reply of its own."""

    FRAME_ID: ClassVar[FrameId] = FrameId.START_CONTINUOUS_MODE


@dataclass(frozen=True)
class StopContinuousMode(_EmptyFrame):
    """kStopContinuousMode (22): stop the stream; no reply."""

    FRAME_ID: ClassVar[FrameId] = FrameId.STOP_CONTINUOUS_MODE


@dataclass(frozen=True)
class SetAcqParams:
    """kSetAcqParams (24): acquisition mode and delays; answered by kSetAcqParamsDone."""

    params: AcqParams

    FRAME_ID: ClassVar[FrameId] = FrameId.SET_ACQ_PARAMS

    def __post_init__(self) -> None:
        if not isinstance(self.params, AcqParams):
            raise CompassFrameError(f"SetAcqParams: expected AcqParams, got {self.params!r}")

    def encode_payload(self) -> bytes:
        return self.params.encode()

    @classmethod
    def decode_payload(cls, payload: bytes) -> SetAcqParams:
        return cls(AcqParams.decode(payload, cls.__name__))


@dataclass(frozen=True)
class GetAcqParams(_EmptyFrame):
    """kGetAcqParams (25): ask for the acquisition parameters."""

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_ACQ_PARAMS


@dataclass(frozen=True)
class SetAcqParamsDone(_EmptyFrame):
    """kSetAcqParamsDone (26): acknowledges kSetAcqParams."""

    FRAME_ID: ClassVar[FrameId] = FrameId.SET_ACQ_PARAMS_DONE


@dataclass(frozen=True)
class GetAcqParamsResp:
    """kGetAcqParamsResp (27): same payload as kSetAcqParams."""

    params: AcqParams

    FRAME_ID: ClassVar[FrameId] = FrameId.GET_ACQ_PARAMS_RESP

    def __post_init__(self) -> None:
        if not isinstance(self.params, AcqParams):
            raise CompassFrameError(f"GetAcqParamsResp: expected AcqParams, got {self.params!r}")

    def encode_payload(self) -> bytes:
        return self.params.encode()

    @classmethod
    def decode_payload(cls, payload: bytes) -> GetAcqParamsResp:
        return cls(AcqParams.decode(payload, cls.__name__))


TcmFrame: TypeAlias = Union[
    GetModInfo,
    ModInfoResp,
    SetDataComponents,
    GetData,
    DataResp,
    SetConfig,
    GetConfig,
    GetConfigResp,
    Save,
    SaveDone,
    SetConfigDone,
    StartContinuousMode,
    StopContinuousMode,
    SetAcqParams,
    GetAcqParams,
    SetAcqParamsDone,
    GetAcqParamsResp,
]

#: Frame class for each frame id this codec decodes.
FRAME_TYPES: Final[Mapping[FrameId, type]] = MappingProxyType(
    {cls.FRAME_ID: cls for cls in TcmFrame.__args__}  # type: ignore[attr-defined]
)

REGISTERED_TYPES: Final = frozenset(FRAME_TYPES.values())

#: The frame the TCM answers each request with (requests absent here get no reply).
REPLIES: Final[Mapping[type, type]] = MappingProxyType(
    {
        GetModInfo: ModInfoResp,
        GetData: DataResp,
        SetConfig: SetConfigDone,
        GetConfig: GetConfigResp,
        Save: SaveDone,
        SetAcqParams: SetAcqParamsDone,
        GetAcqParams: GetAcqParamsResp,
    }
)


def expected_reply(request: TcmFrame) -> type | None:
    """The frame type the TCM answers ``request`` with, or None if it sends none."""
    return REPLIES.get(type(request))


def _data_resp_max_payload() -> int:
    return 1 + sum(1 + format_size_bytes(f) for f in COMPONENT_FORMATS.values())


_EMPTY_PAYLOAD: Final = (0, 0)
#: Payload sizes (min, max) each decodable frame can have; the framer uses them
#: to judge a frame that has only partly arrived.
PAYLOAD_BOUNDS: Final[Mapping[FrameId, tuple[int, int]]] = MappingProxyType(
    {
        FrameId.GET_MOD_INFO: _EMPTY_PAYLOAD,
        FrameId.GET_MOD_INFO_RESP: (8, 8),
        FrameId.SET_DATA_COMPONENTS: (2, 1 + len(ComponentId)),
        FrameId.GET_DATA: _EMPTY_PAYLOAD,
        FrameId.GET_DATA_RESP: (3, _data_resp_max_payload()),
        FrameId.SET_CONFIG: (2, 5),
        FrameId.GET_CONFIG: (1, 1),
        FrameId.GET_CONFIG_RESP: (2, 5),
        FrameId.SAVE: _EMPTY_PAYLOAD,
        FrameId.SAVE_DONE: (2, 2),
        FrameId.SET_CONFIG_DONE: _EMPTY_PAYLOAD,
        FrameId.START_CONTINUOUS_MODE: _EMPTY_PAYLOAD,
        FrameId.STOP_CONTINUOUS_MODE: _EMPTY_PAYLOAD,
        FrameId.SET_ACQ_PARAMS: (AcqParams.WIRE.size, AcqParams.WIRE.size),
        FrameId.GET_ACQ_PARAMS: _EMPTY_PAYLOAD,
        FrameId.SET_ACQ_PARAMS_DONE: _EMPTY_PAYLOAD,
        FrameId.GET_ACQ_PARAMS_RESP: (AcqParams.WIRE.size, AcqParams.WIRE.size),
    }
)


def _payload_prefix_consistent(frame_id: FrameId, payload_len: int, seen: bytes) -> bool:
    """Whether ``seen`` (the payload's first bytes) fits a ``payload_len``-byte payload of ``frame_id``."""
    low, high = PAYLOAD_BOUNDS[frame_id]
    if not low <= payload_len <= high:
        return False
    if not seen:
        return True
    if frame_id is FrameId.SET_DATA_COMPONENTS:
        ids = seen[1:]
        return (
            payload_len == 1 + seen[0]
            and all(i in _COMPONENT_ID_VALUES for i in ids)
            and len(set(ids)) == len(ids)
        )
    if frame_id in (FrameId.SET_CONFIG, FrameId.GET_CONFIG_RESP):
        return seen[0] in _CONFIG_ID_VALUES and payload_len == 1 + format_size_bytes(
            CONFIG_FORMATS[ConfigId(seen[0])]
        )
    if frame_id is FrameId.GET_DATA_RESP:
        return _data_resp_prefix_consistent(payload_len, seen)
    return True


def _data_resp_prefix_consistent(payload_len: int, seen: bytes) -> bool:
    """Walk the (id, value) pairs seen so far: known, unique ids whose sizes add up."""
    count, offset, ids = seen[0], 1, set()
    if not 1 <= count <= len(ComponentId):
        return False
    for index in range(count):
        if offset >= len(seen):
            # The rest has not arrived; it needs at least 2 bytes per component.
            return offset + 2 * (count - index) <= payload_len
        component_id = seen[offset]
        if component_id not in _COMPONENT_ID_VALUES or component_id in ids:
            return False
        ids.add(component_id)
        offset += 1 + format_size_bytes(COMPONENT_FORMATS[ComponentId(component_id)])
        if offset > payload_len:
            return False
    return offset == payload_len


_COMPONENT_ID_VALUES: Final = frozenset(int(c) for c in ComponentId)
_CONFIG_ID_VALUES: Final = frozenset(int(c) for c in ConfigId)
_FRAME_ID_VALUES: Final = frozenset(int(f) for f in FrameId)


# --------------------------------------------------------------------------- #
# Whole frames
# --------------------------------------------------------------------------- #


def encode_raw_frame(frame_id: int, payload: bytes) -> bytes:
    """``ByteCount | frame id | payload | CRC`` for any id and payload (tests, fault injection)."""
    _as_uint(frame_id, 0xFF, "frame_id")
    length = MIN_FRAME_BYTES + len(payload)
    if length > PROTOCOL_MAX_FRAME_BYTES:
        raise CompassFrameError(f"frame of {length} bytes exceeds {PROTOCOL_MAX_FRAME_BYTES}")
    body = _U16.pack(length) + bytes((frame_id,)) + bytes(payload)
    return body + _U16.pack(crc16_xmodem(body))


def encode_frame(frame: TcmFrame) -> bytes:
    """The wire bytes of ``frame``."""
    if type(frame) not in REGISTERED_TYPES:
        raise CompassFrameError(f"not a TCM frame: {frame!r}")
    return encode_raw_frame(frame.FRAME_ID, frame.encode_payload())


def _decode_body(frame_id: int, payload: bytes) -> TcmFrame:
    """Decode a CRC-checked frame's id and payload; CompassFrameError if malformed."""
    try:
        cls = FRAME_TYPES[FrameId(frame_id)]
    except ValueError as err:
        raise TcmUnknownFrameError(frame_id) from err
    try:
        return cls.decode_payload(payload)
    except struct.error as err:
        raise CompassFrameError(f"{cls.__name__}: {err}") from err


def decode_frame(data: bytes | bytearray | memoryview) -> TcmFrame:
    """Strictly decode exactly one frame.

    Raises CompassFrameError (or its subclasses TcmUnknownFrameError and
    TcmRangeError) when ``data`` is truncated or longer than its ByteCount, the
    CRC fails, the id is unknown or the payload is malformed or out of range.
    """
    data = bytes(data)
    if len(data) < MIN_FRAME_BYTES:
        raise CompassFrameError(f"truncated frame: {len(data)} bytes, at least {MIN_FRAME_BYTES} needed")
    byte_count = _U16.unpack_from(data)[0]
    if byte_count != len(data):
        raise CompassFrameError(f"ByteCount says {byte_count} bytes, got {len(data)}")
    received_crc = _U16.unpack_from(data, len(data) - CRC_BYTES)[0]
    computed_crc = crc16_xmodem(data[:-CRC_BYTES])
    if received_crc != computed_crc:
        raise CompassFrameError(f"CRC mismatch: frame has {received_crc:#06x}, computed {computed_crc:#06x}")
    return _decode_body(data[BYTE_COUNT_BYTES], data[BYTE_COUNT_BYTES + 1 : -CRC_BYTES])


# --------------------------------------------------------------------------- #
# The configuration the compass service sends
# --------------------------------------------------------------------------- #

#: 20 Hz continuous output as the spec asks (0.05 s sample delay, no filter
#: flush, acquire continuously). The delay excludes transmission and
#: acquisition time, so expect a little under 20 Hz (see docs/compass-tcm.md).
CONTINUOUS_20HZ: Final = AcqParams(
    mode=AcquisitionMode.CONTINUOUS, flush_filter=False, acquire_delay_s=0.0, sample_delay_s=0.05
)


def configuration_frames(
    components: tuple[ComponentId, ...] = DEFAULT_COMPONENTS,
    acq_params: AcqParams = CONTINUOUS_20HZ,
) -> tuple[TcmFrame, ...]:
    """The frames the compass service sends, in order, to start the stream.

    Stop any stream first so the replies are not buried in data; identify the
    unit; pin big-endian (this codec's assumption); choose the components; set
    continuous mode and the sample delay; start. Nothing is saved to flash:
    the service re-applies this at every start. Wait for :func:`expected_reply`
    of each before sending the next.
    """
    return (
        StopContinuousMode(),
        GetModInfo(),
        SetConfig(ConfigId.BIG_ENDIAN, True),
        SetDataComponents(components),
        SetAcqParams(acq_params),
        StartContinuousMode(),
    )


# --------------------------------------------------------------------------- #
# The framer
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class TcmFramerStats:
    """Counters of a :class:`TcmFramer`.

    ``frames``: frames decoded and returned. ``garbage_bytes``: bytes discarded
    while resynchronising. ``bad_length``: header positions rejected because
    the ByteCount is below 5 or above the framer's maximum. ``crc_errors``:
    complete candidate frames whose CRC failed (while resynchronising through
    garbage every plausible position counts). ``unknown_frame``: CRC-valid
    frames with an id not in :data:`FRAME_TYPES`. ``decode_errors``: CRC-valid
    frames of a known id with a malformed payload. ``out_of_range``: CRC-valid
    frames with a value outside its documented range.
    """

    frames: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    bad_length: int = 0
    unknown_frame: int = 0
    decode_errors: int = 0
    out_of_range: int = 0


@dataclass
class _Counters:
    """The framer's running counts (instance state; :class:`TcmFramerStats` is the snapshot)."""

    frames: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    bad_length: int = 0
    unknown_frame: int = 0
    decode_errors: int = 0
    out_of_range: int = 0


class TcmFramer:
    """Sans-IO framer: bytes in, decoded frames out, in order, each exactly once.

    TCM frames have no sync byte, so the CRC is the only thing that tells a
    frame from noise. At each position the framer reads the ByteCount; if it is
    absurd (below 5 or above ``max_frame_bytes``) or the CRC over that many
    bytes fails, the position is garbage: drop one byte and try the next.

    A plausible header whose frame has not fully arrived is waited for (a
    frame split across reads). A garbage header, though, may claim up to
    ``max_frame_bytes`` and would hold the real frames behind it back until
    that many bytes arrived. So the framer checks what has arrived of the
    waiting frame against :data:`PAYLOAD_BOUNDS` and the payload layout (known
    frame id, ByteCount consistent with it, for kGetDataResp known and unique
    component ids whose sizes add up to the ByteCount). If that rules it out
    and a complete CRC-valid frame starts later in the buffer, the bytes before
    that frame are garbage. A consistent prefix is waited for without looking
    ahead, so a CRC-valid-looking window inside a real frame is never taken
    for a frame; a garbage header that mimics a consistent prefix can delay
    frames by at most one kGetDataResp (94 bytes), and loses none.

    False positives: on random bytes a position passes the length test with
    probability (max_frame_bytes - 4) / 65536 (0.4 % at the default 264) and the
    CRC with 2**-16, so about 6e-8 garbage positions in a stream decode as a
    frame boundary; a false frame must then also carry a known id and a well
    formed, in-range payload to be returned. A real frame corrupted in transit
    is rejected unless the damage happens to keep the CRC (CRC-16/XMODEM catches
    every burst up to 16 bits and every 1- to 3-bit error in frames this short).

    ``feed`` never raises; between calls the buffer holds less than
    ``max_frame_bytes`` bytes.
    """

    def __init__(self, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> None:
        if not MIN_FRAME_BYTES <= max_frame_bytes <= PROTOCOL_MAX_FRAME_BYTES:
            raise ValueError(
                f"max_frame_bytes must be in [{MIN_FRAME_BYTES}, {PROTOCOL_MAX_FRAME_BYTES}]"
            )
        self._max_frame_bytes = max_frame_bytes
        self._buffer = bytearray()
        self._counters = _Counters()

    @property
    def stats(self) -> TcmFramerStats:
        """A snapshot of the counters."""
        return TcmFramerStats(*astuple(self._counters))

    @property
    def buffered_bytes(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buffer)

    def reset(self) -> None:
        """Forget buffered bytes (e.g. after the port was reopened); keep the stats."""
        self._buffer.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[TcmFrame]:
        """Add ``data`` (any split of the stream) and return the frames it completes."""
        view = memoryview(bytes(data))
        frames: list[TcmFrame] = []
        for start in range(0, len(view), _FEED_SLICE_BYTES):
            self._buffer += view[start : start + _FEED_SLICE_BYTES]
            frames.extend(self._drain())
        return frames

    # -- scanning ---------------------------------------------------------- #

    def _plausible_length(self, pos: int) -> int | None:
        """The ByteCount at ``pos`` if it is within [5, max_frame_bytes], else None."""
        length = (self._buffer[pos] << 8) | self._buffer[pos + 1]
        if MIN_FRAME_BYTES <= length <= self._max_frame_bytes:
            return length
        return None

    def _prefix_consistent(self, pos: int, length: int) -> bool:
        """Whether the incomplete candidate at ``pos`` may still be a frame this codec decodes.

        A real frame split across reads passes (its id is known and its
        ByteCount and payload prefix agree), so it is waited for without
        looking ahead, and nothing inside it can be mistaken for a frame.
        """
        buffer = self._buffer
        if pos + BYTE_COUNT_BYTES >= len(buffer):
            return True  # the frame id has not arrived: nothing to judge yet
        frame_id = buffer[pos + BYTE_COUNT_BYTES]
        if frame_id not in _FRAME_ID_VALUES:
            return False
        payload_start = pos + BYTE_COUNT_BYTES + FRAME_ID_BYTES
        seen = bytes(buffer[payload_start : min(len(buffer), pos + length - CRC_BYTES)])
        return _payload_prefix_consistent(FrameId(frame_id), length - MIN_FRAME_BYTES, seen)

    def _crc_ok(self, pos: int, length: int) -> bool:
        end = pos + length
        received = (self._buffer[end - 2] << 8) | self._buffer[end - 1]
        # A copy, not a memoryview: a live export would make resizing the buffer fail.
        return crc16_xmodem(self._buffer[pos : end - CRC_BYTES]) == received

    def _complete_frame_at(self, pos: int) -> int | None:
        """The length of a complete, CRC-valid frame starting at ``pos``, else None."""
        length = self._plausible_length(pos)
        if length is None or pos + length > len(self._buffer):
            return None
        return length if self._crc_ok(pos, length) else None

    def _next_complete_frame(self, start: int) -> int | None:
        """The first position >= ``start`` where a complete CRC-valid frame begins."""
        last = len(self._buffer) - MIN_FRAME_BYTES
        for pos in range(start, last + 1):
            if self._complete_frame_at(pos) is not None:
                return pos
        return None

    def _drain(self) -> list[TcmFrame]:
        frames: list[TcmFrame] = []
        buffer, pos = self._buffer, 0
        garbage = bad_length = crc_errors = 0
        while len(buffer) - pos >= BYTE_COUNT_BYTES:
            length = self._plausible_length(pos)
            if length is None:
                bad_length += 1
                garbage += 1
                pos += 1
                continue
            if pos + length > len(buffer):
                # Incomplete: a frame split across reads, or a garbage header.
                # Wait for the rest, unless what has arrived already rules out
                # a frame we decode and a complete valid frame starts later.
                if self._prefix_consistent(pos, length):
                    break
                later = self._next_complete_frame(pos + 1)
                if later is None:
                    break
                garbage += later - pos
                pos = later
                continue
            if not self._crc_ok(pos, length):
                crc_errors += 1
                garbage += 1
                pos += 1
                continue
            frame = bytes(buffer[pos : pos + length])
            pos += length
            decoded = self._decode(frame)
            if decoded is not None:
                frames.append(decoded)
        del buffer[:pos]
        self._counters.garbage_bytes += garbage
        self._counters.bad_length += bad_length
        self._counters.crc_errors += crc_errors
        return frames

    def _decode(self, frame: bytes) -> TcmFrame | None:
        """Decode a CRC-valid frame, counting (not raising) what is wrong with it.

        A CRC-valid frame is consumed whole even when it cannot be decoded: the
        CRC says it was a real frame, so its bytes are not rescanned.
        """
        try:
            decoded = _decode_body(frame[BYTE_COUNT_BYTES], frame[BYTE_COUNT_BYTES + 1 : -CRC_BYTES])
        except TcmUnknownFrameError:
            self._counters.unknown_frame += 1
            return None
        except TcmRangeError:
            self._counters.out_of_range += 1
            return None
        except CompassFrameError:
            self._counters.decode_errors += 1
            return None
        self._counters.frames += 1
        return decoded


__all__ = [
    "AcqParams",
    "AcquisitionMode",
    "COMPONENT_FORMATS",
    "CONFIG_FORMATS",
    "CONTINUOUS_20HZ",
    "CompassData",
    "ComponentId",
    "ComponentValue",
    "ConfigId",
    "DEFAULT_COMPONENTS",
    "DEFAULT_MAX_FRAME_BYTES",
    "DataResp",
    "FRAME_TYPES",
    "FrameId",
    "GetAcqParams",
    "GetAcqParamsResp",
    "GetConfig",
    "GetConfigResp",
    "GetData",
    "GetModInfo",
    "HeadingStatus",
    "MIN_FRAME_BYTES",
    "ModInfoResp",
    "PAYLOAD_BOUNDS",
    "PROTOCOL_MAX_FRAME_BYTES",
    "REPLIES",
    "Save",
    "SaveDone",
    "SetAcqParams",
    "SetAcqParamsDone",
    "SetConfig",
    "SetConfigDone",
    "SetDataComponents",
    "StartContinuousMode",
    "StopContinuousMode",
    "TcmFrame",
    "TcmFramer",
    "TcmFramerStats",
    "TcmRangeError",
    "TcmUnknownFrameError",
    "ValueFormat",
    "configuration_frames",
    "crc16_xmodem",
    "decode_frame",
    "encode_frame",
    "encode_raw_frame",
    "expected_reply",
    "format_size_bytes",
]
