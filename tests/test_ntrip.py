"""``rowpilot ntrip`` (services/ntrip): the pure core (requests, responses,
chunked decoding, sourcetable, nearest stream, backoff, GGA) and the client
against the caster emulator (sim/ntrip_caster.py) on loopback: revisions 1 and
2 deliver byte-identical frames and upload GGA, wrong password, missing
mountpoint, stall and caster down, nearest mountpoint."""

from __future__ import annotations

import asyncio
import base64
import time

import msgspec
import pytest
from pyrtcm import RTCMReader

from rowpilot.protocol import messages as m
from rowpilot.protocol.keys import KeySpace, Signal
from rowpilot.protocol.nmea import GgaMessage, decode_sentence
from rowpilot.protocol.rtcm import check_frame
from rowpilot.services.ntrip import main as ntrip_main
from rowpilot.services.ntrip.core import (
    Backoff,
    ChunkDecoder,
    NtripError,
    NtripParams,
    ResponseParser,
    build_request,
    classify,
    gga_from_fix,
    nearest_stream,
    parse_sourcetable,
    split_caster,
)
from rowpilot.services.runtime.bus import FakeBus
from rowpilot.services.runtime.config import default_vehicle_config, replace_section
from rowpilot.services.runtime.service import serve
from rowpilot.sim.ntrip_caster import CasterEmulator, Mountpoint
from rowpilot.sim.rtcm_source import BaseStation
from support.ntrip_client import FIX, frames_of, published, run_client



def params(**changes) -> NtripParams:
    cfg = default_vehicle_config("nt")
    n = replace_section(cfg.ntrip, **{"caster": "127.0.0.1:2101", "mountpoint": "FARM", **changes})
    return NtripParams.from_config(n)


# -- the pure core --------------------------------------------------------------------


def test_rev1_request_has_gga_in_the_body_and_basic_auth() -> None:
    gga = gga_from_fix(FIX, 0.0)
    req = build_request(params(revision=1, user="u", password="p w"), "FARM", gga)
    head, _, body = req.partition(b"\r\n\r\n")
    assert head.startswith(b"GET /FARM HTTP/1.0\r\n") and b"Ntrip-Version" not in head
    assert b"Authorization: Basic " + base64.b64encode(b"u:p w") in head
    assert body == gga


def test_rev2_request_has_the_version_and_the_gga_header() -> None:
    gga = gga_from_fix(FIX, 0.0)
    req = build_request(params(revision=2), "FARM", gga)
    assert req.startswith(b"GET /FARM HTTP/1.1\r\nHost: 127.0.0.1:2101\r\nNtrip-Version: Ntrip/2.0\r\n")
    assert b"Ntrip-GGA: " + gga.strip() + b"\r\n" in req and req.endswith(b"\r\n\r\n")
    assert b"Authorization" not in req  # no login configured


def test_gga_from_fix_decodes_back_to_the_fix() -> None:
    gga = decode_sentence(gga_from_fix(FIX, 0.0))
    assert isinstance(gga, GgaMessage)
    assert gga.lat_deg == pytest.approx(FIX.lat_deg, abs=1e-8) and gga.lon_deg == pytest.approx(FIX.lon_deg, abs=1e-8)
    assert (gga.quality, gga.sats, gga.hdop, gga.alt_m) == (4, 17, 0.7, 50.2)
    assert (gga.utc_time.hour, gga.utc_time.minute, gga.utc_time.second) == (1, 2, 3)


@pytest.mark.parametrize("chunk", [1, 3, 7, 100])
def test_response_parser_rev2_chunked_any_split(chunk: int) -> None:
    frames = BaseStation(1, 39.9, 116.3, 50.0).epoch(1.7e9)
    body = b"".join(f"{len(f):x}\r\n".encode() + f + b"\r\n" for f in frames) + b"0\r\n\r\n"
    raw = b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nTransfer-Encoding: chunked\r\n\r\n" + body
    parser, out = ResponseParser(), b""
    for i in range(0, len(raw), chunk):
        out += parser.feed(raw[i:i + chunk])
    assert out == b"".join(frames) and parser.head.code == 200 and parser.head.chunked


@pytest.mark.parametrize("raw", [
    b"ICY 200 OK\r\n\r\n",  # the usual
    b"ICY 200 OK\r\n",  # sloppy casters: one CRLF, then binary
    b"HTTP/1.1 200 OKNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data\r\n\r\n",  # pygnssutils' glued line
])
def test_response_parser_tolerates_known_caster_quirks(raw: bytes) -> None:
    frame = BaseStation(1, 39.9, 116.3, 50.0).epoch(1.7e9)[0]
    parser = ResponseParser()
    assert parser.feed(raw + frame) == frame
    classify(parser.head, "FARM")


@pytest.mark.parametrize("raw, kind", [
    (b"HTTP/1.1 401 Unauthorized\r\n\r\n", "auth"),
    (b"HTTP/1.1 404 Not Found\r\n\r\n", "no_mountpoint"),
    (b"SOURCETABLE 200 OK\r\nContent-Type: text/plain\r\n\r\nSTR;X;", "no_mountpoint"),
    (b"HTTP/1.1 503 Service Unavailable\r\n\r\n", "http"),
])
def test_refusals_are_classified(raw: bytes, kind: str) -> None:
    parser = ResponseParser()
    parser.feed(raw)
    with pytest.raises(NtripError) as err:
        classify(parser.head, "FARM")
    assert err.value.kind == kind


def test_garbage_answer_is_a_protocol_error() -> None:
    with pytest.raises(NtripError, match="not an NTRIP/HTTP response"):
        ResponseParser().feed(b"\xd3\x00\x13garbage\r\n\r\n")
    with pytest.raises(NtripError, match="bad chunk size"):
        ChunkDecoder().feed(b"zz\r\n")


SOURCETABLE = (
    "CAS;caster.example;2101;X;Y;0;DEU;50.0;8.0;0.0.0.0;0;none\r\n"
    "STR;FAR;Far away;RTCM 3.2;1005(10);2;GPS;NET;DEU;52.00;13.00;0;0;gen;none;B;N;4800;\r\n"
    "STR;NEAR;Next door;RTCM 3.3;1005(10),1074(1);2;GPS+BDS;NET;CHN;39.95;116.35;1;0;gen;none;B;N;4800;\r\n"
    "STR;CMR;Old;CMR+;;2;GPS;NET;CHN;39.90;116.30;0;0;gen;none;N;N;2400;\r\n"
    "STR;broken;;\r\n"
    "NET;NET;X;B;N;none;none;none;none\r\n"
    "ENDSOURCETABLE\r\n"
    "STR;AFTER;ignored;RTCM 3.3;;2;GPS;N;X;39.9;116.3;0;0;g;none;N;N;1;\r\n"
)


def test_sourcetable_and_nearest_rtcm3_stream() -> None:
    records = parse_sourcetable(SOURCETABLE)
    assert [r.mountpoint for r in records] == ["FAR", "NEAR", "CMR"]
    near = records[1]
    assert (near.lat_deg, near.lon_deg, near.nmea, near.bitrate, near.is_rtcm3) == (39.95, 116.35, True, 4800, True)
    assert nearest_stream(records, 39.9, 116.3).mountpoint == "NEAR"  # CMR is closer but not RTCM 3
    assert nearest_stream(records, 51.9, 13.1).mountpoint == "FAR"
    assert nearest_stream([], 0.0, 0.0) is None


def test_backoff_never_faster_than_10_s_after_repeated_failures() -> None:
    b = Backoff(1.0, 60.0, failures_before_slow=3, slow_retry_s=10.0, good_after_s=30.0)
    delays = [b.failed() for _ in range(8)]
    assert delays == [1.0, 2.0, 10.0, 10.0, 16.0, 32.0, 60.0, 60.0]
    assert b.ended(5.0) == 60.0  # a short-lived connection is another failure
    assert b.ended(40.0) == 1.0  # one that streamed resets the count


def test_bad_caster_text_is_refused() -> None:
    with pytest.raises(ValueError, match="HOST:PORT"):
        split_caster("nohost")


# -- the client against the caster emulator ---------------------------------------------


@pytest.mark.parametrize("revision", [1, 2])
async def test_both_revisions_deliver_byte_identical_frames_and_upload_gga(revision: int) -> None:
    caster = CasterEmulator([Mountpoint("FARM", 39.9, 116.3)], user="farmer", password="s3cret pass",
                            rate_hz=10.0, revisions=(revision,))
    caster.record_sent = True
    await caster.start()
    try:
        bus = await run_client(caster, lambda b: len(frames_of(b)) >= 30 and len(caster.stats.gga) >= 2
                               and any(r.gga_sent >= 2 and len(r.message_types) == 3
                                       for r in published(b, Signal.GNSS_CORRECTIONS, m.GnssCorrections)),
                               mountpoint="FARM", user="farmer", password="s3cret pass", revision=revision)
    finally:
        await caster.stop()
    got = frames_of(bus)
    sent = caster.sent["FARM"]
    assert len(got) >= 30 and got == sent[:len(got)]  # byte-identical, in order, none lost
    assert {RTCMReader.parse(f).identity for f in got} == {"1005", "1074", "1124"}
    assert all(check_frame(f) for f in got)
    gga = decode_sentence(caster.stats.gga[0][2] + b"\r\n")
    assert isinstance(gga, GgaMessage) and gga.lat_deg == pytest.approx(FIX.lat_deg, abs=1e-7)
    reports = published(bus, Signal.GNSS_CORRECTIONS, m.GnssCorrections)
    streaming = [r for r in reports if r.state == "streaming"]
    assert streaming and streaming[-1].connected and streaming[-1].mountpoint == "FARM"
    assert set(reports[-1].message_types) == {"1005", "1074", "1124"} and reports[-1].gga_sent >= 2
    assert reports[-1].age_s is not None and reports[-1].age_s < 0.5 and reports[-1].bytes_per_s > 0
    seqs = [msg.seq for msg in published(bus, Signal.GNSS_RTCM, m.RtcmFrames)]
    assert seqs == list(range(1, len(seqs) + 1))


async def test_wrong_password_and_missing_mountpoint_are_refused_and_backed_off() -> None:
    caster = CasterEmulator([Mountpoint("FARM", 39.9, 116.3)], user="farmer", password="right", rate_hz=10.0)
    await caster.start()
    try:
        bus = await run_client(caster, lambda b: caster.stats.refused_auth >= 2, mountpoint="FARM",
                               user="farmer", password="wrong")
        errors = {r.error for r in published(bus, Signal.GNSS_CORRECTIONS, m.GnssCorrections) if r.error}
        assert any("refused the login" in e for e in errors)
        bus = await run_client(caster, lambda b: caster.stats.not_found >= 1, mountpoint="GONE",
                               user="farmer", password="right", revision=1)
        reports = published(bus, Signal.GNSS_CORRECTIONS, m.GnssCorrections)
        assert any(r.state == "refused" and "'GONE' not on this caster" in r.error for r in reports)
        assert frames_of(bus) == []
    finally:
        await caster.stop()


async def test_stall_and_caster_down_reconnect() -> None:
    caster = CasterEmulator([Mountpoint("FARM", 39.9, 116.3)], rate_hz=10.0)
    await caster.start()
    events: list[str] = []

    async def script() -> None:
        while caster.stats.frames_sent < 10:
            await asyncio.sleep(0.05)
        await caster.set_mode("stall")
        events.append("stall")
        await asyncio.sleep(1.5)  # > stall_timeout_s: the client gives up and reconnects
        await caster.set_mode("down")
        events.append("down")
        await asyncio.sleep(0.5)
        await caster.set_mode("up")
        events.append("up")

    task = asyncio.ensure_future(script())
    try:
        # failures_before_slow=20: the 10 s floor after repeated failures is
        # test_backoff_never_faster_than_10_s_after_repeated_failures' (and the bench's).
        bus = await run_client(caster, lambda b: "up" in events and caster.stats.streams >= 2
                               and frames_of(b) and b.published[-1][0].endswith("gnss/rtcm"), mountpoint="FARM",
                               timeout_s=20.0, failures_before_slow=20)
    finally:
        task.cancel()
        await caster.stop()
    states = [r.state for r in published(bus, Signal.GNSS_CORRECTIONS, m.GnssCorrections)]
    assert "stalled" in states and "error" in states and states.count("streaming") >= 2
    assert states.index("stalled") < len(states) - 1 - states[::-1].index("streaming")  # streaming again after


async def test_nearest_mountpoint_from_the_sourcetable() -> None:
    caster = CasterEmulator([Mountpoint("FAR", 45.0, 120.0, station_id=2), Mountpoint("NEAR", 39.91, 116.31)],
                            rate_hz=10.0)
    await caster.start()
    try:
        bus = await run_client(caster, lambda b: len(frames_of(b)) >= 3, nearest=True, mountpoint="")
    finally:
        await caster.stop()
    reports = published(bus, Signal.GNSS_CORRECTIONS, m.GnssCorrections)
    assert reports[-1].mountpoint == "NEAR" and caster.stats.sourcetables >= 1


async def test_caster_emulator_refuses_other_addresses() -> None:
    with pytest.raises(ValueError, match="loopback"):
        CasterEmulator([], host="0.0.0.0")
