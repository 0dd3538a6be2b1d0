"""Tests for the RS232 steering-controller codec (protocol/steering_serial.py).

Covers the CRC definition, round trips of every message, strict decoding of
every malformed frame, the stream framer against each named failure (split,
merged, garbage, false SYNC, truncated, bad CRC, bad length, unknown type, bad
payload), and hypothesis properties: valid frames among random garbage, cut
into random chunks, come out exactly once and in order; nothing ever raises.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rowpilot.protocol.errors import ProtocolError, SerialFrameError
from rowpilot.protocol.steering_serial import (
    MAX_FRAME_SIZE,
    MAX_PAYLOAD_SIZE,
    SYNC,
    ControllerFault,
    ControllerMode,
    ControllerStatus,
    Frame,
    FramerStats,
    MessageType,
    SerialFramer,
    SteerSetpoint,
    ValveCommand,
    ValveSide,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
    heading_change_from_angle_deg,
    seq_gap,
)

# -- helpers ------------------------------------------------------------------------------


def crc_bitwise(data: bytes) -> int:
    """Independent reference: CRC-16/CCITT-FALSE one bit at a time."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def raw_frame(type_byte: int, seq: int, payload: bytes, length: int | None = None) -> bytes:
    """A frame with a correct CRC around arbitrary content (to test the decoder)."""
    body = bytes((len(payload) if length is None else length, type_byte, seq)) + payload
    return SYNC + body + crc_bitwise(body).to_bytes(2, "big")


SETPOINT = SteerSetpoint(
    mode=ControllerMode.AUTO, heading_change_deg=-12.5, target_heading_deg=87.25, max_flow_pct=60.0
)
VALVE = ValveCommand(mode=ControllerMode.AUTO, direction=ValveSide.LEFT, flow_pct=45.5)
STATUS = ControllerStatus(
    mode=ControllerMode.AUTO,
    heading_deg=87.25,
    left_valve_on=True,
    right_valve_on=False,
    flow_pct=60.0,
    air_pressure_mpa=0.42,
    pump_on=False,
    faults=ControllerFault.NONE,
    left_clutch_pull_pct=35.0,
    right_clutch_pull_pct=0.0,
    echo_seq=7,
    loop_counter=123,
)


def feed_all(framer: SerialFramer, chunks: list[bytes]) -> list[Frame]:
    out: list[Frame] = []
    for chunk in chunks:
        out.extend(framer.feed(chunk))
        assert framer.pending_bytes < MAX_FRAME_SIZE
    return out


# -- strategies ---------------------------------------------------------------------------

modes = st.sampled_from(ControllerMode)
pct = st.floats(0.0, 100.0)
headings = st.floats(0.0, 360.0)

setpoints = st.builds(
    SteerSetpoint,
    mode=modes,
    heading_change_deg=st.floats(-180.0, 180.0),
    target_heading_deg=st.none() | headings,
    max_flow_pct=pct,
)
valve_commands = st.builds(
    ValveCommand, mode=modes, direction=st.sampled_from(ValveSide), flow_pct=pct
)
statuses = st.builds(
    ControllerStatus,
    mode=modes,
    heading_deg=st.none() | headings,
    left_valve_on=st.booleans(),
    right_valve_on=st.booleans(),
    flow_pct=pct,
    air_pressure_mpa=st.floats(0.0, 1.0),
    pump_on=st.booleans(),
    faults=st.integers(0, 0xFFFF).map(ControllerFault),
    left_clutch_pull_pct=st.none() | pct,
    right_clutch_pull_pct=st.none() | pct,
    echo_seq=st.integers(0, 255),
    loop_counter=st.integers(0, 255),
)
messages = setpoints | valve_commands | statuses
seqs = st.integers(0, 255)


def close_heading(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    diff = (a - b + 180.0) % 360.0 - 180.0
    return abs(diff) <= 0.005 + 1e-9


# -- CRC ----------------------------------------------------------------------------------


def test_crc_check_value() -> None:
    # The catalogue check value of CRC-16/CCITT-FALSE.
    assert crc16_ccitt_false(b"123456789") == 0x29B1


@given(st.binary(max_size=64))
@settings(max_examples=100)
def test_crc_matches_bitwise_reference(data: bytes) -> None:
    assert crc16_ccitt_false(data) == crc_bitwise(data)


def test_worked_example_in_docs() -> None:
    # docs/protocol-rs232.md, "Worked example": keep the two in step.
    frame = encode_frame(SETPOINT, seq=7)
    assert frame == bytes.fromhex("aa55 07 01 07 01 fb1e 2215 0258 3f5f")
    assert crc16_ccitt_false(frame[2:-2]) == 0x3F5F
    assert encode_frame(STATUS, seq=42) == bytes.fromhex(
        "aa55 0e 81 2a 01 2215 01 0258 01a4 0000 23 00 07 7b 0aab"
    )
    assert encode_frame(VALVE, seq=3) == bytes.fromhex("aa55 04 02 03 01 01 01c7 8e84")


# -- round trips --------------------------------------------------------------------------


@given(setpoints, seqs)
@settings(max_examples=150)
def test_setpoint_round_trip(msg: SteerSetpoint, seq: int) -> None:
    frame = decode_frame(encode_frame(msg, seq))
    got = frame.message
    assert frame.seq == seq
    assert isinstance(got, SteerSetpoint)
    assert got.mode is msg.mode
    assert abs(got.heading_change_deg - msg.heading_change_deg) <= 0.005 + 1e-9
    assert close_heading(got.target_heading_deg, msg.target_heading_deg)
    assert abs(got.max_flow_pct - msg.max_flow_pct) <= 0.05 + 1e-9
    # Decoded values are exactly representable: a second trip changes nothing.
    assert decode_frame(encode_frame(got, seq)).message == got


@given(valve_commands, seqs)
@settings(max_examples=100)
def test_valve_command_round_trip(msg: ValveCommand, seq: int) -> None:
    frame = decode_frame(encode_frame(msg, seq))
    got = frame.message
    assert frame.seq == seq
    assert isinstance(got, ValveCommand)
    assert (got.mode, got.direction) == (msg.mode, msg.direction)
    assert abs(got.flow_pct - msg.flow_pct) <= 0.05 + 1e-9
    assert decode_frame(encode_frame(got, seq)).message == got


@given(statuses, seqs)
@settings(max_examples=150)
def test_status_round_trip(msg: ControllerStatus, seq: int) -> None:
    frame = decode_frame(encode_frame(msg, seq))
    got = frame.message
    assert frame.seq == seq
    assert isinstance(got, ControllerStatus)
    assert got.mode is msg.mode
    assert close_heading(got.heading_deg, msg.heading_deg)
    assert (got.left_valve_on, got.right_valve_on, got.pump_on) == (
        msg.left_valve_on,
        msg.right_valve_on,
        msg.pump_on,
    )
    assert abs(got.flow_pct - msg.flow_pct) <= 0.05 + 1e-9
    assert abs(got.air_pressure_mpa - msg.air_pressure_mpa) <= 0.0005 + 1e-9
    assert got.faults == msg.faults
    for got_pull, sent_pull in (
        (got.left_clutch_pull_pct, msg.left_clutch_pull_pct),
        (got.right_clutch_pull_pct, msg.right_clutch_pull_pct),
    ):
        assert (got_pull is None) == (sent_pull is None)
        if got_pull is not None and sent_pull is not None:
            assert abs(got_pull - sent_pull) <= 0.5 + 1e-9
    assert (got.echo_seq, got.loop_counter) == (msg.echo_seq, msg.loop_counter)
    assert decode_frame(encode_frame(got, seq)).message == got


def test_heading_360_is_sent_as_0() -> None:
    msg = SteerSetpoint(ControllerMode.AUTO, 0.0, target_heading_deg=359.999)
    assert decode_frame(encode_frame(msg, 0)).message.target_heading_deg == 0.0


def test_unknown_fault_bits_are_kept() -> None:
    # A newer firmware's fault must not vanish on the way to the supervisor.
    status = ControllerStatus(
        ControllerMode.MANUAL, None, False, False, 0.0, 0.1, True,
        faults=ControllerFault(0x8000) | ControllerFault.LOW_AIR_PRESSURE,
    )
    faults = decode_frame(encode_frame(status, 0)).message.faults
    assert int(faults) == 0x8002
    assert ControllerFault.LOW_AIR_PRESSURE in faults


def test_absent_optionals_use_sentinels() -> None:
    status = ControllerStatus(ControllerMode.MANUAL, None, False, False, 0.0, 0.0, False)
    frame = encode_frame(status, 0)
    assert frame[6:8] == b"\xff\xff"  # heading unknown
    assert frame[15:17] == b"\xff\xff"  # no clutch position sensors
    assert decode_frame(frame).message == status


def test_sign_convention_helper_and_seq_gap() -> None:
    # rowpilot angles are positive left; the wire's Δψ is positive clockwise.
    assert heading_change_from_angle_deg(10.0) == -10.0
    assert seq_gap(254, 255) == 0
    assert seq_gap(255, 0) == 0
    assert seq_gap(250, 3) == 8


# -- encode range checks --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (SteerSetpoint(ControllerMode.AUTO, 180.01), "heading_change_deg"),
        (SteerSetpoint(ControllerMode.AUTO, -200.0), "heading_change_deg"),
        (SteerSetpoint(ControllerMode.AUTO, math.nan), "heading_change_deg"),
        (SteerSetpoint(ControllerMode.AUTO, math.inf), "heading_change_deg"),
        (SteerSetpoint(ControllerMode.AUTO, 0.0, target_heading_deg=-0.5), "target_heading_deg"),
        (SteerSetpoint(ControllerMode.AUTO, 0.0, target_heading_deg=360.5), "target_heading_deg"),
        (SteerSetpoint(ControllerMode.AUTO, 0.0, max_flow_pct=100.1), "max_flow_pct"),
        (SteerSetpoint(ControllerMode.AUTO, "5"), "heading_change_deg"),  # type: ignore[arg-type]
        (SteerSetpoint(2, 0.0), "mode"),  # type: ignore[arg-type]
        (SteerSetpoint("auto", 0.0), "mode"),  # type: ignore[arg-type]
        (ValveCommand(ControllerMode.AUTO, ValveSide.LEFT, -1.0), "flow_pct"),
        (ValveCommand(ControllerMode.AUTO, 3, 10.0), "direction"),  # type: ignore[arg-type]
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 1.2, False),
            "air_pressure_mpa",
        ),
        (
            ControllerStatus(ControllerMode.AUTO, 400.0, False, False, 0.0, 0.5, False),
            "heading_deg",
        ),
        (ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 101.0, 0.5, False), "flow_pct"),
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 0.5, False,
                             left_clutch_pull_pct=120.0),
            "left_clutch_pull_pct",
        ),
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 0.5, False,
                             right_clutch_pull_pct=-3.0),
            "right_clutch_pull_pct",
        ),
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 0.5, False, echo_seq=256),
            "echo_seq",
        ),
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 0.5, False,
                             loop_counter=-1),
            "loop_counter",
        ),
        (
            ControllerStatus(ControllerMode.AUTO, 0.0, False, False, 0.0, 0.5, False,
                             faults=ControllerFault(0x10000)),
            "faults",
        ),
    ],
)
def test_encode_rejects_out_of_range_naming_the_field(msg: object, field: str) -> None:
    with pytest.raises(SerialFrameError, match=field):
        encode_frame(msg, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("seq", [-1, 256, 1.0, True])
def test_encode_rejects_bad_seq(seq: object) -> None:
    with pytest.raises(SerialFrameError, match="seq"):
        encode_frame(SETPOINT, seq)  # type: ignore[arg-type]


def test_encode_rejects_foreign_message() -> None:
    with pytest.raises(SerialFrameError, match="message"):
        encode_frame("hello", 0)  # type: ignore[arg-type]


def test_serial_frame_error_is_a_protocol_error() -> None:
    assert issubclass(SerialFrameError, ProtocolError)


# -- strict decode ----------------------------------------------------------------------------

GOOD = encode_frame(SETPOINT, 7)


def flip(data: bytes, index: int, mask: int = 0x01) -> bytes:
    out = bytearray(data)
    out[index] ^= mask
    return bytes(out)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        pytest.param(b"", "shorter", id="empty"),
        pytest.param(GOOD[:6], "shorter", id="shorter_than_header_and_crc"),
        pytest.param(GOOD[:-1], "length", id="truncated"),
        pytest.param(GOOD + b"\x00", "length", id="trailing_byte"),
        pytest.param(b"\xaa\x56" + GOOD[2:], "sync", id="bad_sync"),
        pytest.param(raw_frame(0x01, 0, bytes(33)), "maximum", id="length_above_max"),
        pytest.param(flip(GOOD, len(GOOD) - 1), "crc", id="bad_crc_byte"),
        pytest.param(flip(GOOD, 7, 0x80), "crc", id="bit_flip_in_payload"),
        pytest.param(raw_frame(0x7F, 0, b"\x00\x01"), "type", id="unknown_type"),
        pytest.param(raw_frame(0x01, 0, bytes(5)), "STEER_SETPOINT needs 7", id="short_payload"),
        pytest.param(raw_frame(0x81, 0, bytes(15)), "CONTROLLER_STATUS", id="long_payload"),
        pytest.param(raw_frame(0x01, 0, struct.pack(">BhHH", 2, 0, 0, 0)), "mode", id="bad_mode"),
        pytest.param(
            raw_frame(0x01, 0, struct.pack(">BhHH", 1, 18001, 0, 0)),
            "heading_change_deg",
            id="heading_change_beyond_180",
        ),
        pytest.param(
            raw_frame(0x01, 0, struct.pack(">BhHH", 1, 0, 36000, 0)),
            "target_heading_deg",
            id="target_heading_36000",
        ),
        pytest.param(
            raw_frame(0x01, 0, struct.pack(">BhHH", 1, 0, 0, 1001)),
            "max_flow_pct",
            id="flow_above_100",
        ),
        pytest.param(raw_frame(0x02, 0, struct.pack(">BBH", 0, 3, 0)), "direction", id="bad_dir"),
        pytest.param(
            raw_frame(0x81, 0, struct.pack(">BHBHHHBBBB", 0, 0, 0x08, 0, 0, 0, 0, 0, 0, 0)),
            "valve_state",
            id="reserved_valve_bits",
        ),
        pytest.param(
            raw_frame(0x81, 0, struct.pack(">BHBHHHBBBB", 0, 0, 0, 0, 1001, 0, 0, 0, 0, 0)),
            "air_pressure_mpa",
            id="pressure_above_1mpa",
        ),
        pytest.param(
            raw_frame(0x81, 0, struct.pack(">BHBHHHBBBB", 0, 0, 0, 0, 0, 0, 101, 0, 0, 0)),
            "left_clutch_pull_pct",
            id="pull_above_100",
        ),
    ],
)
def test_decode_frame_rejects(data: bytes, match: str) -> None:
    with pytest.raises(SerialFrameError, match=match):
        decode_frame(data)


@given(st.integers(0, 255), seqs, st.binary(max_size=MAX_PAYLOAD_SIZE))
@settings(max_examples=300)
def test_crc_valid_frames_of_any_content_decode_or_raise_serial_frame_error(
    type_byte: int, seq: int, payload: bytes
) -> None:
    data = raw_frame(type_byte, seq, payload)
    try:
        frame = decode_frame(data)
    except SerialFrameError:
        frame = None
    framer = SerialFramer()
    out = framer.feed(data)
    stats = framer.stats
    # The framer and the strict decoder agree, and the frame lands in exactly one count.
    assert out == ([] if frame is None else [frame])
    assert stats.frames_ok + stats.unknown_type + stats.bad_payload == 1
    assert (stats.unknown_type == 1) == (type_byte not in set(MessageType))
    assert stats.garbage_bytes == framer.pending_bytes == 0


# -- the framer, case by case -------------------------------------------------------------------

F1 = encode_frame(SETPOINT, 1)
F2 = encode_frame(STATUS, 2)
F3 = encode_frame(VALVE, 3)


def test_frame_split_byte_by_byte() -> None:
    framer = SerialFramer()
    out = feed_all(framer, [bytes([b]) for b in F2])
    assert out == [decode_frame(F2)]
    assert framer.stats == FramerStats(frames_ok=1)


def test_several_frames_in_one_read() -> None:
    framer = SerialFramer()
    assert framer.feed(F1 + F2 + F3) == [decode_frame(f) for f in (F1, F2, F3)]
    assert framer.stats == FramerStats(frames_ok=3)


def test_leading_and_trailing_garbage() -> None:
    framer = SerialFramer()
    out = framer.feed(b"\x00\x13\x55\xff" + F1 + b"\x01\x02\x55")
    assert out == [decode_frame(F1)]
    assert framer.stats.garbage_bytes == 7
    assert framer.pending_bytes == 0


def test_trailing_sync_half_is_kept_for_the_next_read() -> None:
    framer = SerialFramer()
    assert framer.feed(b"\x00" + F1[:1]) == []
    assert framer.pending_bytes == 1
    assert framer.feed(F1[1:]) == [decode_frame(F1)]


def test_false_sync_with_small_length_inside_garbage() -> None:
    # AA 55 05 claims a 12-byte frame that swallows the start of F1: its CRC fails
    # and the framer finds F1 inside it.
    framer = SerialFramer()
    out = framer.feed(b"\x17\xaa\x55\x05" + F1 + F2)
    assert out == [decode_frame(F1), decode_frame(F2)]
    assert framer.stats.crc_errors == 1
    assert framer.stats.garbage_bytes == 4


def test_false_sync_with_oversize_length_inside_garbage() -> None:
    framer = SerialFramer()
    out = framer.feed(b"\xaa\x55\xc8" + F1)
    assert out == [decode_frame(F1)]
    assert framer.stats.bad_length == 1
    assert framer.stats.garbage_bytes == 3


def test_false_sync_then_valid_frame_is_not_held_back() -> None:
    # AA 55 20 claims 39 bytes; F1 (14) is complete inside it and nothing follows.
    # Rule 5: F1 is delivered now, not when 39 bytes have arrived.
    framer = SerialFramer()
    assert framer.feed(b"\xaa\x55\x20\x01\x00" + F1) == [decode_frame(F1)]
    assert framer.stats.truncated == 1
    assert framer.pending_bytes == 0


def test_truncated_frame_followed_by_valid_frame() -> None:
    # F2 (21 bytes) cut after 5: F1 (14) completes inside its claimed span, so
    # rule 5 abandons the truncated candidate at once.
    framer = SerialFramer()
    out = feed_all(framer, [F2[:5], F1])
    assert out == [decode_frame(F1)]
    assert framer.stats.truncated == 1
    assert framer.stats.garbage_bytes == 5
    # Cut after 9: the claimed span ends inside F1, the CRC fails, F1 is found.
    framer = SerialFramer()
    out = feed_all(framer, [F2[:9], F1])
    assert out == [decode_frame(F1)]
    assert (framer.stats.crc_errors, framer.stats.garbage_bytes) == (1, 9)
    # And when the valid frame itself arrives in pieces behind the truncated one:
    framer = SerialFramer()
    pieces = [F2[:12], F3[:4], F3[4:], F1[:2], F1[2:]]
    assert feed_all(framer, pieces) == [decode_frame(F3), decode_frame(F1)]


def test_truncated_header_followed_by_valid_frame() -> None:
    framer = SerialFramer()
    assert framer.feed(F2[:4] + F3) == [decode_frame(F3)]


def test_bad_crc_then_valid_frame() -> None:
    framer = SerialFramer()
    out = framer.feed(flip(F2, 10) + F3)
    assert out == [decode_frame(F3)]
    assert framer.stats.crc_errors == 1
    assert framer.stats.garbage_bytes == len(F2)


def test_corrupted_length_byte_then_valid_frame() -> None:
    for corrupted_len in (0x00, 0x03, 0x0F, 0x20, 0x21, 0xFF):
        bad = bytearray(F2)
        bad[2] = corrupted_len
        framer = SerialFramer()
        out = feed_all(framer, [bytes(bad), F1, F3])
        assert out == [decode_frame(F1), decode_frame(F3)], corrupted_len


def test_unknown_type_is_skipped_whole() -> None:
    # The CRC is valid, so the frame boundaries are right: skip it in one piece
    # (its payload happens to contain a SYNC pair, which must not matter).
    unknown = raw_frame(0x42, 9, SYNC + b"\x00\x01\x02")
    framer = SerialFramer()
    assert framer.feed(F1 + unknown + F3) == [decode_frame(F1), decode_frame(F3)]
    assert framer.stats == FramerStats(frames_ok=2, unknown_type=1)


def test_bad_payload_in_crc_valid_frame_is_counted() -> None:
    bad_mode = raw_frame(0x02, 4, struct.pack(">BBH", 9, 1, 0))
    wrong_size = raw_frame(0x81, 5, bytes(3))
    framer = SerialFramer()
    assert framer.feed(bad_mode + wrong_size + F3) == [decode_frame(F3)]
    assert framer.stats == FramerStats(frames_ok=1, bad_payload=2)


def test_buffer_stays_bounded() -> None:
    framer = SerialFramer()
    rng = random.Random(1)
    for _ in range(50):
        framer.feed(rng.randbytes(200) + b"\xaa\x55\x20")
        assert framer.pending_bytes < MAX_FRAME_SIZE
    assert framer.feed(b"\x00" * MAX_FRAME_SIZE + F1) == [decode_frame(F1)]


def test_reset_drops_pending_bytes() -> None:
    framer = SerialFramer()
    framer.feed(F2[:10])
    framer.reset()
    assert framer.pending_bytes == 0
    assert framer.stats.garbage_bytes == 10
    assert framer.feed(F2[10:] + F1) == [decode_frame(F1)]


def test_accepts_bytearray_and_memoryview() -> None:
    framer = SerialFramer()
    assert framer.feed(bytearray(F1)) + framer.feed(memoryview(F3)) == [
        decode_frame(F1),
        decode_frame(F3),
    ]


# -- properties: streams of garbage and frames ----------------------------------------------------

garbage_pieces = st.one_of(
    st.binary(min_size=1, max_size=24),
    st.just(b"\xaa"),
    st.just(SYNC),
    st.builds(lambda n, tail: SYNC + bytes([n]) + tail, st.integers(0, 255), st.binary(max_size=8)),
    # Truncated prefixes and corrupted copies of real frames.
    st.builds(
        lambda m, s, cut: encode_frame(m, s)[: 1 + cut % (len(encode_frame(m, s)) - 1)],
        messages, seqs, st.integers(0, 30),
    ),
    st.builds(
        lambda m, s, i, mask: flip(encode_frame(m, s), i % len(encode_frame(m, s)), mask),
        messages, seqs, st.integers(0, 30), st.integers(1, 255),
    ),
)
garbage = st.lists(garbage_pieces, max_size=3).map(b"".join)


def crc_valid_starts(data: bytes) -> set[int]:
    """Every offset where data holds a complete, CRC-valid frame (reference check)."""
    starts = set()
    for pos in range(len(data) - 6):
        if data[pos : pos + 2] != SYNC or data[pos + 2] > MAX_PAYLOAD_SIZE:
            continue
        end = pos + 7 + data[pos + 2]
        if end <= len(data) and crc_bitwise(data[pos + 2 : end - 2]) == int.from_bytes(
            data[end - 2 : end], "big"
        ):
            starts.add(pos)
    return starts


@st.composite
def streams(draw: st.DrawFn) -> tuple[list[Frame], list[bytes], int]:
    """Valid frames with garbage before, between and after, cut into chunks.

    Without byte stuffing a stream is ambiguous when garbage, or garbage joined
    to the start of the next frame, itself forms a CRC-valid frame (about 2**-16
    per false SYNC; 2**-8 for a frame cut by just its last byte when that was
    0xAA). No receiver can tell those apart, so they are filtered out: then the
    planted frames are the only valid ones and must come out exactly.
    """
    msgs = draw(st.lists(st.tuples(messages, seqs), max_size=8))
    parts = [draw(garbage)]
    expected, planted, offset = [], set(), len(parts[0])
    for msg, seq in msgs:
        frame = encode_frame(msg, seq)
        expected.append(decode_frame(frame))
        planted.add(offset)
        parts += [frame, draw(garbage)]
        offset += len(frame) + len(parts[-1])
    data = b"".join(parts)
    assume(crc_valid_starts(data) == planted)
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=12)))
    chunks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)])]
    frame_bytes = sum(len(encode_frame(m, s)) for m, s in msgs)
    return expected, chunks, frame_bytes


@given(streams())
@settings(max_examples=250, suppress_health_check=[HealthCheck.too_slow])
def test_valid_frames_survive_garbage_and_chunking(
    stream: tuple[list[Frame], list[bytes], int],
) -> None:
    expected, chunks, frame_bytes = stream
    framer = SerialFramer()
    out = feed_all(framer, chunks)
    assert out == expected
    stats = framer.stats
    assert stats.frames_ok == len(expected)
    # Every byte is accounted for: in a frame, in the garbage count, or pending.
    fed = sum(len(c) for c in chunks)
    assert stats.unknown_type == stats.bad_payload == 0
    assert frame_bytes + stats.garbage_bytes + framer.pending_bytes == fed


def test_frame_cut_by_its_last_byte_borrows_the_next_sync() -> None:
    # The documented limit of unstuffed framing (docs/protocol-rs232.md, "Limits"):
    # a frame missing only its final byte, when that byte was 0xAA, is completed
    # by the next frame's first SYNC byte. Its content is right; the next frame
    # is lost (a SEQ gap of one). Find such a frame and check exactly that.
    candidates = (
        encode_frame(ValveCommand(ControllerMode.AUTO, ValveSide.LEFT, flow / 10), seq)
        for flow in range(1001)
        for seq in range(256)
    )
    cut = next(f for f in candidates if f[-1] == 0xAA)
    framer = SerialFramer()
    out = framer.feed(cut[:-1] + F1 + F3)
    assert out == [decode_frame(cut), decode_frame(F3)]


@given(st.lists(st.binary(max_size=64), max_size=40))
@settings(max_examples=200)
def test_pure_garbage_never_raises(chunks: list[bytes]) -> None:
    framer = SerialFramer()
    for frame in feed_all(framer, chunks):
        assert isinstance(frame, Frame)
    stats = framer.stats
    assert stats.garbage_bytes + framer.pending_bytes <= sum(len(c) for c in chunks)


@given(st.lists(messages, min_size=1, max_size=5), st.integers(1, 6))
@settings(max_examples=100)
def test_fixed_size_reads_deliver_every_frame(msgs: list[object], read_size: int) -> None:
    data = b"".join(encode_frame(m, i) for i, m in enumerate(msgs))  # type: ignore[arg-type]
    framer = SerialFramer()
    chunks = [data[i : i + read_size] for i in range(0, len(data), read_size)]
    out = feed_all(framer, chunks)
    assert [f.seq for f in out] == list(range(len(msgs)))
    assert framer.stats == FramerStats(frames_ok=len(msgs))
