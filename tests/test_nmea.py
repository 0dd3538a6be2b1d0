"""protocol.nmea: framing, checksums, sentence decoding, epoch assembly.

Hand-read expectations come from the sentence text itself; the golden captures
in tests/data/nmea/ come from pynmeagps' test suite (see README.md there).
"""

from __future__ import annotations

import datetime as dt
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rowpilot.protocol import nmea
from rowpilot.protocol.errors import NmeaError, ProtocolError
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.nmea import (
    DEFAULT_MAX_SENTENCE_BYTES,
    FAST_SENTENCES,
    KNOT_MPS,
    AvrMessage,
    EpochAssembler,
    EpochAssemblerParams,
    EpochPart,
    GgaMessage,
    GgaQuality,
    GsaMessage,
    GstMessage,
    GsvMessage,
    HdgMessage,
    HdtMessage,
    HprMessage,
    NmeaChecksumError,
    NmeaDecoder,
    NmeaFramer,
    NmeaMalformedError,
    NmeaMissingChecksumError,
    NmeaRangeError,
    RmcMessage,
    TrimbleAvrQuality,
    VtgMessage,
    build_sentence,
    decode_sentence,
    nmea_checksum,
)
from rowpilot.sim.gnss_emulator import GnssEmulator, GnssEmulatorParams, TrueAntenna

DATA = Path(__file__).parent / "data" / "nmea"

GGA = "GPGGA,102929.00,5327.04024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,1.0,0031"
RMC = "GPRMC,102929.00,A,5327.04024,N,00214.41560,W,0.273,54.7,070321,1.5,W,R"
VTG = "GPVTG,54.7,T,56.2,M,0.273,N,0.506,K,R"
GST = "GPGST,102929.00,0.006,0.023,0.020,273.6,0.021,0.022,0.030"
HDT = "GPHDT,274.07,T"
AVR = "PTNL,AVR,102929.00,+274.0712,Yaw,-0.0806,Tilt,,,1.204,3,1.4,16"

# UBX NAV-PVT header and an RTCM3 frame start, as a receiver interleaves them.
UBX_BYTES = bytes.fromhex("b5620107 5c00 a0e3b11c e5070a0d 0c1f2b37 24000000 0d0a2400".replace(" ", ""))
RTCM_BYTES = bytes.fromhex("d3001343 50003e1a 2f000000 0000000024 0a0d00ff".replace(" ", ""))


def lines(*bodies: str) -> bytes:
    return b"".join(build_sentence(body) for body in bodies)


def dm_to_deg(text: str, hemisphere: str, degree_digits: int) -> float:
    """Exact (Decimal) degrees of a ddmm.mmmm field: the 'sentence text' truth."""
    value = Decimal(text[:degree_digits]) + Decimal(text[degree_digits:]) / Decimal(60)
    return float(-value if hemisphere in "SW" else value)


# --------------------------------------------------------------------------- #
# Checksums
# --------------------------------------------------------------------------- #


def test_checksum_of_a_known_sentence() -> None:
    # From a u-blox M7 capture (tests/data/nmea/ublox_m7_nmea2.log).
    body = b"GPGGA,102929.00,5327.04024,N,00214.41560,W,1,08,1.16,36.3,M,48.5,M,,"
    assert nmea_checksum(body) == 0x7E
    assert build_sentence(body.decode()) == b"$" + body + b"*7E\r\n"


def test_bad_checksum_is_rejected() -> None:
    with pytest.raises(NmeaChecksumError):
        decode_sentence(b"$GPHDT,274.07,T*04\r\n")


def test_non_hex_checksum_is_a_bad_checksum() -> None:
    with pytest.raises(NmeaChecksumError):
        decode_sentence(b"$GNVTG,,T,,M,0.145,N,0.269,K,A*3)")


def test_missing_checksum_is_rejected() -> None:
    with pytest.raises(NmeaMissingChecksumError):
        decode_sentence(b"$GPHDT,274.07,T\r\n")


def test_lower_case_checksum_is_accepted() -> None:
    upper = b"$GPGGA,102929.00,5327.04024,N,00214.41560,W,1,08,1.16,36.3,M,48.5,M,,*7E"
    lower = upper.replace(b"*7E", b"*7e")
    assert decode_sentence(lower) == decode_sentence(upper)
    assert isinstance(decode_sentence(lower), GgaMessage)


def test_nmea_errors_are_protocol_errors() -> None:
    for cls in (NmeaChecksumError, NmeaMissingChecksumError, NmeaMalformedError, NmeaRangeError):
        assert issubclass(cls, NmeaError) and issubclass(cls, ProtocolError)


# --------------------------------------------------------------------------- #
# Framer edge cases
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("ending", [b"\r\n", b"\n", b"\r", b"\n\r"], ids=["CRLF", "LF", "CR", "LFCR"])
def test_framer_line_endings(ending: bytes) -> None:
    framer = NmeaFramer()
    data = b"$GPHDT,1.0,T*00" + ending + b"$GPHDT,2.0,T*00" + ending
    assert framer.feed(data) == [b"$GPHDT,1.0,T*00", b"$GPHDT,2.0,T*00"]
    assert framer.stats.garbage_bytes == 0
    assert framer.stats.sentences == 2


def test_framer_partial_lines_across_feeds_byte_by_byte() -> None:
    framer = NmeaFramer()
    data = lines(GGA, RMC, VTG)
    out: list[bytes] = []
    for i in range(len(data)):
        out += framer.feed(data[i : i + 1])
    assert out == [build_sentence(b).rstrip(b"\r\n") for b in (GGA, RMC, VTG)]
    assert framer.buffered_bytes == 0


def test_framer_sentence_split_mid_checksum_and_before_lf() -> None:
    framer = NmeaFramer()
    raw = build_sentence(HDT)
    assert framer.feed(raw[:-4]) == []
    assert framer.buffered_bytes == len(raw) - 4
    assert framer.feed(raw[-4:-1]) == [raw[:-2]]  # ends on the CR
    assert framer.feed(raw[-1:]) == []  # the LF is a line end, not garbage
    assert framer.stats.garbage_bytes == 0


def test_framer_skips_ubx_and_rtcm_binary_between_sentences() -> None:
    framer = NmeaFramer()
    data = UBX_BYTES + build_sentence(GGA) + RTCM_BYTES + build_sentence(HDT) + UBX_BYTES
    out = framer.feed(data)
    # The binary contains '$' bytes; what follows them is not printable or
    # ends in a CR/LF, so at worst a junk candidate appears -- never a loss.
    assert build_sentence(GGA).rstrip(b"\r\n") in out
    assert build_sentence(HDT).rstrip(b"\r\n") in out
    decoder = NmeaDecoder()
    messages = decoder.feed(data)
    assert [type(m) for m in messages] == [GgaMessage, HdtMessage]
    assert decoder.stats.garbage_bytes > 0


def test_framer_embedded_nul_aborts_the_sentence() -> None:
    framer = NmeaFramer()
    broken = b"$GPGGA,1029\x0029.00,5327.04024,N*00\r\n"
    assert framer.feed(broken + build_sentence(HDT)) == [build_sentence(HDT).rstrip(b"\r\n")]
    assert framer.stats.garbage_bytes == len(broken) - 2  # CRLF is not garbage


def test_framer_start_delimiter_inside_a_sentence_restarts() -> None:
    framer = NmeaFramer()
    cut = b"$GPGGA,102929.00,53"  # receiver reset mid-line
    assert framer.feed(cut + build_sentence(HDT)) == [build_sentence(HDT).rstrip(b"\r\n")]
    assert framer.stats.garbage_bytes == len(cut)


def test_framer_accepts_encapsulation_sentences() -> None:
    framer = NmeaFramer()
    assert framer.feed(b"!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26\r\n") == [
        b"!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26"
    ]


def test_framer_drops_overlong_line_and_resynchronises() -> None:
    framer = NmeaFramer()
    overlong = b"$PUBX,03," + b"1," * 200 + b"*00\r\n"
    assert len(overlong) > DEFAULT_MAX_SENTENCE_BYTES
    out = framer.feed(overlong + build_sentence(HDT))
    assert out == [build_sentence(HDT).rstrip(b"\r\n")]
    assert framer.stats.overlong == 1
    assert framer.stats.garbage_bytes == len(overlong) - 2


def test_framer_overlong_across_feeds_is_skipped_until_next_start() -> None:
    framer = NmeaFramer(max_sentence_bytes=100)
    assert framer.feed(b"$" + b"A" * 150) == []
    assert framer.stats.overlong == 1
    assert framer.buffered_bytes == 0
    assert framer.feed(b"B" * 50 + b"\r\n" + build_sentence(HDT)) == [build_sentence(HDT).rstrip(b"\r\n")]


def test_framer_longest_allowed_line_passes() -> None:
    framer = NmeaFramer(max_sentence_bytes=100)
    line = b"$" + b"A" * 99
    assert framer.feed(line + b"\r\n") == [line]
    assert framer.feed(line + b"A\r\n") == []
    assert framer.stats.overlong == 1


def test_framer_buffer_is_bounded_on_endless_printable_input() -> None:
    framer = NmeaFramer()
    for _ in range(100):
        framer.feed(b"$" + b"X" * 10_000)
        assert framer.buffered_bytes <= DEFAULT_MAX_SENTENCE_BYTES


def test_framer_rejects_silly_limits() -> None:
    with pytest.raises(ValueError):
        NmeaFramer(max_sentence_bytes=10)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=10))
def test_framer_and_decoder_never_raise_on_arbitrary_bytes(chunks: list[bytes]) -> None:
    framer = NmeaFramer()
    decoder = NmeaDecoder()
    for chunk in chunks:
        for sentence in framer.feed(chunk):
            assert sentence[:1] in (b"$", b"!")
            assert len(sentence) <= DEFAULT_MAX_SENTENCE_BYTES
        decoder.feed(chunk)
        assert framer.buffered_bytes <= DEFAULT_MAX_SENTENCE_BYTES


# --------------------------------------------------------------------------- #
# Property: valid sentences survive garbage and arbitrary chunking
# --------------------------------------------------------------------------- #

_POOL = (GGA, RMC, VTG, GST, HDT, AVR, "GNHPR,074615.00,320.9610,-6.1712,000.0000,4,47,0.00,0999", "HCHDG,98.3,0.0,E,12.6,W")
_ENDINGS = (b"\r\n", b"\n", b"\r", b"\n\r")


@st.composite
def random_gga(draw: st.DrawFn) -> str:
    lat_deg = draw(st.integers(0, 89))
    lat_min = draw(st.integers(0, 5_999_999_999)) / 1e8
    lon_deg = draw(st.integers(0, 179))
    lon_min = draw(st.integers(0, 5_999_999_999)) / 1e8
    ns = draw(st.sampled_from("NS"))
    ew = draw(st.sampled_from("EW"))
    talker = draw(st.sampled_from(["GP", "GN", "GB", "BD", "GL", "GA", "GQ"]))
    quality = draw(st.sampled_from([0, 1, 2, 4, 5, 6]))
    return (
        f"{talker}GGA,123519.{draw(st.integers(0, 99)):02d},{lat_deg:02d}{lat_min:011.8f},{ns},"
        f"{lon_deg:03d}{lon_min:011.8f},{ew},{quality},12,0.9,545.4,M,46.9,M,,"
    )


@settings(max_examples=150, deadline=None)
@given(
    items=st.lists(
        st.tuples(
            st.binary(max_size=40),
            st.one_of(st.sampled_from(_POOL), random_gga()),
            st.sampled_from(_ENDINGS),
        ),
        max_size=12,
    ),
    tail=st.binary(max_size=40),
    cuts=st.lists(st.integers(0, 4000), max_size=20),
)
def test_valid_sentences_come_out_once_in_order_through_garbage_and_chunking(
    items: list[tuple[bytes, str, bytes]], tail: bytes, cuts: list[int]
) -> None:
    stream = b""
    expected = []
    for garbage, body, ending in items:
        sentence = build_sentence(body).rstrip(b"\r\n")
        stream += garbage + sentence + ending
        expected.append(decode_sentence(sentence))
    stream += tail
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    decoder = NmeaDecoder()
    got = []
    for start, end in zip(bounds, bounds[1:]):
        got += decoder.feed(stream[start:end])
    assert got == expected
    assert decoder.stats.decoded == len(expected)


@settings(max_examples=100, deadline=None)
@given(body=random_gga())
def test_gga_lat_lon_match_the_sentence_text_to_1e_9_deg(body: str) -> None:
    message = decode_sentence(build_sentence(body))
    assert isinstance(message, GgaMessage)
    fields = body.split(",")
    assert message.lat_deg == pytest.approx(dm_to_deg(fields[2], fields[3], 2), abs=1e-9)
    assert message.lon_deg == pytest.approx(dm_to_deg(fields[4], fields[5], 3), abs=1e-9)
    assert message.talker == body[:2]


_SUPPORTED = ("GPGGA", "GNRMC", "GPVTG", "GNGST", "GPHDT", "HCHDG", "GNHPR", "PTNL,AVR")
_FIELD_TEXT = st.one_of(
    st.sampled_from(["", "0", "-1", "1.5", "99.99", "N", "S", "E", "W", "A", "V", "T", "M", "K", "nan", "inf", "1e9"]),
    st.sampled_from(["123519.00", "256161.00", "070321", "320321", "5327.04024", "00214.41560", "9999.9", "5360.0"]),
    st.text(alphabet="0123456789.+-ENSWAVTMKabc ", max_size=12),
)


@settings(max_examples=300, deadline=None)
@given(address=st.sampled_from(_SUPPORTED), fields=st.lists(_FIELD_TEXT, max_size=16))
def test_decode_sentence_raises_only_nmea_errors_on_fuzzed_fields(address: str, fields: list[str]) -> None:
    raw = build_sentence(",".join([address, *fields]))
    try:
        decode_sentence(raw)
    except NmeaError:
        pass


# --------------------------------------------------------------------------- #
# Sentence decoding, against hand-read values
# --------------------------------------------------------------------------- #


def test_gga_fields() -> None:
    message = decode_sentence(build_sentence(GGA))
    assert message == GgaMessage(
        talker="GP",
        utc_time=dt.time(10, 29, 29),
        lat_deg=pytest.approx(53 + 27.04024 / 60, abs=1e-9),
        lon_deg=pytest.approx(-(2 + 14.41560 / 60), abs=1e-9),
        quality=GgaQuality.RTK_FIXED,
        sats=12,
        hdop=0.8,
        alt_m=36.3,
        geoid_separation_m=48.5,
        diff_age_s=1.0,
        diff_station="0031",
    )
    assert message.ellipsoid_height_m == pytest.approx(84.8)


def test_gga_southern_eastern_hemispheres_and_fractional_time() -> None:
    message = decode_sentence(build_sentence("GNGGA,000000.25,3354.12345678,S,01826.87654321,E,5,20,0.6,12.0,M,32.1,M,,"))
    assert isinstance(message, GgaMessage)
    assert message.utc_time == dt.time(0, 0, 0, 250000)
    assert message.lat_deg == pytest.approx(dm_to_deg("3354.12345678", "S", 2), abs=1e-9)
    assert message.lon_deg == pytest.approx(dm_to_deg("01826.87654321", "E", 3), abs=1e-9)
    assert message.quality == GgaQuality.RTK_FLOAT


def test_gga_without_fix_has_no_position() -> None:
    message = decode_sentence(b"$GNGGA,,,,,,0,00,99.99,,,,,,*56")
    assert isinstance(message, GgaMessage)
    assert (message.utc_time, message.lat_deg, message.lon_deg, message.quality) == (None, None, None, 0)
    assert message.ellipsoid_height_m is None


@pytest.mark.parametrize("talker", ["GP", "GN", "GB", "BD", "GL", "GA", "GQ", "IN"])
def test_any_talker(talker: str) -> None:
    message = decode_sentence(build_sentence(talker + GGA[2:]))
    assert isinstance(message, GgaMessage) and message.talker == talker


def test_rmc_fields() -> None:
    message = decode_sentence(build_sentence(RMC))
    assert isinstance(message, RmcMessage)
    assert message.valid is True
    assert message.utc_datetime == dt.datetime(2021, 3, 7, 10, 29, 29, tzinfo=dt.timezone.utc)
    assert message.speed_mps == pytest.approx(0.273 * 1852 / 3600)
    assert message.course_deg == 54.7
    assert message.magnetic_variation_deg == -1.5  # west is negative
    assert message.mode == "R"
    assert message.lat_deg == pytest.approx(53 + 27.04024 / 60, abs=1e-9)


def test_rmc_void_status() -> None:
    message = decode_sentence(b"$GNRMC,,V,,,,,,,,,,N,V*37")
    assert isinstance(message, RmcMessage)
    assert message.valid is False and message.utc_datetime is None and message.lat_deg is None


def test_vtg_prefers_kmh_and_falls_back_to_knots() -> None:
    message = decode_sentence(build_sentence(VTG))
    assert message == VtgMessage("GP", 54.7, 56.2, pytest.approx(0.506 / 3.6), "R")
    knots_only = decode_sentence(build_sentence("GPVTG,54.7,T,,M,0.273,N,,K,A"))
    assert isinstance(knots_only, VtgMessage) and knots_only.speed_mps == pytest.approx(0.273 * KNOT_MPS)


def test_gst_fields() -> None:
    message = decode_sentence(build_sentence(GST))
    assert message == GstMessage("GP", dt.time(10, 29, 29), 0.006, 0.023, 0.020, 273.6, 0.021, 0.022, 0.030)


def test_hdt_and_empty_hdt() -> None:
    assert decode_sentence(build_sentence(HDT)) == HdtMessage("GP", 274.07)
    assert decode_sentence(build_sentence("GPHDT,360.0,T")) == HdtMessage("GP", 0.0)
    assert decode_sentence(build_sentence("GPHDT,,T")) is None  # receiver has no heading


def test_hdg_true_heading_only_with_variation() -> None:
    message = decode_sentence(build_sentence("HCHDG,98.3,0.5,E,12.6,W"))
    assert isinstance(message, HdgMessage)
    assert message.sensor_heading_deg == 98.3
    assert message.magnetic_heading_deg == pytest.approx(98.8)
    assert message.true_heading_deg == pytest.approx(98.8 - 12.6)
    no_var = decode_sentence(build_sentence("IIHDG,70.6,,,,W"))
    assert isinstance(no_var, HdgMessage)
    assert no_var.magnetic_heading_deg == 70.6 and no_var.true_heading_deg is None
    wraps = decode_sentence(build_sentence("HCHDG,355.0,,,10.0,E"))
    assert isinstance(wraps, HdgMessage) and wraps.true_heading_deg == pytest.approx(5.0)


def test_ptnl_avr_yaw_tilt_and_yaw_roll_forms() -> None:
    # Both examples from Trimble's PTNL,AVR documentation.
    tilt = decode_sentence(b"$PTNL,AVR,212405.20,+52.1531,Yaw,-0.0806,Tilt,,,12.575,3,1.4,16*39")
    assert tilt == AvrMessage(dt.time(21, 24, 5, 200000), 52.1531, -0.0806, None, 12.575, 3, 4, 1.4, 16)
    roll = decode_sentence(b"$PTNL,AVR,212604.30,+52.1800,Yaw,,,-0.0807,Roll,12.579,3,1.4,16*21")
    assert isinstance(roll, AvrMessage)
    assert (roll.tilt_deg, roll.roll_deg, roll.baseline_m) == (None, -0.0807, 12.579)


@pytest.mark.parametrize(
    "trimble, gga",
    [
        (TrimbleAvrQuality.INVALID, GgaQuality.INVALID),
        (TrimbleAvrQuality.AUTONOMOUS, GgaQuality.GPS),
        (TrimbleAvrQuality.RTK_FLOAT, GgaQuality.RTK_FLOAT),
        (TrimbleAvrQuality.RTK_FIXED, GgaQuality.RTK_FIXED),
        (TrimbleAvrQuality.DGPS, GgaQuality.DGPS),
    ],
)
def test_ptnl_avr_quality_maps_to_gga_scale(trimble: int, gga: int) -> None:
    message = decode_sentence(build_sentence(f"PTNL,AVR,102929.00,+10.0,Yaw,0.0,Tilt,,,1.2,{int(trimble)},1.4,16"))
    assert isinstance(message, AvrMessage)
    assert (message.trimble_quality, message.quality) == (trimble, gga)


def test_ptnl_avr_unknown_quality_is_out_of_range() -> None:
    with pytest.raises(NmeaRangeError):
        decode_sentence(build_sentence("PTNL,AVR,102929.00,+10.0,Yaw,0.0,Tilt,,,1.2,7,1.4,16"))


def test_hpr_fields() -> None:
    message = decode_sentence(b"$GNHPR,074615.00,320.9610,-66.1712,000.0000,4,47,0.00,0999*45")
    assert message == HprMessage("GN", dt.time(7, 46, 15), 320.961, -66.1712, 0.0, 4, 4, 47, 0.0, "0999")


def test_unsupported_sentences_are_none() -> None:
    assert decode_sentence(build_sentence("GPGLL,5327.04024,N,00214.41560,W,102929.00,A,A")) is None
    assert decode_sentence(b"!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26") is None
    # Unicore secondary-antenna variants must not pass for the primary position.
    assert decode_sentence(
        b"$GNGGAH,073346.00,4004.73874301,N,11614.19077585,E,1,28,0.6,64.2831,M,8.4925,M,,*35"
    ) is None
    assert decode_sentence(build_sentence("PTNL,GGK,102939.00,051910,5000.97323841,N,00827.62010742,E,5,09,1.9,EHT150.790,M")) is None


@pytest.mark.parametrize(
    "body",
    [
        "GPGGA,102929.00,9127.04024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # lat 91
        "GPGGA,102929.00,5360.00000,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # 60 minutes
        "GPGGA,102929.00,5327.04024,N,18114.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # lon 181
        "GPGGA,102929.00,5327.04024,N,00214.41560,W,12,12,0.8,36.3,M,48.5,M,,",  # quality 12
        "GPGGA,102929.00,5327.04024,N,00214.41560,W,4,12,-0.8,36.3,M,48.5,M,,",  # hdop < 0
        "GPRMC,102929.00,A,5327.04024,N,00214.41560,W,-0.2,54.7,070321,,,A",  # speed < 0
        "GPVTG,361.0,T,,M,0.273,N,0.506,K,A",  # course 361
        "GPHDT,-1.0,T",
        "GNHPR,074615.00,320.9610,-96.0,000.0000,4,47,0.00,0999",  # pitch -96
    ],
)
def test_out_of_range_values_raise_range_error(body: str) -> None:
    with pytest.raises(NmeaRangeError):
        decode_sentence(build_sentence(body))


@pytest.mark.parametrize(
    "body",
    [
        "GPGGA,1036",  # truncated: no quality
        "GPGGA,256161.00,5327.04024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # hour 25
        "GPGGA,102929.00,5327.0.4024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",
        "GPGGA,102929.00,5327.04024,Q,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # hemisphere Q
        "GPGGA,102929.00,5327.04024,N,,W,4,12,0.8,36.3,M,48.5,M,,",  # lat without lon
        "GPGGA,102929.00,5327.04024,N,00214.41560,W,X,12,0.8,36.3,M,48.5,M,,",
        "GPGGA,102929.00,5327.04024,N,00214.41560,W,4,12,0.8,nan,M,48.5,M,,",
        "GPRMC,102929.00,A,5327.04024,N,00214.41560,W,0.2,54.7,320321,,,A",  # 32 March
        "GPRMC,102929.00,,5327.04024,N,00214.41560,W,0.2,54.7,070321,,,A",  # no status
        "GPRMC,102929.00,A,5327.04024,N,00214.41560,W,0.2,54.7,070321,1.5,,A",  # variation w/o E/W
        "GPHDT,abc,T",
    ],
)
def test_malformed_sentences_raise_malformed_error(body: str) -> None:
    with pytest.raises(NmeaMalformedError):
        decode_sentence(build_sentence(body))


def test_garbage_bytes_in_decode_sentence_are_malformed() -> None:
    with pytest.raises(NmeaMalformedError):
        decode_sentence(b"GPHDT,1.0,T*00")
    with pytest.raises(NmeaMalformedError):
        decode_sentence(b"$GPHDT,1.0\x00,T*00")
    with pytest.raises(NmeaMalformedError):
        decode_sentence(b"")


# --------------------------------------------------------------------------- #
# Decoder statistics
# --------------------------------------------------------------------------- #


def test_decoder_counts_every_failure_class() -> None:
    stream = (
        build_sentence(GGA)
        + b"$GPHDT,274.07,T*04\r\n"  # bad checksum
        + b"$GPHDT,274.07,T\r\n"  # missing checksum
        + build_sentence("GPGLL,,,,,,V,N")  # unknown
        + build_sentence("GPHDT,abc,T")  # malformed
        + build_sentence("GPHDT,400.0,T")  # out of range
        + b"\xb5\x62\x01\x07"  # 4 garbage bytes
        + b"$" + b"Z" * 300 + b"\r\n"  # overlong
        + build_sentence(HDT)
    )
    decoder = NmeaDecoder()
    messages = decoder.feed(stream)
    assert [type(m) for m in messages] == [GgaMessage, HdtMessage]
    stats = decoder.stats
    assert (stats.sentences, stats.decoded) == (7, 2)
    assert (stats.bad_checksum, stats.missing_checksum, stats.unknown) == (1, 1, 1)
    assert (stats.decode_errors, stats.out_of_range, stats.overlong) == (1, 1, 1)
    assert stats.garbage_bytes == 4 + 301


def test_stats_are_a_snapshot() -> None:
    decoder = NmeaDecoder()
    snapshot = decoder.stats
    decoder.feed(build_sentence(HDT))
    assert snapshot.decoded == 0 and decoder.stats.decoded == 1


# --------------------------------------------------------------------------- #
# Golden captures (tests/data/nmea/README.md says where each comes from)
# --------------------------------------------------------------------------- #


def decode_file(name: str) -> tuple[list, NmeaDecoder]:
    decoder = NmeaDecoder()
    return decoder.feed((DATA / name).read_bytes()), decoder


def test_golden_ublox_m7() -> None:
    messages, decoder = decode_file("ublox_m7_nmea2.log")
    gga = next(m for m in messages if isinstance(m, GgaMessage))
    # $GPGGA,102929.00,5327.04024,N,00214.41560,W,1,08,1.16,36.3,M,48.5,M,,*7E
    assert gga.utc_time == dt.time(10, 29, 29)
    assert gga.lat_deg == pytest.approx(dm_to_deg("5327.04024", "N", 2), abs=1e-9)
    assert gga.lon_deg == pytest.approx(dm_to_deg("00214.41560", "W", 3), abs=1e-9)
    assert (gga.quality, gga.sats, gga.hdop, gga.alt_m, gga.geoid_separation_m) == (1, 8, 1.16, 36.3, 48.5)
    rmc = [m for m in messages if isinstance(m, RmcMessage)]
    assert [r.utc_time for r in rmc] == [dt.time(10, 29, 29), dt.time(10, 29, 30)]
    assert rmc[0].utc_date == dt.date(2021, 3, 7) and rmc[0].course_deg is None
    assert rmc[0].speed_mps == pytest.approx(0.273 * KNOT_MPS)
    vtg = next(m for m in messages if isinstance(m, VtgMessage))
    assert vtg.speed_mps == pytest.approx(0.506 / 3.6)
    stats = decoder.stats
    assert (stats.sentences, stats.decoded, stats.unknown, stats.garbage_bytes) == (17, 9, 8, 0)  # GLL, TXT...
    gsa = next(m for m in messages if isinstance(m, GsaMessage))
    assert (gsa.fix_type, gsa.pdop, gsa.hdop, gsa.vdop) == (3, 2.36, 1.16, 2.05)


def test_golden_ublox_nmea4_mixed_sentences() -> None:
    messages, decoder = decode_file("ublox_nmea4.log")
    kinds = [type(m).__name__.removesuffix("Message") for m in messages]
    assert kinds == ["Rmc", "Vtg", "Gns", "Gga"] + ["Gsa"] * 4 + ["Gsv"] * 8 + [
        "Gst", "Zda", "Gbs", "Gsv", "Gga", "Gbs", "Gbs", "Hdt", "Hdg"]
    messages = [m for m in messages if isinstance(m, (RmcMessage, VtgMessage, GgaMessage, GstMessage, HdtMessage,
                                                         HdgMessage))]
    gst = messages[3]
    assert gst == GstMessage("GN", dt.time(10, 36, 7), 38.0, 60.0, 38.0, 89.0, 15.0, 24.0, 31.0)
    assert messages[4].talker == "IN"  # INS talker, same sentence
    assert messages[5] == HdtMessage("GP", 274.07)
    assert messages[6] == HdgMessage("II", 70.6, None, None)
    # $PUBX,03 (satellite table, ~470 bytes) exceeds the framer limit.
    assert decoder.stats.overlong == 1 and decoder.stats.bad_checksum == 0


def test_golden_ublox_startup_without_fix() -> None:
    messages, _ = decode_file("ublox_nofix_startup.log")
    rmc, vtg, gga = messages[:3]
    assert isinstance(rmc, RmcMessage) and not rmc.valid and rmc.mode == "N"
    assert isinstance(vtg, VtgMessage) and vtg.speed_mps is None
    assert isinstance(gga, GgaMessage) and gga.quality == GgaQuality.INVALID and gga.hdop == 99.99
    assembler = EpochAssembler()
    assert [e for i, m in enumerate(messages) for e in assembler.feed(m, float(i))] == []
    assert assembler.stats.untimed_dropped == 2  # RMC and GGA carry no time yet


def test_golden_trimble_avr() -> None:
    messages, decoder = decode_file("trimble_nmea.log")
    assert [type(m) for m in messages] == [AvrMessage, AvrMessage]
    first = messages[0]
    assert (first.yaw_deg, first.tilt_deg, first.baseline_m, first.pdop, first.sats) == (52.1531, -0.0806, 12.575, 1.4, 16)
    assert (first.trimble_quality, first.quality) == (TrimbleAvrQuality.RTK_FIXED, GgaQuality.RTK_FIXED)
    assert decoder.stats.unknown == 19  # the other PTNL/PASHR/... sentences


def test_golden_unicore_hpr_and_secondary_antenna_sentences() -> None:
    messages, decoder = decode_file("unicore_nmea.log")
    assert messages == [HprMessage("GN", dt.time(7, 46, 15), 320.961, -66.1712, 0.0, 4, 4, 47, 0.0, "0999")]
    assert decoder.stats.unknown == 60  # GGAH, RMCH, GSVH, HPR2, THS2...


def test_golden_unicore_um981() -> None:
    messages, decoder = decode_file("unicore_um981.log")
    first = messages[0]
    # $GNGGA,130058.00,5327.03598945,N,00214.41467156,W,1,08,7.5,36.3017,M,51.6775,M,,*5B
    assert isinstance(first, GgaMessage)
    assert first.lat_deg == pytest.approx(dm_to_deg("5327.03598945", "N", 2), abs=1e-9)
    assert first.lon_deg == pytest.approx(dm_to_deg("00214.41467156", "W", 3), abs=1e-9)
    assert (first.sats, first.hdop, first.alt_m, first.geoid_separation_m) == (8, 7.5, 36.3017, 51.6775)
    rmc = messages[1]
    assert isinstance(rmc, RmcMessage)
    assert rmc.utc_datetime == dt.datetime(2026, 2, 24, 13, 0, 58, tzinfo=dt.timezone.utc)
    assert (rmc.course_deg, rmc.magnetic_variation_deg) == (125.7, -0.2)
    assert decoder.stats.unknown == 2  # GLL


def test_golden_bad_checksum_capture() -> None:
    messages, decoder = decode_file("ublox_badck.log")
    assert [type(m) for m in messages] == [RmcMessage, GgaMessage] + [GsaMessage] * 4 + [GsvMessage]
    assert decoder.stats.bad_checksum == 1  # "$GNVTG,...*3)"


def test_golden_epoch_from_ublox_m7() -> None:
    messages, _ = decode_file("ublox_m7_nmea2.log")
    assembler = EpochAssembler()
    epochs = [e for i, m in enumerate(messages) for e in assembler.feed(m, 1000.0 + 0.01 * i)]
    assert len(epochs) == 1  # RMC, VTG, GGA of 10:29:29 emitted on the GGA
    epoch = epochs[0]
    assert epoch.utc_time == dt.time(10, 29, 29) and epoch.utc_date == dt.date(2021, 3, 7)
    assert epoch.stamp == 1000.0 and epoch.complete
    assert epoch.speed_mps == pytest.approx(0.273 * KNOT_MPS)  # RMC wins over VTG


# --------------------------------------------------------------------------- #
# Epoch assembly
# --------------------------------------------------------------------------- #


def msg(body: str):
    message = decode_sentence(build_sentence(body))
    assert message is not None
    return message


def at(hhmmss: str, body: str) -> str:
    """Rewrite the UTC time field of a timed sentence body."""
    parts = body.split(",")
    index = 2 if body.startswith("PTNL") else 1
    parts[index] = hhmmss
    return ",".join(parts)


def feed_all(assembler: EpochAssembler, timed: list[tuple[float, object]]) -> list:
    return [e for t, m in timed for e in assembler.feed(m, t)]


def tod(base: str, step_s: float) -> str:
    """hhmmss.ss of ``base`` (hhmmss.ss) plus ``step_s`` seconds."""
    t = dt.datetime.combine(dt.date(2021, 3, 7), dt.datetime.strptime(base, "%H%M%S.%f").time())
    t += dt.timedelta(seconds=step_s)
    return t.strftime("%H%M%S.") + f"{t.microsecond // 10000:02d}"


def bursts(bodies: list[str], n: int, period_s: float = 0.1, spacing_s: float = 0.005, t0: float = 10.0,
           k0: int = 0):
    """``n`` epochs of ``bodies`` (times rewritten per epoch: epoch k at 10:29:29 + k
    periods, received from ``t0`` on), as (stamp, message)."""
    out = []
    for k in range(k0, k0 + n):
        hhmmss = tod("102929.00", k * period_s)
        for i, body in enumerate(bodies):
            timed = not body[2:5] in ("VTG", "HDT", "THS", "GSA", "GSV")
            out.append((t0 + (k - k0) * period_s + i * spacing_s, msg(at(hhmmss, body) if timed else body)))
    return out


def test_first_epoch_waits_for_the_line_to_fall_silent() -> None:
    assembler = EpochAssembler()
    assert feed_all(assembler, [(10.00, msg(RMC)), (10.01, msg(VTG)), (10.02, msg(GGA)), (10.03, msg(GST))]) == []
    assert assembler.poll(10.03 + assembler.idle_limit_s() - 0.001) == []
    (epoch,) = assembler.poll(10.03 + assembler.idle_limit_s())
    assert epoch.stamp == 10.00 and epoch.closed_by == "idle"
    assert epoch.quality == GgaQuality.RTK_FIXED and epoch.sats == 12
    assert epoch.lat_deg == pytest.approx(53 + 27.04024 / 60, abs=1e-9)
    assert epoch.course_deg == 54.7 and epoch.ellipsoid_height_m == pytest.approx(84.8)
    assert (epoch.sigma_lat_m, epoch.sigma_lon_m, epoch.sigma_alt_m) == (0.021, 0.022, 0.030)
    assert epoch.sentences == ("GPRMC", "GPVTG", "GPGGA", "GPGST")


def test_learned_last_sentence_emits_at_once() -> None:
    assembler = EpochAssembler()
    timed = bursts([RMC, VTG, GGA, GST], 5)
    epochs = feed_all(assembler, timed[:16])  # four epochs fed, three closed by the silence after them
    assert [e.closed_by for e in epochs] == ["idle", "idle", "idle", "complete"]
    assert assembler.learned.last == "GPGST" and assembler.learned.first == "GPRMC"
    assert assembler.period_s == pytest.approx(0.1)
    (epoch,) = feed_all(assembler, timed[16:])
    assert epoch.stamp == timed[16][0] and epoch.complete and epoch.sigma_lat_m == 0.021


def test_sentence_after_an_early_emission_is_late_and_unlearns_the_last() -> None:
    assembler = EpochAssembler()
    epochs = feed_all(assembler, bursts([RMC, VTG, GGA], 4))
    assert epochs[-1].closed_by == "complete"
    assert assembler.feed(msg(at(tod("102929.00", 0.3), GST)), 10.32) == []  # GST now follows the GGA
    assert assembler.stats.late == 1 and assembler.learned.last is None
    more = feed_all(assembler, bursts([RMC, VTG, GGA, GST], 2, t0=10.4, k0=4))
    more += assembler.poll(11.0)
    assert [e.sigma_lat_m for e in more] == [0.021, 0.021]  # waited for the GST again


def test_gga_first_then_velocity() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(GGA), 5.0) == []
    assert assembler.feed(msg(VTG), 5.01) == []  # untimed VTG joins the open epoch
    (epoch,) = assembler.poll(6.0)
    assert epoch.speed_mps == pytest.approx(0.506 / 3.6) and epoch.course_deg == 54.7


def test_required_parts_emit_at_once() -> None:
    params = EpochAssemblerParams(
        required=frozenset({EpochPart.POSITION, EpochPart.VELOCITY, EpochPart.ACCURACY, EpochPart.HEADING})
    )
    assembler = EpochAssembler(params)
    assert feed_all(assembler, [(1.0, msg(RMC)), (1.01, msg(GGA)), (1.02, msg(GST))]) == []
    (epoch,) = assembler.feed(msg(HDT), 1.03)
    assert (epoch.sigma_lat_m, epoch.sigma_lon_m, epoch.sigma_alt_m) == (0.021, 0.022, 0.030)
    assert epoch.heading_deg == 274.07 and epoch.heading_quality is None and epoch.closed_by == "complete"


def test_hemisphere_order_hdt_before_gga_joins_its_epoch() -> None:
    assembler = EpochAssembler()
    epochs = feed_all(assembler, bursts(["GPHDT,275.00,T", GGA, VTG, RMC, GST], 5))
    epochs += assembler.poll(20.0)
    assert len(epochs) == 5 and all(e.heading_deg == 275.0 for e in epochs)
    assert [e.stamp for e in epochs] == [pytest.approx(10.0 + 0.1 * k) for k in range(5)]  # stamped by the HDT
    assert assembler.learned.first == "GPHDT" and assembler.stats.late == 0


def test_saturated_line_keeps_a_trailing_vtg_in_its_epoch() -> None:
    # 9600 baud, 10 Hz, bursts back to back: no silence between epochs.
    assembler = EpochAssembler(EpochAssemblerParams(baud=9600))
    epochs = feed_all(assembler, bursts([RMC, GGA, GST, VTG], 6, spacing_s=0.025))
    epochs += assembler.poll(20.0)
    assert len(epochs) == 6 and all(e.sentences == ("GPRMC", "GPGGA", "GPGST", "GPVTG") for e in epochs)
    assert [e.closed_by for e in epochs] == ["next"] * 3 + ["complete"] * 3 and assembler.stats.late == 0


def test_heading_from_avr_carries_its_quality() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(GGA), 2.0) == []
    assert assembler.feed(msg(AVR), 2.01) == []
    (epoch,) = assembler.poll(3.0)
    assert epoch.heading_deg == pytest.approx(274.0712) and epoch.heading_quality == GgaQuality.RTK_FIXED
    assert epoch.heading_source == "AVR"


def test_gga_alone_is_emitted_when_the_next_epoch_starts() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(GGA), 1.0) == []
    (epoch,) = assembler.feed(msg(at("102929.10", GGA)), 1.02)
    assert epoch.utc_time == dt.time(10, 29, 29) and epoch.closed_by == "next" and epoch.speed_mps is None


def test_learned_epoch_missing_its_last_sentence_closes_after_a_period() -> None:
    assembler = EpochAssembler()
    feed_all(assembler, bursts([RMC, GGA, GST], 4))
    assert assembler.learned.last == "GPGST"
    assert feed_all(assembler, bursts([RMC, GGA], 1, t0=10.4, k0=4)) == []  # no GST this time
    assert assembler.poll(10.4 + assembler.idle_limit_s() + 0.001) == []  # does not close before the usual last
    (epoch,) = assembler.poll(10.4 + assembler.max_wait_s() + 1e-6)
    assert epoch.closed_by == "timeout" and not epoch.complete and epoch.sigma_lat_m is None
    assert assembler.stats.incomplete == 1


def test_epoch_without_position_is_dropped() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(RMC), 1.0) == []
    assert assembler.feed(msg(at("102930.00", RMC)), 2.0) == []
    assert assembler.stats.dropped_no_position == 1


def test_repeated_untimed_sentence_starts_the_next_epoch() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(GGA), 1.0) == []
    assert assembler.feed(msg(VTG), 1.01) == []
    (epoch,) = assembler.feed(msg("GPVTG,60.0,T,,M,1.0,N,1.852,K,A"), 1.02)  # next burst's VTG
    assert epoch.course_deg == 54.7 and epoch.closed_by == "next"
    assert assembler.feed(msg(at("102929.10", GGA)), 1.03) == []
    (epoch2,) = assembler.poll(2.0)
    assert epoch2.course_deg == 60.0  # the VTG opened the next epoch


def test_untimed_sentences_nobody_claims_expire_with_the_burst() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg(VTG), 1.0) == []
    assert assembler.feed(msg(GGA), 1.2) == []  # the VTG belonged to no epoch
    (epoch,) = assembler.poll(1.3)
    assert epoch.speed_mps is None


def test_invalid_rmc_gives_no_velocity_but_vtg_still_can() -> None:
    assembler = EpochAssembler()
    void = "GPRMC,102929.00,V,5327.04024,N,00214.41560,W,,,070321,,,N"
    assert assembler.feed(msg(void), 1.0) == []
    assert assembler.feed(msg(GGA), 1.01) == []
    (epoch,) = assembler.poll(2.0)
    assert epoch.speed_mps is None and epoch.course_deg is None


def test_assembler_params_are_validated() -> None:
    with pytest.raises(ValueError):
        EpochAssemblerParams(required=frozenset({EpochPart.VELOCITY}))
    with pytest.raises(ValueError):
        EpochAssemblerParams(baud=0)
    with pytest.raises(ValueError):
        EpochAssemblerParams(initial_period_s=0.0)


def test_idle_limit_follows_the_baud_rate() -> None:
    slow = EpochAssembler(EpochAssemblerParams(baud=4800, read_latency_s=0.0)).idle_limit_s()
    fast = EpochAssembler(EpochAssemblerParams(baud=115200, read_latency_s=0.0)).idle_limit_s()
    assert slow == pytest.approx(1.5 * 82 / 480) and fast == pytest.approx(1.5 * 82 / 11520)


def test_hdg_is_not_part_of_an_epoch() -> None:
    assembler = EpochAssembler()
    assert assembler.feed(msg("HCHDG,98.3,,,12.6,W"), 1.0) == []
    assert assembler.poll(5.0) == []


# --------------------------------------------------------------------------- #
# Fast path (GGA, RMC, VTG, GST, HDT without pynmeagps) against pynmeagps
# --------------------------------------------------------------------------- #
# decode_sentence(raw, fast=False) is the pynmeagps path, the reference: the
# fast path must give exactly the same message (same repr: same types, same
# float bits, -0.0 included) or raise the same exception class.


def outcome(raw: bytes, *, fast: bool) -> tuple[str, object]:
    try:
        message = decode_sentence(raw, fast=fast)
    except NmeaError as err:
        return "raises", type(err)
    return "returns", repr(message)


def assert_paths_agree(raw: bytes) -> tuple[str, object]:
    reference = outcome(raw, fast=False)
    assert outcome(raw, fast=True) == reference, raw
    return reference


_TALKERS = st.one_of(
    st.sampled_from(["GP", "GN", "GA", "GB", "BD", "GL", "GQ", "GI", "IN", "HE", "II", "QZ"]),
    st.text(alphabet="ABCDEFGHIJKLMNOQRSTUVWXYZ", min_size=2, max_size=2),  # 'P' opens proprietary addresses
)
_BAD_TALKERS = st.sampled_from(["PA", "PG", "P", "G", "GPS", "gp", "G1", ""])


def _decimal(draw: st.DrawFn, lo: int, hi: int, max_decimals: int = 6) -> str:
    """A number in [lo, hi] printed with 0..max_decimals decimals (and maybe a sign)."""
    decimals = draw(st.integers(0, max_decimals))
    value = draw(st.integers(lo * 10**decimals, hi * 10**decimals)) / 10**decimals
    text = f"{value:.{decimals}f}"
    return "+" + text if value >= 0 and draw(st.booleans()) and draw(st.booleans()) else text


@st.composite
def _number(draw: st.DrawFn, lo: int, hi: int) -> str:
    return _decimal(draw, lo, hi)


@st.composite
def _time_text(draw: st.DrawFn) -> str:
    hhmmss = f"{draw(st.integers(0, 23)):02d}{draw(st.integers(0, 59)):02d}{draw(st.integers(0, 59)):02d}"
    decimals = draw(st.integers(0, 6))
    return hhmmss if decimals == 0 else hhmmss + "." + "".join(draw(st.lists(st.sampled_from("0123456789"), min_size=decimals, max_size=decimals)))


@st.composite
def _date_text(draw: st.DrawFn) -> str:
    return f"{draw(st.integers(1, 28)):02d}{draw(st.integers(1, 12)):02d}{draw(st.integers(0, 99)):02d}"


@st.composite
def _dm_text(draw: st.DrawFn, degree_digits: int, max_deg: int) -> str:
    degrees = draw(st.integers(0, max_deg - 1))
    decimals = draw(st.integers(0, 10))
    minutes = draw(st.integers(0, 60 * 10**decimals - 1)) / 10**decimals
    if decimals == 0:
        return f"{degrees:0{degree_digits}d}{int(minutes):02d}."  # "ddmm." has the '.' NMEA needs
    return f"{degrees:0{degree_digits}d}{minutes:0{3 + decimals}.{decimals}f}"


# Subtle breakage, field by field: what a flaky link, a firmware quirk or a
# sloppy simulator really produces.
_BROKEN_NUMBERS = ("-", ".", "1.2.3", " ", " 1.5", "1.5 ", "nan", "-inf", "1e3", "1_0", "0x1A", "abc", "-0", "-0.0", "+", "1e400")
_BROKEN_NUMBER = st.sampled_from(_BROKEN_NUMBERS)
_BROKEN_INT = st.sampled_from(["1.0", "-1", "+3", " 7", "7 ", "x", "1e2", "99999", "0x4", "1_2", "", "3a"])
_BROKEN_TIME = st.sampled_from([
    "1235.19", "12351.5", "123519.", "123519.1234567", "240000", "236000.00", "235960.00", "235961", "12:35:19",
    " 123519.00", "123519.00 ", "1235190", "12351", "0", "-23519.00", "123519.0a", "123519,00", "000000.000000",
])
_BROKEN_DATE = st.sampled_from(["1194", "10394", " 10394", "320321", "310299", "290201", "290200", "000000", "001299",
                                "011399", "0703211", "07032", "07-03-21", "070321 ", "691231", "680101"])
_BROKEN_LAT = st.sampled_from(["05327.04024", "327.04024", "5327", "5360.0", "9000.000", "9100.0", "5327.0.4", "-5327.04",
                               " 5327.04024", "5327.04024 ", "53 27.04", "5327.", "53.2704", "ab27.04", "5327.04e1"])
_BROKEN_LON = st.sampled_from(["00214.41560", "214.41560", "0214.41560", "000214.4156", "18000.0", "18100.0", "17960.0",
                               "-0214.41467156", " 00214.4", "00214.", "0021441560", "00214.4x"])
_BROKEN_CHAR = st.sampled_from(["", " ", "a", "n", "s", "AA", "X", "1", " S", "W ", "Q", "r"])


def _lat() -> st.SearchStrategy[str]:
    return _dm_text(2, 90)


def _lon() -> st.SearchStrategy[str]:
    return _dm_text(3, 180)


def _empty_or(strategy: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    return st.one_of(strategy, strategy, strategy, st.just(""))


# sentence -> (valid field strategies, broken field strategies), in payload order.
_FIELDS = {
    "GGA": (
        [_empty_or(_time_text()), _lat(), st.sampled_from("NS"), _lon(), st.sampled_from("EW"),
         st.sampled_from(["0", "1", "2", "4", "5", "6", "9"]), _empty_or(st.integers(0, 40).map(lambda n: f"{n:02d}")),
         _empty_or(_number(0, 99)), _empty_or(_number(-999, 9000)), st.just("M"), _empty_or(_number(-199, 199)),
         st.just("M"), _empty_or(_number(0, 99)), _empty_or(st.integers(0, 4095).map(lambda n: f"{n:04d}"))],
        [_BROKEN_TIME, _BROKEN_LAT, _BROKEN_CHAR, _BROKEN_LON, _BROKEN_CHAR, st.sampled_from(["", "10", "-1", "4.0", "R"]),
         _BROKEN_INT, _BROKEN_NUMBER, st.sampled_from(["-1000.1", "100000.5", *_BROKEN_NUMBERS]),
         _BROKEN_CHAR, st.sampled_from(["200.5", "-201", *_BROKEN_NUMBERS]), _BROKEN_CHAR,
         st.sampled_from(["-1.0", *_BROKEN_NUMBERS]), st.sampled_from(["AB", "0031x", " 12", "-5", "1.0"])],
    ),
    "RMC": (
        [_empty_or(_time_text()), st.sampled_from("AV"), _lat(), st.sampled_from("NS"), _lon(), st.sampled_from("EW"),
         _empty_or(_number(0, 999)), _empty_or(_number(0, 360)), _empty_or(_date_text()), _empty_or(_number(0, 180)),
         st.sampled_from("EW"), _empty_or(st.sampled_from("ADEFMNPRS")), _empty_or(st.sampled_from("SCUV"))],
        [_BROKEN_TIME, _BROKEN_CHAR, _BROKEN_LAT, _BROKEN_CHAR, _BROKEN_LON, _BROKEN_CHAR,
         st.sampled_from(["-0.5", *_BROKEN_NUMBERS]), st.sampled_from(["360.01", "-1", *_BROKEN_NUMBERS]),
         _BROKEN_DATE, st.sampled_from(["180.5", "-2.0", *_BROKEN_NUMBERS]), _BROKEN_CHAR, _BROKEN_CHAR,
         _BROKEN_CHAR],
    ),
    "VTG": (
        [_empty_or(_number(0, 360)), st.just("T"), _empty_or(_number(0, 360)), st.just("M"), _empty_or(_number(0, 999)),
         st.just("N"), _empty_or(_number(0, 999)), st.just("K"), _empty_or(st.sampled_from("ADEFMNPRS"))],
        [st.sampled_from(["360.5", "-0.1", *_BROKEN_NUMBERS]), _BROKEN_CHAR, _BROKEN_NUMBER, _BROKEN_CHAR,
         st.sampled_from(["-1", *_BROKEN_NUMBERS]), _BROKEN_CHAR, _BROKEN_NUMBER, _BROKEN_CHAR, _BROKEN_CHAR],
    ),
    "GST": (
        [_empty_or(_time_text()), *[_empty_or(_number(0, 999)) for _ in range(3)], _empty_or(_number(0, 360)),
         *[_empty_or(_number(0, 999)) for _ in range(3)]],
        [_BROKEN_TIME, *[st.sampled_from(["-0.001", *_BROKEN_NUMBERS]) for _ in range(3)],
         st.sampled_from(["361", *_BROKEN_NUMBERS]), *[_BROKEN_NUMBER for _ in range(3)]],
    ),
    "HDT": (
        [_number(0, 360), st.just("T")],
        [st.sampled_from(["", "360.001", "-0.5", *_BROKEN_NUMBERS]), _BROKEN_CHAR],
    ),
}


@st.composite
def _sentence(draw: st.DrawFn, *, broken: bool) -> bytes:
    sentence = draw(st.sampled_from(sorted(_FIELDS)))
    valid, bad = _FIELDS[sentence]
    count = len(valid)
    spoiled = draw(st.sets(st.integers(0, count - 1), min_size=1, max_size=3)) if broken else set()
    fields = [draw(bad[i] if i in spoiled else valid[i]) for i in range(count)]
    if sentence in ("GGA", "RMC") and not broken and draw(st.booleans()):
        lat_index = 1 if sentence == "GGA" else 2
        fields[lat_index : lat_index + 4] = ["", "", "", ""]  # no fix yet
    if broken and draw(st.booleans()):
        # Older NMEA versions stop early; some firmware appends fields.
        extra = draw(st.lists(st.sampled_from(["", "A", "1.0", "x"]), max_size=3))
        fields = fields[: draw(st.integers(0, count))] if draw(st.booleans()) else fields + extra
    talker = draw(st.one_of(_TALKERS, _BAD_TALKERS) if broken else _TALKERS)
    body = ",".join([talker + sentence, *fields])
    line = build_sentence(body).rstrip(b"\r\n")
    if draw(st.booleans()):
        line = line[:-2] + line[-2:].lower()  # lower-case checksum hex
    return line + draw(st.sampled_from([b"", b"\r\n", b"\n"]))


@settings(max_examples=200, deadline=None)
@given(raw=_sentence(broken=False))
def test_fast_path_equals_pynmeagps_on_valid_sentences(raw: bytes) -> None:
    kind, value = assert_paths_agree(raw)
    # The generator's "valid" is NMEA-valid: both paths decode it.
    assert kind == "returns" and value != "None", raw


@settings(max_examples=400, deadline=None)
@given(raw=_sentence(broken=True))
def test_fast_path_equals_pynmeagps_on_subtly_malformed_sentences(raw: bytes) -> None:
    assert_paths_agree(raw)


@settings(max_examples=150, deadline=None)
@given(address=st.sampled_from(["GPGGA", "GNRMC", "GPVTG", "GNGST", "GPHDT"]), fields=st.lists(_FIELD_TEXT, max_size=16))
def test_fast_path_equals_pynmeagps_on_fuzzed_fields(address: str, fields: list[str]) -> None:
    assert_paths_agree(build_sentence(",".join([address, *fields])))


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("*.log")))
def test_golden_captures_decode_identically_on_both_paths(name: str) -> None:
    sentences = NmeaFramer().feed((DATA / name).read_bytes())
    outcomes = [assert_paths_agree(s) for s in sentences]
    assert len(outcomes) == len(sentences) > 0


def test_golden_captures_exercise_every_fast_sentence() -> None:
    seen = set()
    for path in DATA.glob("*.log"):
        for sentence in NmeaFramer().feed(path.read_bytes()):
            message = outcome(sentence, fast=True)
            if message[0] == "returns" and message[1] != "None":
                seen.add(sentence[3:6].decode())
    assert set(FAST_SENTENCES) <= seen


def test_emulator_stream_decodes_identically_on_both_paths() -> None:
    emulator = GnssEmulator(GnssEmulatorParams(), LocalFrame(-33.9, 18.4, 50.0), np.random.default_rng(7))
    data = b"".join(emulator.epoch(1_765_000_000.0 + i * 0.1, TrueAntenna(i * 0.5, -i * 0.3, 0.0, 0.55, 120.0, 121.0))
                    for i in range(40))
    sentences = NmeaFramer().feed(data)
    assert {s[3:6] for s in sentences} == {b"GGA", b"RMC", b"VTG", b"GST", b"HDT"}
    assert all(assert_paths_agree(s)[0] == "returns" for s in sentences)


def test_fast_path_view_has_pynmeagps_field_names_and_values() -> None:
    # White box: the view the per-sentence decoders read is pynmeagps' own,
    # name for name (lat/lon unsigned: _coordinate applies the hemisphere).
    assert set(nmea._FAST_LAYOUTS) == set(FAST_SENTENCES)
    for body in (GGA, RMC, VTG, GST, HDT, "GNGGA,,,,,,0,00,99.99,,,,,,", "GPRMC,102929.00,A"):
        raw = build_sentence(body)
        what = body[:5]
        fast = nmea._fields_fast(nmea._strip_and_verify(raw), nmea._FAST_LAYOUTS[body[2:5]], what)
        reference = nmea._fields_pynmeagps(raw, what)
        assert fast.raw == reference.raw
        assert list(fast.values) == list(reference.values)
        for name, value in reference.values.items():
            expected = abs(value) if name in ("lat", "lon") and isinstance(value, float) else value
            assert fast.values[name] == expected and type(fast.values[name]) is type(expected), name


def test_decoder_uses_the_fast_path_and_agrees_with_the_reference() -> None:
    stream = lines(GGA, RMC, VTG, GST, HDT, AVR, "HCHDG,98.3,0.0,E,12.6,W")
    assert NmeaDecoder().feed(stream) == [decode_sentence(s, fast=False) for s in NmeaFramer().feed(stream)]


# Where pynmeagps alone is too lenient, both paths now refuse (or fix) alike.


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "pynmeagps"])
@pytest.mark.parametrize(
    "body",
    [
        "GPGGA,1235.19,5327.04024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,",  # strptime: 12:03:05.19
        "GPGST,12351.5,0.006,0.023,0.020,273.6,0.021,0.022,0.030",  # strptime: 12:35:01.5
        "GPRMC,102929.00,A,5327.04024,N,00214.41560,W,0.2,54.7,1194,,,A",  # strptime: 1994-01-01
        "GPHDT,12*3.4,T",  # pynmeagps cuts at the first '*' and reads heading 12
    ],
)
def test_lenient_pynmeagps_readings_are_malformed(body: str, fast: bool) -> None:
    with pytest.raises(NmeaMalformedError):
        decode_sentence(build_sentence(body), fast=fast)


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "pynmeagps"])
def test_blank_padded_hemisphere_keeps_its_sign(fast: bool) -> None:
    # pynmeagps compares " S" with "S" and would put this fix in the north.
    message = decode_sentence(build_sentence("GPGGA,102929.00,5327.04024, S,00214.41560,W ,4,12,0.8,36.3,M,48.5,M,,"), fast=fast)
    assert isinstance(message, GgaMessage)
    assert message.lat_deg == pytest.approx(-dm_to_deg("5327.04024", "N", 2), abs=1e-9)
    assert message.lon_deg == pytest.approx(dm_to_deg("00214.41560", "W", 3), abs=1e-9)


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "pynmeagps"])
def test_time_and_date_edge_values(fast: bool) -> None:
    gst = decode_sentence(build_sentence("GPGST,235959.999999,0.1,0.1,0.1,0.0,0.1,0.1,0.1"), fast=fast)
    assert isinstance(gst, GstMessage) and gst.utc_time == dt.time(23, 59, 59, 999999)
    rmc = decode_sentence(build_sentence("GPRMC,000000,A,5327.04024,N,00214.41560,W,0.2,54.7,290200,,,A"), fast=fast)
    assert isinstance(rmc, RmcMessage) and (rmc.utc_time, rmc.utc_date) == (dt.time(0, 0), dt.date(2000, 2, 29))
    old = decode_sentence(build_sentence("GPRMC,000000,A,5327.04024,N,00214.41560,W,0.2,54.7,311269,,,A"), fast=fast)
    assert isinstance(old, RmcMessage) and old.utc_date == dt.date(1969, 12, 31)  # strptime's %y pivot
    for time_text, date_text in (("240000.00", "070321"), ("235960", "070321"), ("102929", "290201")):
        body = f"GPRMC,{time_text},A,5327.04024,N,00214.41560,W,0.2,54.7,{date_text},,,A"
        with pytest.raises(NmeaMalformedError):
            decode_sentence(build_sentence(body), fast=fast)


def test_epoch_waiting_for_its_gga_survives_a_late_read():
    """A read delayed past the timeouts (loaded machine) must not drop the epoch."""
    dec = NmeaDecoder()
    asm = EpochAssembler()
    rmc = build_sentence("GNRMC,120000.00,A,4000.00000,N,01600.00000,E,1.0,90.0,131226,,,R,V")
    gga = build_sentence("GNGGA,120000.00,4000.00000,N,01600.00000,E,4,12,0.7,50.0,M,0.0,M,1.0,0001")
    out = []
    for message in dec.feed(rmc):
        out += asm.feed(message, 100.0)
    out += asm.poll(102.0)  # the GGA is 2 s late
    assert out == []
    for message in dec.feed(gga):
        out += asm.feed(message, 102.01)
    out += asm.poll(103.0)
    assert len(out) == 1 and out[0].quality == 4 and out[0].speed_mps is not None
