"""protocol/slcan.py: the Lawicel/slcan text protocol, adapter side.

Checked against python-can's own slcan implementation: a real ``slcanBus`` on
pyserial's ``loop://`` port shows what python-can writes (its open sequence, its
frames) and parses what we encode, without a pty.
"""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol.errors import CanCodecError
from rowpilot.protocol.slcan import (
    ACK_EXTENDED,
    ACK_STANDARD,
    ERROR,
    MAX_LINE_LENGTH,
    OK,
    AdapterIdentity,
    CanFrame,
    Close,
    Empty,
    Open,
    SerialNumber,
    SetBitrate,
    SetBtr,
    SlcanAdapterParser,
    SlcanAdapterState,
    StatusFlag,
    StatusFlags,
    Timestamps,
    Transmit,
    Unknown,
    Version,
    decode_frame,
    encode_can_frame,
    encode_frame,
    parse_command,
)

standard_frames = st.builds(
    CanFrame,
    arbitration_id=st.integers(0, 0x7FF),
    data=st.binary(max_size=8),
)
extended_frames = st.builds(
    CanFrame,
    arbitration_id=st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=8),
    extended=st.just(True),
)
remote_frames = st.builds(
    CanFrame,
    arbitration_id=st.integers(0, 0x7FF),
    remote=st.just(True),
    dlc=st.integers(0, 8),
)
frames = st.one_of(standard_frames, extended_frames, remote_frames)


# -- frame encoding ----------------------------------------------------------------------


def test_encode_frame_examples():
    assert encode_frame(0x006, bytes.fromhex("2945 6F1F 4355 8A85")) == b"t006829456F1F43558A85\r"
    assert encode_frame(0x1ABCDEF0, b"\x01", extended=True) == b"T1ABCDEF0101\r"
    assert encode_frame(0x7FF, b"") == b"t7FF0\r"
    assert encode_frame(0x006, b"\xAA", timestamp_ms=61_234) == b"t0061AA04D2\r"  # wraps at 60000


@settings(max_examples=200)
@given(frame=frames)
def test_parser_round_trip(frame):
    parser = SlcanAdapterParser()
    assert parser.feed(encode_can_frame(frame)) == [Transmit(frame)]
    assert parser.errors == 0


@given(frame=frames)
def test_decode_accepts_lower_case_hex(frame):
    line = encode_can_frame(frame)[:-1]
    lowered = line[:1] + line[1:].lower()
    assert decode_frame(lowered) == frame


@pytest.mark.parametrize(
    "line",
    [b"t80080000000000000000", b"t0059", b"t0051000", b"t00510", b"t005A", b"t0G50",
     b"T200000001AA", b"r0059", b"r00511", b"t00", b"x"],
)
def test_decode_rejects_malformed_frames(line):
    with pytest.raises(CanCodecError):
        decode_frame(line)


def test_frame_rejects_impossible_values():
    with pytest.raises(CanCodecError):
        CanFrame(0x800, b"")
    with pytest.raises(CanCodecError):
        CanFrame(1, bytes(9))
    with pytest.raises(CanCodecError):
        CanFrame(1, b"\x01", remote=True)


# -- commands ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "command"),
    [
        (b"O", Open()),
        (b"L", Open(listen_only=True)),
        (b"C", Close()),
        (b"S6", SetBitrate(6)),
        (b"S9", SetBitrate(9)),
        (b"s031C", SetBtr(0x03, 0x1C)),
        (b"V", Version()),
        (b"N", SerialNumber()),
        (b"F", StatusFlags()),
        (b"Z1", Timestamps(True)),
        (b"Z0", Timestamps(False)),
        (b"", Empty()),
    ],
)
def test_parse_commands(line, command):
    assert parse_command(line) == command


@pytest.mark.parametrize("line", [b"S", b"SA", b"S10", b"s03", b"Z2", b"O1", b"Vx", b"Y2", b"?", b"\xff\x00"])
def test_bad_commands_are_unknown(line):
    assert isinstance(parse_command(line), Unknown)


def test_set_bitrate_maps_codes():
    assert SetBitrate(6).bitrate == 500_000
    assert SetBitrate(8).bitrate == 1_000_000


@settings(max_examples=300)
@given(data=st.binary(max_size=300), cut=st.integers(0, 300))
def test_garbage_never_raises_and_splitting_does_not_matter(data, cut):
    whole = SlcanAdapterParser()
    commands = whole.feed(data)
    split = SlcanAdapterParser()
    assert split.feed(data[:cut]) + split.feed(data[cut:]) == commands
    assert len(commands) == data.count(b"\r")
    assert whole.errors == sum(isinstance(c, Unknown) for c in commands)
    assert whole.lines == len(commands)


def test_overlong_line_is_one_error_then_the_parser_resyncs():
    parser = SlcanAdapterParser()
    out = parser.feed(b"t" + b"A" * (3 * MAX_LINE_LENGTH) + b"\rO\r")
    assert isinstance(out[0], Unknown) and out[1:] == [Open()]
    assert parser.errors == 1


def test_line_feeds_are_ignored():
    assert SlcanAdapterParser().feed(b"S6\r\nO\r\n") == [SetBitrate(6), Open()]


# -- what python-can actually sends and reads ---------------------------------------------


@pytest.fixture
def loop_bus():
    bus = can.Bus(interface="slcan", channel="loop://", bitrate=500_000, sleep_after_open=0)
    try:
        yield bus
    finally:
        bus.shutdown()


def _written(bus) -> bytes:
    port = bus.serialPortOrig
    return port.read(port.in_waiting)


def test_python_can_open_sequence(loop_bus):
    commands = SlcanAdapterParser().feed(_written(loop_bus))
    assert commands == [Close(), SetBitrate(6), Empty(), Open(), Open()]
    # A strict Lawicel adapter refuses the first C (closed) and the second O (open);
    # python-can ignores those BELLs. The channel ends up open at 500 kbit/s.
    state = SlcanAdapterState()
    replies = [state.handle(c).response for c in commands]
    assert replies == [ERROR, OK, OK, OK, ERROR]
    assert state.is_open and state.host_bitrate == 500_000 and state.bus_usable


def test_python_can_transmits_parse(loop_bus):
    _written(loop_bus)
    parser = SlcanAdapterParser()

    @settings(max_examples=60, deadline=None)
    @given(frame=st.one_of(standard_frames, extended_frames))
    def check(frame):
        msg = can.Message(
            arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=frame.extended
        )
        loop_bus.send(msg)
        assert parser.feed(_written(loop_bus)) == [Transmit(frame)]

    check()


def test_python_can_parses_our_frames(loop_bus):
    _written(loop_bus)

    @settings(max_examples=60, deadline=None)
    @given(frame=st.one_of(standard_frames, extended_frames), stamp=st.none() | st.integers(0, 10**7))
    def check(frame, stamp):
        loop_bus.serialPortOrig.write(encode_frame(frame.arbitration_id, frame.data, frame.extended, stamp))
        msg = loop_bus.recv(timeout=1.0)
        assert msg is not None
        assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (
            frame.arbitration_id,
            frame.data,
            frame.extended,
        )

    check()


def test_python_can_reads_version_and_serial(loop_bus):
    _written(loop_bus)
    state = SlcanAdapterState(identity=AdapterIdentity(hardware_version=12, software_version=34, serial_number="AB12"))
    port = loop_bus.serialPortOrig
    # loop:// returns what is written: pre-load the adapter's answers, then ask.
    port.write(state.handle(Version()).response)
    assert loop_bus.get_version(timeout=1.0) == (12, 34)
    port.reset_input_buffer()
    port.write(state.handle(SerialNumber()).response)
    assert loop_bus.get_serial_number(timeout=1.0) == "AB12"


# -- the adapter's state machine -----------------------------------------------------------


def _opened(bitrate_code: int = 6) -> SlcanAdapterState:
    state = SlcanAdapterState()
    assert state.handle(SetBitrate(bitrate_code)).response == OK
    assert state.handle(Open()).response == OK
    return state


def test_transmit_needs_an_open_channel():
    state = SlcanAdapterState()
    frame = CanFrame(0x005, bytes(8))
    assert state.handle(Transmit(frame)).response == ERROR
    assert state.handle(Open()).response == ERROR  # no bitrate yet
    state = _opened()
    assert state.handle(Transmit(frame)).to_bus == frame
    assert state.handle(Transmit(frame)).response == ACK_STANDARD
    ext = CanFrame(0x005, b"", extended=True)
    assert state.handle(Transmit(ext)).response == ACK_EXTENDED
    assert state.handle(Close()).response == OK
    assert state.handle(Transmit(frame)).response == ERROR
    assert state.refused == 1


def test_configuration_only_while_closed():
    state = _opened()
    for command in (SetBitrate(4), SetBtr(0, 0x1C), Timestamps(True), Open()):
        assert state.handle(command).response == ERROR
    assert state.host_bitrate == 500_000 and not state.timestamps


def test_listen_only_refuses_transmit():
    state = SlcanAdapterState()
    state.handle(SetBitrate(6))
    state.handle(Open(listen_only=True))
    assert state.handle(Transmit(CanFrame(5, b""))).response == ERROR
    assert state.frame_to_host(CanFrame(6, b"\x01"), 0) == b"t006101\r"


def test_wrong_bitrate_acks_but_nothing_crosses():
    state = _opened(bitrate_code=4)  # 125 kbit/s on a 500 kbit/s bus
    reply = state.handle(Transmit(CanFrame(5, bytes(8))))
    assert reply.response == ACK_STANDARD and reply.to_bus is None
    assert state.frame_to_host(CanFrame(6, bytes(8)), 0) is None
    flags = state.handle(StatusFlags()).response
    assert flags == f"F{int(StatusFlag.BUS_ERROR | StatusFlag.ERROR_PASSIVE):02X}\r".encode()
    assert state.handle(StatusFlags()).response == b"F00\r"  # reading clears


def test_btr_bitrate_is_treated_as_foreign():
    state = SlcanAdapterState()
    state.handle(SetBtr(0x00, 0x1C))
    assert state.handle(Open()).response == OK
    assert not state.bus_usable


def test_frames_to_host_only_while_open_with_optional_timestamps():
    state = SlcanAdapterState()
    frame = CanFrame(0x006, bytes(range(8)))
    assert state.frame_to_host(frame, 0) is None
    state.handle(Timestamps(True))
    state.handle(SetBitrate(6))
    state.handle(Open())
    assert state.frame_to_host(frame, 1000) == b"t00680001020304050607" + b"03E8\r"


def test_version_serial_and_flags_replies():
    state = SlcanAdapterState()
    assert state.handle(Version()).response == b"V1013\r"
    assert state.handle(SerialNumber()).response == b"NRP01\r"
    assert state.handle(StatusFlags()).response == ERROR  # closed
    assert state.handle(Unknown(b"?", "x")).response == ERROR
    assert state.handle(Empty()).response == OK
    with pytest.raises(ValueError):
        AdapterIdentity(serial_number="TOOLONG")
