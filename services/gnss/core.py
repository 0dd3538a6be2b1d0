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
from rowpilot.protocol.messages import GgaFixQuality, GnssFix, GnssHeading
from rowpilot.protocol.nmea import GnssEpoch


@dataclass(frozen=True)
class GnssParams:
    origin_lat_deg: float = math.nan  # NaN: take the first RTK-fixed position
    origin_lon_deg: float = math.nan
    origin_alt_m: float = 0.0  # ellipsoidal
    antenna: str = "primary"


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
        """The messages of one epoch (a fix needs a position; a heading needs one)."""
        fix = None
        if epoch.lat_deg is not None and epoch.lon_deg is not None:
            fix = self._fix(epoch)
        heading = None
        if epoch.heading_deg is not None:
            # HDT has no quality of its own: it is as good as the epoch's fix.
            quality = epoch.heading_quality if epoch.heading_quality is not None else epoch.quality
            heading = GnssHeading(stamp=epoch.stamp, heading_deg=wrap_heading_deg(epoch.heading_deg), quality=quality,
                                  source="receiver")
        return fix, heading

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
            alt_m=epoch.alt_m if epoch.alt_m is not None else 0.0,
            quality=epoch.quality,
            sats=epoch.sats or 0,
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
        )
