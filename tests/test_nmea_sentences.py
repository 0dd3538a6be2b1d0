"""GNS, GSA, GSV, ZDA, THS and GBS decoding (through pynmeagps), the GST
orientation wrap, and what is not a fix: missing values None, quality 8 and
0-satellite solutions (protocol/nmea.py, services/gnss/core.py)."""

from __future__ import annotations

import datetime as dt

import pytest

from rowpilot.protocol.nmea import (
    EpochAssembler,
    GbsMessage,
    GnsMessage,
    GsaMessage,
    GstMessage,
    GsvMessage,
    NmeaMalformedError,
    NmeaRangeError,
    SkySatellite,
    ThsMessage,
    ZdaMessage,
    build_sentence,
    decode_sentence,
    gns_quality,
)
from rowpilot.services.gnss.core import GnssCore, GnssParams


def dec(body: str):
    return decode_sentence(build_sentence(body))


def test_gns_modes_and_quality() -> None:
    m = dec("GNGNS,014035.00,4332.69262,S,17235.48549,E,RR,13,0.9,25.63,11.24,,,S")
    assert isinstance(m, GnsMessage) and (m.modes, m.quality, m.sats, m.nav_status) == ("RR", 4, 13, "S")
    assert m.lat_deg == pytest.approx(-(43 + 32.69262 / 60)) and m.alt_m == 25.63
    assert [gns_quality(x) for x in ("FN", "AN", "NNNN", "DA", "RS", "EN")] == [5, 1, 0, 2, 8, 6]
    with pytest.raises(NmeaMalformedError):
        dec("GNGNS,014035.00,4332.69262,S,17235.48549,E,RX,13,0.9,25.63,11.24,,")


def test_gsa_gsv_zda_ths_gbs() -> None:
    gsa = dec("GNGSA,A,3,80,71,73,79,69,,,,,,,,1.83,1.09,1.47,2")
    assert gsa == GsaMessage("GN", "A", 3, (80, 71, 73, 79, 69), 1.83, 1.09, 1.47, 2)
    gsv = dec("GPGSV,3,1,11,03,03,111,00,04,15,270,,06,01,010,00,13,06,292,00")
    assert isinstance(gsv, GsvMessage) and (gsv.num_msgs, gsv.msg_num, gsv.sats_in_view) == (3, 1, 11)
    assert gsv.satellites[1] == SkySatellite(4, 15, 270, None)  # not tracked: no C/N0
    assert dec("GPZDA,082710.00,16,09,2002,-05,30") == ZdaMessage("GP", dt.time(8, 27, 10), dt.date(2002, 9, 16),
                                                                 -5, 30)
    assert dec("GPTHS,77.52,E") == ThsMessage("GP", 77.52, "E", 6)
    assert dec("GPTHS,77.52,A").quality is None and dec("GPTHS,77.52,V") is None and dec("GPTHS,,V") is None
    gbs = dec("GPGBS,015509.00,-0.031,-0.186,0.219,19,0.000,-0.354,6.972")
    assert isinstance(gbs, GbsMessage) and (gbs.err_lat_m, gbs.failed_svid, gbs.bias_sigma_m) == (-0.031, 19, 6.972)


@pytest.mark.parametrize("body, error", [
    ("GPGSA,A,4,01,,,,,,,,,,,,1.0,1.0,1.0", NmeaRangeError),  # fix type 4
    ("GPGSV,2,3,08,01,10,100,40", NmeaRangeError),  # page 3 of 2
    ("GPGSV,1,1,01,01,95,100,40", NmeaRangeError),  # elevation 95
    ("GPZDA,082710.00,31,02,2002,00,00", NmeaRangeError),  # 31 February
    ("GPZDA,082710.00,16,,2002,00,00", NmeaMalformedError),  # day without month
    ("GPGBS,015509.00,0.1,0.1,0.1,19,1.5,0.0,1.0", NmeaRangeError),  # probability 1.5
])
def test_bad_new_sentences_are_refused_by_class(body: str, error: type) -> None:
    with pytest.raises(error):
        dec(body)


@pytest.mark.parametrize("sent, wrapped", [("-1.1", 178.9), ("273.6", 273.6), ("-181.0", 179.0), ("0", 0.0)])
def test_gst_orientation_is_wrapped_not_refused(sent: str, wrapped: float) -> None:
    m = dec(f"GPGST,102929.00,0.006,0.023,0.020,{sent},0.021,0.022,0.030")
    assert isinstance(m, GstMessage) and m.orientation_deg == pytest.approx(wrapped)
    assert m.sigma_lat_m == 0.021  # the sigmas are kept


def epoch_of(*bodies: str):
    asm = EpochAssembler()
    for i, b in enumerate(bodies):
        msg = dec(b)
        assert asm.feed(msg, 1.0 + 0.001 * i) == []
    (epoch,) = asm.poll(5.0)
    return epoch


def test_gga_without_altitude_gives_no_altitude() -> None:
    epoch = epoch_of("GPGGA,102929.00,5327.04024,N,00214.41560,W,4,12,0.8,,M,,M,,")
    fix, _ = GnssCore(GnssParams()).convert(epoch)
    assert fix is not None and fix.alt_m is None and fix.up_m is None


def test_empty_satellite_count_is_unknown_not_zero() -> None:
    epoch = epoch_of("GPGGA,102929.00,5327.04024,N,00214.41560,W,4,,0.8,36.3,M,48.5,M,,")
    fix, _ = GnssCore(GnssParams()).convert(epoch)
    assert fix is not None and fix.sats is None


@pytest.mark.parametrize("quality, sats", [(8, 12), (1, 0), (0, 12)])
def test_simulator_mode_and_no_satellites_are_not_fixes(quality: int, sats: int) -> None:
    epoch = epoch_of(f"GPGGA,102929.00,5327.04024,N,00214.41560,W,{quality},{sats:02d},0.8,36.3,M,48.5,M,,",
                     "GPHDT,90.0,T")
    fix, heading = GnssCore(GnssParams()).convert(epoch)
    assert fix is None
    assert heading is not None and heading.quality == 0  # a heading no better than its non-fix


def test_ths_heading_with_simulator_mode_is_no_heading() -> None:
    epoch = epoch_of("GPGGA,102929.00,5327.04024,N,00214.41560,W,4,12,0.8,36.3,M,48.5,M,,", "GPTHS,91.5,S")
    fix, heading = GnssCore(GnssParams()).convert(epoch)
    assert fix is not None and heading.heading_deg == 91.5 and heading.quality == 0
    assert heading.source == "receiver:THS"
