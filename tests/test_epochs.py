"""Epoch assembly against real receiver timing: a recorded epoch (the u-blox M7
capture, tests/data/nmea/ublox_m7_nmea2.log) with GST, HDT and ZDA sent after
its RMC/VTG/GGA/GSA/GSV, put on a simulated serial line at 4800..460800 baud and
1..20 Hz, read in arbitrary chunks, through the same chain ``rowpilot gnss``
runs (NmeaDecoder -> EpochAssembler -> GnssCore), polled as the service polls.

The receiver model: epoch k is measured at k / rate and its bytes go out
back to back at the baud rate; an epoch whose measurement time finds the line
still busy with the previous one is not sent (receivers drop output they have
no time for), so a slow line carries fewer epochs but never half of one.
"""

from __future__ import annotations

import datetime as dt

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from rowpilot.protocol.nmea import EpochAssembler, EpochAssemblerParams, NmeaDecoder, build_sentence
from rowpilot.services.gnss.core import GnssCore, GnssParams

POLL_S = 0.02  # the gnss service's poll period
T0 = dt.datetime(2021, 3, 7, 10, 29, 29, tzinfo=dt.timezone.utc)

# The recorded epoch (10:29:29, u-blox M7, NMEA 2.3), then GST, HDT and ZDA of the
# same epoch after RMC/VTG, as most receivers order them. "{t}" is the UTC time
# and "{d}" the ZDA date, rewritten per epoch.
RECORDED = [
    "GPRMC,{t},A,5327.04024,N,00214.41560,W,0.273,,070321,,,A",
    "GPVTG,,T,,M,0.273,N,0.506,K,A",
    "GPGGA,{t},5327.04024,N,00214.41560,W,1,08,1.16,36.3,M,48.5,M,,",
    "GPGSA,A,3,17,15,10,24,20,12,19,23,,,,,2.36,1.16,2.05",
    "GPGSV,4,1,15,01,06,015,,10,30,290,27,12,42,207,26,13,19,141,23",
    "GPGSV,4,2,15,14,07,049,21,15,45,171,27,17,32,065,22,19,33,095,25",
    "GPGSV,4,3,15,20,21,251,31,21,04,355,,23,28,252,33,24,88,273,36",
    "GPGSV,4,4,15,25,05,223,,28,14,049,26,32,10,313,16",
    "GPGLL,5327.04024,N,00214.41560,W,{t},A,A",
    "GPGST,{t},1.8,2.1,1.2,-1.1,1.7,1.3,2.2",
    "GPHDT,274.07,T",
    "GPZDA,{t},{d}",
]


def epoch_bytes(bodies: list[str], k: int, rate_hz: float) -> bytes:
    when = T0 + dt.timedelta(seconds=k / rate_hz)
    t = when.strftime("%H%M%S.") + f"{when.microsecond // 10000:02d}"
    d = when.strftime("%d,%m,%Y") + ",00,00"
    return b"".join(build_sentence(b.format(t=t, d=d)) for b in bodies)


def line(epochs: list[bytes], baud: int, rate_hz: float, chunks: list[int], latency_s: float = 0.005):
    """(stamp, chunk) as a host reads them, and the indexes of the epochs sent."""
    byte_s = 10.0 / baud
    free_at, out, sent, c = 0.0, [], [], 0
    for k, data in enumerate(epochs):
        start = k / rate_hz + 0.01  # the receiver's output latency
        if free_at > start:
            continue  # still sending the previous epoch: this one is not output
        sent.append(k)
        i = 0
        while i < len(data):
            j = min(i + chunks[c % len(chunks)], len(data))
            c += 1
            out.append((start + j * byte_s + latency_s, data[i:j]))
            i = j
        free_at = start + len(data) * byte_s
    return out, sent


def run_chain(reads: list[tuple[float, bytes]], baud: int, end_s: float = 5.0):
    """The service's chain: every read fed, a poll every POLL_S in between."""
    decoder = NmeaDecoder()
    assembler = EpochAssembler(EpochAssemblerParams(baud=baud, read_latency_s=POLL_S + 0.01))
    core = GnssCore(GnssParams(origin_lat_deg=53.45, origin_lon_deg=-2.24))
    fixes, headings, epochs, at = [], [], [], []
    t_poll = 0.0

    def take(out, now):
        for epoch in out:
            fix, heading = core.convert(epoch)
            epochs.append(epoch)
            at.append(now)
            if fix is not None:
                fixes.append(fix)
            if heading is not None:
                headings.append(heading)

    for stamp, chunk in reads:
        while t_poll + POLL_S < stamp:
            t_poll += POLL_S
            take(assembler.poll(t_poll), t_poll)
        assembler.activity(stamp)
        for message, size in decoder.feed_sized(chunk):
            take(assembler.feed(message, stamp, size), stamp)
    last = reads[-1][0] if reads else 0.0
    while t_poll < last + end_s:
        t_poll += POLL_S
        take(assembler.poll(t_poll), t_poll)
    return fixes, headings, epochs, at, assembler


def reference_fix(bodies: list[str], k: int, rate_hz: float):
    """The fix of epoch k alone, in the recorded order, closed by silence."""
    data = epoch_bytes(RECORDED, k, rate_hz)
    fixes, headings, _, _, _ = run_chain([(1.0, data)], 115200)
    assert len(fixes) == len(headings) == 1
    return fixes[0], headings[0]


def strip(msg: msgspec.Struct) -> msgspec.Struct:
    return msgspec.structs.replace(msg, stamp=0.0)


@pytest.mark.parametrize("rate_hz", [1, 5, 10, 20])
@pytest.mark.parametrize("baud", [4800, 9600, 115200])
def test_recorded_epoch_gives_one_fix_with_everything(baud: int, rate_hz: int) -> None:
    """Acceptance: one fix carrying GST, GSA, GSV, ZDA and one heading per epoch,
    alone and in a stream, at every baud rate and receiver rate."""
    ref_fix, ref_heading = reference_fix(RECORDED, 0, rate_hz)
    assert ref_fix.sigma_north_m == 1.7 and ref_fix.sigma_orientation_deg == pytest.approx(178.9)
    assert (ref_fix.pdop, ref_fix.vdop, ref_fix.sats_in_view, ref_fix.alt_m) == (2.36, 2.05, 15, 36.3)
    assert ref_fix.receiver_time_s == T0.timestamp() and ref_heading.heading_deg == 274.07
    for n in (1, 8):
        data = [epoch_bytes(RECORDED, k, rate_hz) for k in range(n)]
        reads, sent = line(data, baud, rate_hz, [64])
        fixes, headings, epochs, at, assembler = run_chain(reads, baud)
        assert len(fixes) == len(headings) == len(sent), (baud, rate_hz, n)
        for k, fix, heading, epoch in zip(sent, fixes, headings, epochs):
            want_fix, want_heading = reference_fix(RECORDED, k, rate_hz)
            assert strip(fix) == strip(want_fix)
            assert strip(heading) == strip(want_heading)
            assert {"GPGST", "GPHDT", "GPGSA", "GPZDA", "GPGSV:end"} <= set(epoch.sentences)
        stats = assembler.stats
        assert stats.late == 0 and stats.incomplete == 0 and stats.duplicates == 0


def test_epoch_latency_after_learning_is_the_read_latency() -> None:
    """Once the cycle is learned, the epoch is out on its last sentence (10 Hz, 115200)."""
    rate, baud = 10, 115200
    data = [epoch_bytes(RECORDED, k, rate) for k in range(10)]
    reads, sent = line(data, baud, rate, [4096])
    _, _, epochs, at, assembler = run_chain(reads, baud)
    assert len(epochs) == len(sent) == 10
    assert assembler.learned.last == "GPZDA" and assembler.period_s == pytest.approx(0.1)
    ends = [s for s, _ in reads]
    assert [e.closed_by for e in epochs[-5:]] == ["complete"] * 5
    assert all(a - end < 1e-9 for a, end in zip(at[-5:], ends[-5:]))


@st.composite
def receivers(draw: st.DrawFn):
    order = draw(st.permutations(range(len(RECORDED))))
    baud = draw(st.sampled_from([4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800]))
    rate = draw(st.sampled_from([1, 2, 5, 10, 20]))
    n = draw(st.integers(1, 4))
    # A host reads what the driver has: at most a USB packet (64 bytes) at a
    # time on a slow line, whole bursts from a fast one (a pty, a TCP socket).
    limit = 64 if baud < 115200 else 2048
    chunks = draw(st.lists(st.integers(1, limit), min_size=1, max_size=8))
    return [RECORDED[i] for i in order], baud, rate, n, chunks


@settings(max_examples=int(__import__("os").environ.get("EPOCH_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(receivers())
def test_any_order_chunking_and_baud_rate_give_the_same_fix(receiver) -> None:
    """Property: whatever order the receiver sends an epoch's sentences in (the
    same every epoch), however the host's reads cut the bytes, at any baud rate
    and receiver rate, every epoch sent gives exactly the fix and the heading
    of the recorded epoch fed alone."""
    bodies, baud, rate, n, chunks = receiver
    data = [epoch_bytes(bodies, k, rate) for k in range(n)]
    reads, sent = line(data, baud, rate, chunks)
    fixes, headings, _, _, assembler = run_chain(reads, baud)
    assert len(fixes) == len(headings) == len(sent)
    for k, fix, heading in zip(sent, fixes, headings):
        want_fix, want_heading = reference_fix(RECORDED, k, rate)
        assert strip(fix) == strip(want_fix)
        assert strip(heading) == strip(want_heading)
    assert assembler.stats.late == 0
