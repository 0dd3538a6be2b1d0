"""Tests for protocol.compass_tcm, the PNI TCM binary protocol codec and framer.

Known vectors are the frames printed in PNI's manuals (TCM User Manual
DOC#1014688 r06 / r09.2, TCM3 & TCM5 User Manual Doc #1007537 r12); see
docs/compass-tcm.md. Property tests check round trips of every frame type and
that the framer returns every valid frame exactly once, in order, whatever the
read boundaries and the garbage between frames.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rowpilot.protocol.compass_tcm import (
    CONFIG_FORMATS,
    CONTINUOUS_20HZ,
    DEFAULT_COMPONENTS,
    DEFAULT_MAX_FRAME_BYTES,
    FRAME_TYPES,
    MIN_FRAME_BYTES,
    PAYLOAD_BOUNDS,
    AcqParams,
    AcquisitionMode,
    CompassData,
    ComponentId,
    ComponentValue,
    ConfigId,
    DataResp,
    FrameId,
    GetAcqParams,
    GetAcqParamsResp,
    GetConfig,
    GetConfigResp,
    GetData,
    GetModInfo,
    HeadingStatus,
    ModInfoResp,
    Save,
    SaveDone,
    SetAcqParams,
    SetAcqParamsDone,
    SetConfig,
    SetConfigDone,
    SetDataComponents,
    StartContinuousMode,
    StopContinuousMode,
    TcmFramer,
    TcmRangeError,
    TcmUnknownFrameError,
    ValueFormat,
    configuration_frames,
    crc16_xmodem,
    decode_frame,
    encode_frame,
    encode_raw_frame,
    expected_reply,
)
from rowpilot.protocol.errors import CompassFrameError, ProtocolError

# --------------------------------------------------------------------------- #
# Known vectors from PNI's manuals
# --------------------------------------------------------------------------- #

# (frame as printed in the manual, what it is)
MANUAL_FRAMES = [
    ("00 05 01 EF D4", "kGetModInfo (TCM r06 7.1; TCM3/TCM5 r12)"),
    ("00 05 04 BF 71", "kGetData (TCM3/TCM5 r12)"),
    ("00 09 0A 00 00 00 14 5C F9", "kStartCal, 2D calibration (TCM r06 7.1)"),
    ("00 0D 02 54 43 4D 35 31 32 30 38 C7 87", "kGetModInfoResp 'TCM5' '1208' (TCM r06 7.3.2)"),
    ("00 0A 06 12 00 00 00 00 3E 76", "kSetConfig kMagCoeffSet 0 (TCM r09.2 Table 7-7)"),
    ("00 0A 06 12 00 00 00 01 2E 57", "kSetConfig kMagCoeffSet 1 (TCM r09.2 Table 7-7)"),
    ("00 0A 06 12 00 00 00 04 7E F2", "kSetConfig kMagCoeffSet 4 (TCM r09.2 Table 7-7)"),
    ("00 0A 06 13 00 00 00 00 94 27", "kSetConfig kAccelCoeffSet 0 (TCM r09.2 Table 7-7)"),
    ("00 0A 06 13 00 00 00 01 84 06", "kSetConfig kAccelCoeffSet 1 (TCM r09.2 Table 7-7)"),
    ("00 06 07 12 19 44", "kGetConfig kMagCoeffSet (TCM r09.2 Table 7-7)"),
    ("00 05 13 DD A7", "kSetConfigDone (TCM r09.2 Table 7-7)"),
]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def _crc16_bitwise(data: bytes) -> int:
    """Independent bit-at-a-time CRC-16/XMODEM (poly 0x1021, init 0, MSB first)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


@pytest.mark.parametrize(("frame_hex", "what"), MANUAL_FRAMES)
def test_crc_reproduces_every_frame_printed_in_the_manuals(frame_hex: str, what: str) -> None:
    frame = _hex(frame_hex)
    assert crc16_xmodem(frame[:-2]) == int.from_bytes(frame[-2:], "big"), what
    assert _crc16_bitwise(frame[:-2]) == int.from_bytes(frame[-2:], "big"), what


def test_crc_is_xmodem_by_its_catalogue_check_value() -> None:
    # CRC-16/XMODEM's catalogue check value over b"123456789" is 0x31C3.
    assert crc16_xmodem(b"123456789") == 0x31C3


@given(st.binary(max_size=300))
@settings(max_examples=100, deadline=None)
def test_crc_matches_the_bitwise_reference(data: bytes) -> None:
    assert crc16_xmodem(data) == _crc16_bitwise(data)


def test_encoders_reproduce_the_manuals_frames() -> None:
    assert encode_frame(GetModInfo()) == _hex("00 05 01 EF D4")
    assert encode_frame(GetData()) == _hex("00 05 04 BF 71")
    assert encode_frame(SetConfigDone()) == _hex("00 05 13 DD A7")
    assert encode_frame(ModInfoResp("TCM5", "1208")) == _hex("00 0D 02 54 43 4D 35 31 32 30 38 C7 87")
    assert encode_frame(GetConfig(ConfigId.MAG_COEFF_SET)) == _hex("00 06 07 12 19 44")
    assert encode_frame(SetConfig(ConfigId.MAG_COEFF_SET, 4)) == _hex("00 0A 06 12 00 00 00 04 7E F2")
    assert encode_frame(SetConfig(ConfigId.ACCEL_COEFF_SET, 1)) == _hex("00 0A 06 13 00 00 00 01 84 06")


def test_decoder_reads_the_manuals_mod_info_response() -> None:
    frame = decode_frame(_hex("00 0D 02 54 43 4D 35 31 32 30 38 C7 87"))
    assert frame == ModInfoResp(module_type="TCM5", revision="1208")


def test_data_resp_matches_the_manuals_heading_and_pitch_example() -> None:
    # TCM r06 7.3.5: count 2, id 5, 359.9 (Float32), id 24, 10.5 (Float32).
    frame = DataResp((ComponentValue(ComponentId.HEADING, 359.9), ComponentValue(ComponentId.PITCH, 10.5)))
    payload = bytes((2, 5)) + struct.pack(">f", 359.9) + bytes((24,)) + struct.pack(">f", 10.5)
    assert encode_frame(frame) == encode_raw_frame(5, payload)
    assert encode_frame(frame)[:3] == _hex("00 10 05")
    assert decode_frame(encode_frame(frame)) == frame


def test_set_data_components_matches_the_manuals_example() -> None:
    # TCM3/TCM5 r12: "To query the heading and pitch, the payload should contain 2 5 24".
    assert encode_frame(SetDataComponents((ComponentId.HEADING, ComponentId.PITCH)))[2:-2] == bytes((3, 2, 5, 24))


def test_start_cal_frame_from_the_manual_is_an_unknown_frame_not_an_error_in_the_framer() -> None:
    framer = TcmFramer()
    assert framer.feed(_hex("00 09 0A 00 00 00 14 5C F9") + encode_frame(GetData())) == [GetData()]
    assert framer.stats.unknown_frame == 1
    with pytest.raises(TcmUnknownFrameError):
        decode_frame(_hex("00 09 0A 00 00 00 14 5C F9"))


# --------------------------------------------------------------------------- #
# Strategies: every frame type
# --------------------------------------------------------------------------- #


def _f32(min_value: float | None = None, max_value: float | None = None) -> st.SearchStrategy[float]:
    return st.floats(min_value=min_value, max_value=max_value, width=32, allow_nan=False, allow_infinity=False)


def _component_value(component: ComponentId) -> st.SearchStrategy[ComponentValue]:
    if component is ComponentId.HEADING:
        values: st.SearchStrategy[object] = _f32(0.0, 360.0)
    elif component is ComponentId.PITCH:
        values = _f32(-90.0, 90.0)
    elif component is ComponentId.ROLL:
        values = _f32(-180.0, 180.0)
    elif component in (ComponentId.DISTORTION, ComponentId.CAL_STATUS):
        values = st.booleans()
    elif component is ComponentId.HEADING_STATUS:
        values = st.sampled_from(HeadingStatus)
    elif component is ComponentId.QUATERNION:
        values = st.tuples(_f32(), _f32(), _f32(), _f32())
    else:
        values = _f32()
    return values.map(lambda v: ComponentValue(component, v))


data_resps = st.lists(st.sampled_from(ComponentId), min_size=1, max_size=len(ComponentId), unique=True).flatmap(
    lambda ids: st.tuples(*(_component_value(c) for c in ids)).map(lambda items: DataResp(tuple(items)))
)


def _config_value(config_id: ConfigId) -> st.SearchStrategy[object]:
    value_format = CONFIG_FORMATS[config_id]
    if config_id is ConfigId.DECLINATION:
        return _f32(-180.0, 180.0)
    if config_id is ConfigId.BIG_ENDIAN:
        return st.just(True)  # SetConfig refuses False, see the dedicated test
    if value_format is ValueFormat.BOOLEAN:
        return st.booleans()
    if value_format is ValueFormat.UINT8:
        return st.integers(0, 0xFF)
    return st.integers(0, 0xFFFF_FFFF)


config_pairs = st.sampled_from(ConfigId).flatmap(lambda c: st.tuples(st.just(c), _config_value(c)))
acq_params = st.builds(
    AcqParams,
    mode=st.sampled_from(AcquisitionMode),
    flush_filter=st.booleans(),
    acquire_delay_s=_f32(0.0, 1e6),
    sample_delay_s=_f32(0.0, 1e6),
)
ascii4 = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=4, max_size=4)

FRAME_STRATEGIES: dict[type, st.SearchStrategy[object]] = {
    GetModInfo: st.just(GetModInfo()),
    ModInfoResp: st.builds(ModInfoResp, ascii4, ascii4),
    SetDataComponents: st.lists(st.sampled_from(ComponentId), min_size=1, max_size=len(ComponentId), unique=True).map(
        lambda ids: SetDataComponents(tuple(ids))
    ),
    GetData: st.just(GetData()),
    DataResp: data_resps,
    SetConfig: config_pairs.map(lambda p: SetConfig(*p)),
    GetConfig: st.sampled_from(ConfigId).map(GetConfig),
    GetConfigResp: config_pairs.map(lambda p: GetConfigResp(*p)),
    Save: st.just(Save()),
    SaveDone: st.integers(0, 0xFFFF).map(SaveDone),
    SetConfigDone: st.just(SetConfigDone()),
    StartContinuousMode: st.just(StartContinuousMode()),
    StopContinuousMode: st.just(StopContinuousMode()),
    SetAcqParams: acq_params.map(SetAcqParams),
    GetAcqParams: st.just(GetAcqParams()),
    SetAcqParamsDone: st.just(SetAcqParamsDone()),
    GetAcqParamsResp: acq_params.map(GetAcqParamsResp),
}
any_frame = st.one_of(*FRAME_STRATEGIES.values())
# Realistic traffic for the stream tests: mostly data, some replies.
stream_frame = st.one_of(data_resps, data_resps, any_frame)


def test_strategies_cover_every_frame_type_the_codec_decodes() -> None:
    assert set(FRAME_STRATEGIES) == set(FRAME_TYPES.values())
    assert set(PAYLOAD_BOUNDS) == set(FRAME_TYPES)


# --------------------------------------------------------------------------- #
# Round trips
# --------------------------------------------------------------------------- #


@given(any_frame)
@settings(max_examples=400, deadline=None)
def test_every_frame_type_round_trips(frame: object) -> None:
    wire = encode_frame(frame)  # type: ignore[arg-type]
    assert int.from_bytes(wire[:2], "big") == len(wire)
    assert wire[2] == type(frame).FRAME_ID  # type: ignore[attr-defined]
    assert decode_frame(wire) == frame
    low, high = PAYLOAD_BOUNDS[FrameId(wire[2])]
    assert low <= len(wire) - MIN_FRAME_BYTES <= high


@given(any_frame)
@settings(max_examples=200, deadline=None)
def test_every_prefix_of_a_real_frame_is_waited_for(frame: object) -> None:
    """A frame split anywhere is held whole; the framer never gives up on it."""
    wire = encode_frame(frame)  # type: ignore[arg-type]
    for cut in range(1, len(wire)):
        framer = TcmFramer()
        assert framer.feed(wire[:cut]) == []
        assert framer.buffered_bytes == cut
        assert framer.feed(wire[cut:]) == [frame]


@given(_f32(0.0, 360.0), _f32(-90.0, 90.0), _f32(-180.0, 180.0))
@settings(max_examples=100, deadline=None)
def test_compass_data_survives_a_data_resp(heading_deg: float, pitch_deg: float, roll_deg: float) -> None:
    data = CompassData(
        heading_deg, pitch_deg, roll_deg, HeadingStatus.GOOD, temperature_c=21.5, distortion=False, calibrated=True
    )
    components = (*DEFAULT_COMPONENTS, ComponentId.HEADING_STATUS)
    frame = decode_frame(encode_frame(DataResp.from_compass_data(data, components)))
    assert isinstance(frame, DataResp)
    assert frame.to_compass_data() == data


def test_to_compass_data_leaves_unrequested_fields_none() -> None:
    data = CompassData(10.0, 1.0, -2.0)
    resp = DataResp.from_compass_data(data, (ComponentId.ROLL, ComponentId.HEADING, ComponentId.PITCH))
    assert resp.to_compass_data() == CompassData(10.0, 1.0, -2.0, None, None, None, None)


def test_to_compass_data_requires_heading_pitch_and_roll() -> None:
    resp = DataResp((ComponentValue(ComponentId.HEADING, 10.0), ComponentValue(ComponentId.PITCH, 1.0)))
    with pytest.raises(CompassFrameError):
        resp.to_compass_data()


def test_from_compass_data_refuses_a_component_the_data_lacks() -> None:
    with pytest.raises(CompassFrameError):
        DataResp.from_compass_data(CompassData(1.0, 2.0, 3.0), (ComponentId.HEADING, ComponentId.TEMPERATURE))


# --------------------------------------------------------------------------- #
# Strict decoding: bad input by name
# --------------------------------------------------------------------------- #

GOOD = encode_frame(
    DataResp.from_compass_data(CompassData(123.4, 5.6, -7.8, temperature_c=20.0, distortion=False, calibrated=True))
)


def test_bad_crc_is_rejected_by_decode_frame() -> None:
    corrupted = GOOD[:-1] + bytes((GOOD[-1] ^ 0x01,))
    with pytest.raises(CompassFrameError, match="CRC"):
        decode_frame(corrupted)


def test_flipped_payload_bit_is_rejected_by_decode_frame() -> None:
    corrupted = bytearray(GOOD)
    corrupted[7] ^= 0x10
    with pytest.raises(CompassFrameError, match="CRC"):
        decode_frame(bytes(corrupted))


@pytest.mark.parametrize("length", [0, 1, 2, 4, len(GOOD) - 1])
def test_truncated_frame_is_rejected_by_decode_frame(length: int) -> None:
    with pytest.raises(CompassFrameError):
        decode_frame(GOOD[:length])


def test_trailing_bytes_are_rejected_by_decode_frame() -> None:
    with pytest.raises(CompassFrameError, match="ByteCount"):
        decode_frame(GOOD + b"\x00")


def test_errors_stay_in_the_protocol_hierarchy() -> None:
    assert issubclass(TcmRangeError, CompassFrameError)
    assert issubclass(TcmUnknownFrameError, CompassFrameError)
    assert issubclass(CompassFrameError, ProtocolError)


def _data_payload(*pairs: tuple[int, bytes]) -> bytes:
    return bytes((len(pairs),)) + b"".join(bytes((cid,)) + raw for cid, raw in pairs)


F = struct.Struct(">f").pack

MALFORMED = {
    "unknown component id (size unknown)": encode_raw_frame(5, _data_payload((5, F(1.0)), (0x30, F(1.0)))),
    "boolean byte that is not 0 or 1": encode_raw_frame(5, _data_payload((8, b"\x02"))),
    "heading status not in the table": encode_raw_frame(5, _data_payload((79, b"\x07"))),
    "count larger than the pairs present": bytes(encode_raw_frame(5, b"\x02" + bytes((5,)) + F(1.0))),
    "bytes after the last pair": encode_raw_frame(5, _data_payload((5, F(1.0))) + b"\x00"),
    "truncated value": encode_raw_frame(5, b"\x01\x05\x00\x00"),
    "repeated component": encode_raw_frame(5, _data_payload((5, F(1.0)), (5, F(2.0)))),
    "empty data payload": encode_raw_frame(5, b""),
    "zero components": encode_raw_frame(5, b"\x00"),
    "unknown config id": encode_raw_frame(6, b"\x63\x00"),
    "config value of the wrong size": encode_raw_frame(6, b"\x01\x00\x00"),
    "payload on an empty frame": encode_raw_frame(4, b"\x00"),
    "short acquisition params": encode_raw_frame(24, b"\x01\x00"),
    "acquisition mode byte 2": encode_raw_frame(24, b"\x02\x00" + F(0.0) + F(0.05)),
    "non-ascii module type": encode_raw_frame(2, b"\xff\xfe\xfd\xfc1208"),
    "set-components count mismatch": encode_raw_frame(3, b"\x03\x05\x18"),
    "save done without error code": encode_raw_frame(16, b""),
}

OUT_OF_RANGE = {
    "heading 400": encode_raw_frame(5, _data_payload((5, F(400.0)))),
    "heading -0.5": encode_raw_frame(5, _data_payload((5, F(-0.5)))),
    "pitch 95": encode_raw_frame(5, _data_payload((24, F(95.0)))),
    "roll -181": encode_raw_frame(5, _data_payload((25, F(-181.0)))),
    "heading NaN": encode_raw_frame(5, _data_payload((5, F(float("nan"))))),
    "temperature infinite": encode_raw_frame(5, _data_payload((7, F(float("inf"))))),
    "declination 200": encode_raw_frame(8, b"\x01" + F(200.0)),
    "negative sample delay": encode_raw_frame(24, b"\x01\x00" + F(0.0) + F(-0.05)),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_payload_is_a_decode_error(name: str) -> None:
    with pytest.raises(CompassFrameError) as excinfo:
        decode_frame(MALFORMED[name])
    assert not isinstance(excinfo.value, (TcmRangeError, TcmUnknownFrameError))
    framer = TcmFramer()
    assert framer.feed(MALFORMED[name] + GOOD) == [decode_frame(GOOD)]
    assert framer.stats.decode_errors == 1


@pytest.mark.parametrize("name", sorted(OUT_OF_RANGE))
def test_out_of_range_value_is_counted_and_dropped(name: str) -> None:
    with pytest.raises(TcmRangeError):
        decode_frame(OUT_OF_RANGE[name])
    framer = TcmFramer()
    assert framer.feed(OUT_OF_RANGE[name] + GOOD) == [decode_frame(GOOD)]
    assert framer.stats.out_of_range == 1
    assert framer.stats.frames == 1


def test_components_known_only_from_trax_are_parsed_not_rejected() -> None:
    frame = decode_frame(
        encode_raw_frame(
            5,
            _data_payload(
                (5, F(90.0)),
                (77, F(0.0) + F(0.0) + F(0.0) + F(1.0)),
                (74, F(0.25)),
                (79, b"\x01"),
                (24, F(1.0)),
                (25, F(2.0)),
            ),
        )
    )
    assert isinstance(frame, DataResp)
    assert frame.value_of(ComponentId.QUATERNION) == (0.0, 0.0, 0.0, 1.0)
    assert frame.value_of(ComponentId.GYRO_X) == 0.25
    assert frame.to_compass_data().heading_status is HeadingStatus.GOOD


def test_constructors_validate_like_the_decoder() -> None:
    with pytest.raises(TcmRangeError):
        CompassData(361.0, 0.0, 0.0)
    with pytest.raises(TcmRangeError):
        CompassData(0.0, 90.5, 0.0)
    with pytest.raises(CompassFrameError):
        ComponentValue(ComponentId.DISTORTION, 1)  # type: ignore[arg-type]
    with pytest.raises(CompassFrameError):
        SetDataComponents(())
    with pytest.raises(CompassFrameError):
        ModInfoResp("TCM", "1208")
    with pytest.raises(CompassFrameError):
        SetConfig(ConfigId.BAUD_RATE, 256)
    with pytest.raises(CompassFrameError):
        SetConfig(ConfigId.TRUE_NORTH, 1)
    with pytest.raises(CompassFrameError):
        SaveDone(-1)


def test_set_config_refuses_to_switch_the_unit_to_little_endian() -> None:
    with pytest.raises(CompassFrameError, match="big-endian"):
        SetConfig(ConfigId.BIG_ENDIAN, False)
    # ...but a unit reporting little-endian is decoded, so the service can see it.
    reply = GetConfigResp(ConfigId.BIG_ENDIAN, False)
    assert decode_frame(encode_frame(reply)) == reply


def test_values_are_float32_rounded_on_construction() -> None:
    value = ComponentValue(ComponentId.HEADING, 359.9).value
    assert value == struct.unpack(">f", struct.pack(">f", 359.9))[0]
    assert CompassData(359.99999, 0.0, 0.0).heading_deg == 360.0


# --------------------------------------------------------------------------- #
# The framer: splits, merges, garbage
# --------------------------------------------------------------------------- #


def _feed_in_pieces(framer: TcmFramer, stream: bytes, cuts: list[int]) -> list[object]:
    out: list[object] = []
    previous = 0
    for cut in sorted(set(cuts)) + [len(stream)]:
        out.extend(framer.feed(stream[previous:cut]))
        previous = cut
        assert framer.buffered_bytes < DEFAULT_MAX_FRAME_BYTES
    return out


@given(st.lists(stream_frame, max_size=12), st.lists(st.integers(0, 2000), max_size=30))
@settings(max_examples=150, deadline=None)
def test_frames_split_and_merged_anyhow_come_out_once_in_order(frames: list[object], cuts: list[int]) -> None:
    stream = b"".join(encode_frame(f) for f in frames)  # type: ignore[arg-type]
    framer = TcmFramer()
    assert _feed_in_pieces(framer, stream, [c for c in cuts if c < len(stream)]) == frames
    assert framer.stats.frames == len(frames)
    assert framer.stats.garbage_bytes == 0
    assert framer.buffered_bytes == 0


def _false_frame_positions(stream: bytes, real_starts: set[int]) -> list[int]:
    """Positions, not real frame starts, where a complete CRC-valid frame seems to begin."""
    positions = []
    for pos in range(len(stream) - MIN_FRAME_BYTES + 1):
        length = int.from_bytes(stream[pos : pos + 2], "big")
        if pos in real_starts or not MIN_FRAME_BYTES <= length <= DEFAULT_MAX_FRAME_BYTES:
            continue
        end = pos + length
        if end <= len(stream) and crc16_xmodem(stream[pos : end - 2]) == int.from_bytes(stream[end - 2 : end], "big"):
            positions.append(pos)
    return positions


def _stream_with_garbage(frames: list[object], garbage: list[bytes]) -> tuple[bytes, set[int]]:
    parts, starts, offset = [], set(), 0
    for index, frame in enumerate(frames):
        junk = garbage[index % len(garbage)] if garbage else b""
        wire = encode_frame(frame)  # type: ignore[arg-type]
        parts += [junk, wire]
        starts.add(offset + len(junk))
        offset += len(junk) + len(wire)
    # Enough trailing noise to complete any header a garbage byte started.
    parts.append(b"\xaa" * DEFAULT_MAX_FRAME_BYTES)
    return b"".join(parts), starts


@given(
    st.lists(stream_frame, min_size=1, max_size=10),
    st.lists(st.binary(min_size=1, max_size=40), min_size=1, max_size=5),
    st.lists(st.integers(0, 3000), max_size=30),
)
@settings(max_examples=200, deadline=None)
def test_frames_among_garbage_come_out_once_in_order(
    frames: list[object], garbage: list[bytes], cuts: list[int]
) -> None:
    stream, starts = _stream_with_garbage(frames, garbage)
    # The CRC is the only validation TCM has: a garbage window that happens to
    # carry a valid CRC (odds about 2**-16 per plausible window, see the
    # TcmFramer docstring) is indistinguishable from a frame. Exclude that case.
    assume(not _false_frame_positions(stream, starts))
    framer = TcmFramer()
    assert _feed_in_pieces(framer, stream, [c for c in cuts if c < len(stream)]) == frames
    assert framer.stats.frames == len(frames)


@given(st.lists(st.binary(max_size=600), max_size=8))
@settings(max_examples=150, deadline=None)
def test_arbitrary_bytes_never_raise_and_the_buffer_stays_bounded(chunks: list[bytes]) -> None:
    framer = TcmFramer()
    for chunk in chunks:
        frames = framer.feed(chunk)
        assert all(type(f) in FRAME_STRATEGIES for f in frames)
        assert framer.buffered_bytes < DEFAULT_MAX_FRAME_BYTES


def test_a_huge_read_is_handled_in_bounded_slices() -> None:
    stream = (b"\x01\x07" * 20_000) + GOOD * 100
    framer = TcmFramer()
    assert len(framer.feed(stream)) == 100
    assert framer.buffered_bytes == 0


def test_bad_crc_frame_is_dropped_and_the_next_frame_survives() -> None:
    corrupted = GOOD[:-1] + bytes((GOOD[-1] ^ 0xFF,))
    framer = TcmFramer()
    assert framer.feed(corrupted + GOOD) == [decode_frame(GOOD)]
    assert framer.stats.crc_errors >= 1
    assert framer.stats.garbage_bytes == len(corrupted)
    assert framer.stats.frames == 1


def test_truncated_frame_is_dropped_when_a_frame_follows_it() -> None:
    # The first frame lost its tail; the next frame's bytes complete its
    # ByteCount, the CRC fails, and the framer resynchronises on the next one.
    framer = TcmFramer()
    assert framer.feed(GOOD[:-6] + GOOD + GOOD) == [decode_frame(GOOD)] * 2
    assert framer.stats.crc_errors >= 1
    assert framer.stats.frames == 2


def test_truncated_frame_is_held_until_its_tail_arrives() -> None:
    framer = TcmFramer()
    assert framer.feed(GOOD[:-1]) == []
    assert framer.buffered_bytes == len(GOOD) - 1
    assert framer.feed(GOOD[-1:]) == [decode_frame(GOOD)]


@pytest.mark.parametrize("header", [b"\xff\xff", b"\x00\x00", b"\x00\x04", b"\x10\x00"])
def test_absurd_byte_count_is_skipped_byte_by_byte(header: bytes) -> None:
    framer = TcmFramer()
    assert framer.feed(header + GOOD) == [decode_frame(GOOD)]
    assert framer.stats.bad_length >= 1
    assert framer.stats.garbage_bytes == len(header)


def test_a_garbage_header_claiming_a_long_frame_does_not_hold_frames_back() -> None:
    # 0x00C8 = 200 bytes, frame id 0x42 (unknown): without look-ahead the two
    # real frames would wait until 200 bytes had arrived.
    framer = TcmFramer()
    assert framer.feed(b"\x00\xc8\x42" + GOOD + GOOD) == [decode_frame(GOOD)] * 2
    assert framer.stats.garbage_bytes == 3


def test_a_garbage_header_that_looks_like_a_data_resp_is_ruled_out_by_its_layout() -> None:
    # id 5 (kGetDataResp) with ByteCount 60, but the next byte (the real
    # frame's ByteCount high byte, 0x00) is a component count of 0.
    framer = TcmFramer()
    assert framer.feed(b"\x00\x3c\x05" + GOOD) == [decode_frame(GOOD)]


def test_unknown_frame_id_with_valid_crc_is_counted_and_consumed() -> None:
    unknown = encode_raw_frame(0x42, b"\x00\x05\x04\xbf\x71")  # contains a kGetData frame
    framer = TcmFramer()
    assert framer.feed(unknown + GOOD) == [decode_frame(GOOD)]
    assert framer.stats.unknown_frame == 1
    assert framer.stats.garbage_bytes == 0
    with pytest.raises(TcmUnknownFrameError):
        decode_frame(unknown)


def test_framer_rejects_a_maximum_outside_the_protocol() -> None:
    with pytest.raises(ValueError):
        TcmFramer(max_frame_bytes=4)
    with pytest.raises(ValueError):
        TcmFramer(max_frame_bytes=5000)


def test_reset_forgets_a_partial_frame() -> None:
    framer = TcmFramer()
    framer.feed(GOOD[:10])
    framer.reset()
    assert framer.buffered_bytes == 0
    assert framer.feed(GOOD) == [decode_frame(GOOD)]


# --------------------------------------------------------------------------- #
# The configuration sequence the compass service sends
# --------------------------------------------------------------------------- #


def test_configuration_sequence_sets_components_20hz_and_starts() -> None:
    frames = configuration_frames()
    assert [type(f) for f in frames] == [
        StopContinuousMode,
        GetModInfo,
        SetConfig,
        SetDataComponents,
        SetAcqParams,
        StartContinuousMode,
    ]
    assert frames[2] == SetConfig(ConfigId.BIG_ENDIAN, True)
    assert frames[3] == SetDataComponents(DEFAULT_COMPONENTS)
    assert frames[3].components[:3] == (ComponentId.HEADING, ComponentId.PITCH, ComponentId.ROLL)
    assert frames[4] == SetAcqParams(CONTINUOUS_20HZ)
    # mode 1 (continuous), no flush, AcquireDelay 0.0, SampleDelay 0.05 s.
    assert encode_frame(frames[4])[2:-2] == bytes((24, 1, 0)) + F(0.0) + F(0.05)
    assert [expected_reply(f) for f in frames] == [
        None,
        ModInfoResp,
        SetConfigDone,
        None,
        SetAcqParamsDone,
        None,
    ]


def test_default_data_resp_is_a_30_byte_frame() -> None:
    data = CompassData(1.0, 2.0, 3.0, temperature_c=20.0, distortion=False, calibrated=True)
    assert len(encode_frame(DataResp.from_compass_data(data))) == 30
