"""GNSS service core (pure): one merged receiver epoch -> gnss/fix and gnss/heading.

The local frame is a WGS-84 East-North-Up tangent plane (protocol/geodesy.py)
about the configured origin, or, when none is configured, about the first
RTK-fixed position (docs/design.md gnss/fix). Heights for the frame are ellipsoidal
(GGA altitude + geoid separation); when a receiver gives no separation, its
MSL altitude stands in and ``up_m`` is relative to that datum.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

from rowpilot.protocol.angles import wrap_heading_deg
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import GgaFixQuality, GnssFix, GnssHeading, GnssSky, RtcmFrames, SkySatellite
from rowpilot.protocol.nmea import GnssEpoch
from rowpilot.protocol.rtcm import RtcmError, check_frame


@dataclass(frozen=True)
class GnssParams:
    origin_lat_deg: float = math.nan  # NaN: take the first RTK-fixed position
    origin_lon_deg: float = math.nan
    origin_alt_m: float = 0.0  # ellipsoidal
    antenna: str = "primary"


def is_fix(epoch: GnssEpoch) -> bool:
    """Whether an epoch's position is a fix to publish: a position, a quality
    that is neither invalid (0) nor simulator mode (8, NMEA's "simulation": no
    real measurement), and not a solution from no satellites at all (quality 1
    with 0 satellites: a receiver coasting on its last position). Unknown
    satellite count (an empty field) is not zero."""
    if epoch.lat_deg is None or epoch.lon_deg is None:
        return False
    if epoch.quality in (GgaFixQuality.INVALID, GgaFixQuality.SIMULATION):
        return False
    return epoch.sats != 0


def _seconds_of_day(t: dt.time) -> float:
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond / 1e6


class GnssCore:
    def __init__(self, params: GnssParams) -> None:
        self.params = params
        self.frame: LocalFrame | None = None
        if not (math.isnan(params.origin_lat_deg) or math.isnan(params.origin_lon_deg)):
            self.frame = LocalFrame(params.origin_lat_deg, params.origin_lon_deg, params.origin_alt_m)
        self.origin_from_fix = False

    def _height(self, epoch: GnssEpoch) -> float | None:
        h = epoch.ellipsoid_height_m
        return h if h is not None else epoch.alt_m

    def convert(self, epoch: GnssEpoch) -> tuple[GnssFix | None, GnssHeading | None]:
        """The messages of one epoch (a fix needs a position that is a fix,
        :func:`is_fix`; a heading needs a heading)."""
        fix = None
        if is_fix(epoch):
            fix = self._fix(epoch)
        heading = None
        if epoch.heading_deg is not None:
            # HDT has no quality of its own: it is as good as the epoch's fix, and
            # no better than none when the epoch is no fix (simulator, 0 satellites).
            quality = epoch.heading_quality if epoch.heading_quality is not None else (
                epoch.quality if fix is not None else GgaFixQuality.INVALID)
            if quality == GgaFixQuality.SIMULATION:
                quality = GgaFixQuality.INVALID
            heading = GnssHeading(stamp=epoch.stamp, heading_deg=wrap_heading_deg(epoch.heading_deg), quality=quality,
                                  source=f"receiver:{epoch.heading_source}" if epoch.heading_source else "receiver")
        return fix, heading

    def sky(self, epoch: GnssEpoch) -> GnssSky | None:
        """gnss/sky for an epoch that carried GSA or GSV, else None."""
        if epoch.sats_in_view is None and epoch.sats_used is None and epoch.pdop is None:
            return None
        return GnssSky(
            stamp=epoch.stamp,
            utc_tod_s=_seconds_of_day(epoch.utc_time),
            sats_in_view=epoch.sats_in_view,
            sats_used=epoch.sats_used,
            fix_type=epoch.fix_type,
            pdop=epoch.pdop,
            hdop=epoch.hdop,
            vdop=epoch.vdop,
            satellites=tuple(
                SkySatellite(system=s.system, svid=s.svid, elevation_deg=s.elevation_deg, azimuth_deg=s.azimuth_deg,
                             snr_dbhz=s.snr_dbhz, used=s.used)
                for s in epoch.satellites
            ),
        )

    def _fix(self, epoch: GnssEpoch) -> GnssFix:
        assert epoch.lat_deg is not None and epoch.lon_deg is not None
        height = self._height(epoch)
        if self.frame is None and epoch.quality == GgaFixQuality.RTK_FIXED:
            self.frame = LocalFrame(epoch.lat_deg, epoch.lon_deg, height if height is not None else 0.0)
            self.origin_from_fix = True
        east = north = up = None
        if self.frame is not None:
            east, north, up = self.frame.to_enu(epoch.lat_deg, epoch.lon_deg, height if height is not None else 0.0)
            if height is None:
                up = None
        receiver_time = None
        if epoch.utc_date is not None:
            receiver_time = dt.datetime.combine(epoch.utc_date, epoch.utc_time, tzinfo=dt.timezone.utc).timestamp()
        return GnssFix(
            stamp=epoch.stamp,
            lat_deg=epoch.lat_deg,
            lon_deg=epoch.lon_deg,
            alt_m=epoch.alt_m,
            quality=epoch.quality,
            sats=epoch.sats,
            hdop=epoch.hdop,
            east_m=east,
            north_m=north,
            up_m=up,
            speed_mps=epoch.speed_mps,
            course_deg=wrap_heading_deg(epoch.course_deg) if epoch.course_deg is not None else None,
            utc_tod_s=_seconds_of_day(epoch.utc_time),
            receiver_time_s=receiver_time,
            diff_age_s=epoch.diff_age_s,
            sigma_east_m=epoch.sigma_lon_m,
            sigma_north_m=epoch.sigma_lat_m,
            sigma_up_m=epoch.sigma_alt_m,
            antenna=self.params.antenna,
            pdop=epoch.pdop,
            vdop=epoch.vdop,
            sats_in_view=epoch.sats_in_view,
            sigma_major_m=epoch.sigma_major_m,
            sigma_minor_m=epoch.sigma_minor_m,
            sigma_orientation_deg=epoch.sigma_orientation_deg,
            integrity_north_m=epoch.integrity_lat_m,
            integrity_east_m=epoch.integrity_lon_m,
            integrity_up_m=epoch.integrity_alt_m,
            modes=epoch.gns_modes,
        )


@dataclass
class RtcmForwardStats:
    frames: int = 0  # written to the receiver
    bytes: int = 0
    bad_frames: int = 0  # refused (never written): not a whole, CRC-checked RTCM 3 frame
    dropped_backlog: int = 0  # not written: the line is still sending older corrections
    seq_gaps: int = 0  # gnss/rtcm messages missed (a publisher's seq jumped)


class RtcmForwarder:
    """What of gnss/rtcm goes to the receiver's port (``rowpilot gnss`` owns it).

    Each frame is checked again (preamble, length, CRC-24Q): whatever another
    process published, the receiver only ever gets whole RTCM 3 frames. When
    the line still holds more than ``max_backlog_bytes`` unsent (a 9600 baud
    line cannot carry a busy caster), new frames are dropped rather than
    queued: a correction is worth nothing late, and queueing would delay the
    fresh ones behind the stale.
    """

    def __init__(self, max_backlog_bytes: int = 4096) -> None:
        self.max_backlog_bytes = max_backlog_bytes
        self.stats = RtcmForwardStats()
        self._seq: dict[str, int] = {}
        self.last_error = ""

    def to_write(self, message: RtcmFrames, backlog_bytes: int) -> bytes:
        previous = self._seq.get(message.source)
        if previous is not None and message.seq > previous + 1:
            self.stats.seq_gaps += message.seq - previous - 1
        self._seq[message.source] = message.seq
        out = bytearray()
        for frame in message.frames:
            try:
                check_frame(frame)
            except RtcmError as err:
                self.stats.bad_frames += 1
                self.last_error = str(err)
                continue
            if backlog_bytes + len(out) + len(frame) > self.max_backlog_bytes:
                self.stats.dropped_backlog += 1
                continue
            out += frame
            self.stats.frames += 1
            self.stats.bytes += len(frame)
        return bytes(out)
