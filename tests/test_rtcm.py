"""RTCM 3 framing and CRC-24Q (protocol/rtcm.py), held to pyrtcm, an
independent implementation."""

from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st
from pyrtcm import RTCMReader
from pyrtcm.rtcmhelpers import calc_crc24q

from rowpilot.protocol.rtcm import (
    MAX_FRAME_BYTES,
    RtcmError,
    RtcmFramer,
    build_frame,
    check_frame,
    crc24q,
    message_name,
    message_number,
)

def payload_of(number: int, body: bytes = b"") -> bytes:
    return bytes((number >> 4, (number & 0x0F) << 4)) + body


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=1023))
def test_crc24q_equals_pyrtcm(data: bytes) -> None:
    assert crc24q(data) == calc_crc24q(data)


def test_known_frame_checks_and_pyrtcm_agrees() -> None:
    frame = build_frame(payload_of(1005, bytes(17)))
    assert check_frame(frame) == 1005 == message_number(frame)
    assert RTCMReader.parse(frame).identity == "1005"
    assert message_name(1005) == "Stationary RTK Reference Station ARP" and message_name(1077) == "GPS MSM7"
    assert message_name(4095) == ""


@pytest.mark.parametrize("mutate, why", [
    (lambda f: b"\xd2" + f[1:], "preamble"),
    (lambda f: f[:1] + bytes((f[1] | 0x04,)) + f[2:], "reserved bits"),
    (lambda f: f[:-1] + bytes((f[-1] ^ 1,)), "CRC-24Q"),
    (lambda f: f[:-4] + f[-3:], "length field"),
    (lambda f: f[:4], "shorter than a frame"),
])
def test_bad_frames_are_refused_with_a_reason(mutate, why: str) -> None:
    frame = build_frame(payload_of(1077, bytes(40)))
    with pytest.raises(RtcmError, match=why):
        check_frame(mutate(frame))


def test_payload_too_long_is_refused() -> None:
    with pytest.raises(RtcmError):
        build_frame(bytes(1024))


frames_st = st.lists(
    st.tuples(st.sampled_from([1005, 1006, 1033, 1074, 1077, 1087, 1097, 1127, 1230]), st.binary(max_size=300)),
    min_size=1, max_size=12,
).map(lambda items: [build_frame(payload_of(n, b)) for n, b in items])


@settings(max_examples=200, deadline=None)
@given(frames_st, st.lists(st.binary(max_size=40), min_size=1, max_size=12), st.integers(1, 512))
def test_frames_come_out_whole_and_in_order_through_garbage_and_chunking(frames, junk, chunk) -> None:
    # Garbage between frames, with false preambles in it.
    stream = b"".join(j.replace(b"\xd3", b"\xd3\x00\x05") + f for j, f in zip(junk * len(frames), frames))
    framer = RtcmFramer()
    out = []
    for i in range(0, len(stream), chunk):
        out += framer.feed(stream[i:i + chunk])
        assert framer.buffered_bytes <= len(stream)
    # A random junk run may contain a valid frame by chance only with
    # probability 2^-24 per candidate; every real frame is found, in order.
    assert [f for f in out if f in frames] == frames
    stats = framer.stats
    assert stats.frames == len(out)
    assert sum(stats.by_type.values()) == len(out)


def test_a_bad_crc_drops_one_frame_and_the_next_is_found() -> None:
    a, b = build_frame(payload_of(1005, bytes(17))), build_frame(payload_of(1077, bytes(60)))
    broken = a[:-1] + bytes((a[-1] ^ 0xFF,))
    framer = RtcmFramer()
    assert framer.feed(broken + b) == [b]
    assert framer.stats.bad_crc == 1 and framer.stats.garbage_bytes == len(broken)


def test_buffer_is_bounded_by_one_frame() -> None:
    framer = RtcmFramer()
    framer.feed(b"\xd3\x03\xff" + bytes(500))  # announces 1023 bytes, then stops
    assert framer.buffered_bytes <= MAX_FRAME_BYTES
    framer.feed(bytes(2000))  # the length never confirmed: dropped, no frame invented
    assert framer.buffered_bytes < MAX_FRAME_BYTES and framer.stats.frames == 0
