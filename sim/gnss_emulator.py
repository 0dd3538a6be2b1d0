"""Emulated RTK GNSS receiver: NMEA RMC, VTG, GST, HDT and GGA once per epoch.

Spec (docs/paper-orchard-navigation.md, CHC N71J): horizontal 8 mm + 1 ppm RMS, vertical
15 mm + 1 ppm RMS, latency under 25 ms, 10 Hz, front and rear antennas giving a
dual-antenna heading. RTK position error is not white: it wanders slowly
(multipath, residual atmosphere), so each axis is a first-order Gauss-Markov
process whose *stationary* RMS is the spec figure and whose correlation time is
a parameter (assumed 5 s; white noise of the same RMS would be unrealistically
easy to filter). Float and autonomous solutions get larger errors; "lost" emits
quality 0 with empty position fields, as receivers do.

Sentence order per epoch: RMC, VTG, GST, HDT, GGA (GGA last, as u-blox does), so
the reader's epoch completes on the GGA. Pure: the true antenna position and the
time are passed in; returns bytes.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import GgaFixQuality
from rowpilot.protocol.nmea import KNOT_MPS, build_sentence

# RMS position error per solution type (m, horizontal / vertical). RTK fixed is
# the spec's; float and autonomous figures are typical receiver specifications.
_ERROR_RMS_M = {
    GgaFixQuality.RTK_FIXED: (0.008, 0.015),
    GgaFixQuality.RTK_FLOAT: (0.15, 0.25),
    GgaFixQuality.DGPS: (0.4, 0.8),
    GgaFixQuality.GPS: (1.5, 3.0),
}


@dataclass(frozen=True)
class GnssEmulatorParams:
    rate_hz: float = 10.0
    latency_s: float = 0.015  # output latency, < 25 ms per spec
    baseline_to_base_km: float = 1.0  # rover-to-base distance for the ppm term
    correlation_s: float = 5.0  # Gauss-Markov correlation time of the RTK error
    heading_noise_deg: float = 0.15  # dual-antenna heading, ~1.2 m baseline (assumed)
    sats: int = 18
    hdop: float = 0.7
    geoid_separation_m: float = 0.0
    talker: str = "GN"
    noise: bool = True


@dataclass(frozen=True)
class TrueAntenna:
    east_m: float
    north_m: float
    up_m: float
    speed_mps: float
    course_deg: float
    heading_deg: float


def _deg_to_nmea(value_deg: float, is_lat: bool) -> tuple[str, str]:
    hemi = ("N" if value_deg >= 0 else "S") if is_lat else ("E" if value_deg >= 0 else "W")
    a = abs(value_deg)
    deg = int(a)
    minutes = (a - deg) * 60.0
    # 8 decimals of minutes = 1.9e-10 deg: below the receiver's own resolution.
    text = f"{minutes:011.8f}"
    if text.startswith("60"):
        deg, text = deg + 1, f"{0.0:011.8f}"
    return (f"{deg:02d}{text}" if is_lat else f"{deg:03d}{text}"), hemi


class GnssEmulator:
    def __init__(self, params: GnssEmulatorParams, frame: LocalFrame, rng: np.random.Generator) -> None:
        self.params = params
        self.frame = frame
        self._rng = rng
        self._err = np.zeros(3)
        self._last_t: float | None = None
        self.quality = GgaFixQuality.RTK_FIXED

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def _rms(self) -> tuple[float, float]:
        h, v = _ERROR_RMS_M.get(self.quality, (0.0, 0.0))
        ppm = self.params.baseline_to_base_km * 1e3 * 1e-6
        return h + ppm, v + ppm

    def _step_error(self, t: float) -> np.ndarray:
        if not self.params.noise:
            return np.zeros(3)
        h, v = self._rms()
        sigma = np.array([h / math.sqrt(2.0), h / math.sqrt(2.0), v])  # per-axis RMS from horizontal RMS
        dt_s = self.period_s if self._last_t is None else max(t - self._last_t, 1e-6)
        self._last_t = t
        phi = math.exp(-dt_s / self.params.correlation_s)
        # Exact discretisation of a Gauss-Markov process with stationary std `sigma`.
        self._err = phi * self._err + sigma * math.sqrt(1.0 - phi * phi) * self._rng.standard_normal(3)
        return self._err

    def set_quality(self, quality: GgaFixQuality) -> None:
        if quality != self.quality:
            self.quality = quality
            self._err = np.zeros(3)  # a new solution: its error starts afresh

    def epoch(self, t_unix: float, truth: TrueAntenna) -> bytes:
        """The sentences of the epoch measured at ``t_unix`` (write them latency_s later)."""
        p = self.params
        utc = dt.datetime.fromtimestamp(t_unix, tz=dt.timezone.utc)
        hhmmss = utc.strftime("%H%M%S") + f".{utc.microsecond // 10000:02d}"
        ddmmyy = utc.strftime("%d%m%y")
        q = int(self.quality)
        talker = p.talker
        if q == GgaFixQuality.INVALID:
            return (build_sentence(f"{talker}RMC,{hhmmss},V,,,,,,,{ddmmyy},,,N,V")
                    + build_sentence(f"{talker}VTG,,T,,M,,N,,K,N")
                    + build_sentence(f"{talker}GGA,{hhmmss},,,,,0,00,99.99,,M,,M,,"))
        err = self._step_error(t_unix)
        lat, lon, h = self.frame.to_geodetic(truth.east_m + err[0], truth.north_m + err[1], truth.up_m + err[2])
        lat_s, ns = _deg_to_nmea(lat, True)
        lon_s, ew = _deg_to_nmea(lon, False)
        speed = max(truth.speed_mps, 0.0)
        course = truth.course_deg % 360.0
        mode = {GgaFixQuality.RTK_FIXED: "R", GgaFixQuality.RTK_FLOAT: "F", GgaFixQuality.DGPS: "D"}.get(
            self.quality, "A")
        alt_msl = h - p.geoid_separation_m
        hrms, vrms = self._rms()
        heading = truth.heading_deg
        if p.noise:
            heading += self._rng.normal(0.0, p.heading_noise_deg)
        heading %= 360.0
        out = build_sentence(f"{talker}RMC,{hhmmss},A,{lat_s},{ns},{lon_s},{ew},{speed / KNOT_MPS:.3f},"
                             f"{course:.2f},{ddmmyy},,,{mode},V")
        out += build_sentence(f"{talker}VTG,{course:.2f},T,,M,{speed / KNOT_MPS:.3f},N,{speed * 3.6:.3f},K,{mode}")
        out += build_sentence(f"{talker}GST,{hhmmss},{hrms:.3f},{hrms:.3f},{hrms:.3f},0.0,"
                              f"{hrms / math.sqrt(2):.3f},{hrms / math.sqrt(2):.3f},{vrms:.3f}")
        if q in (GgaFixQuality.RTK_FIXED, GgaFixQuality.RTK_FLOAT):
            out += build_sentence(f"{talker}HDT,{heading:.3f},T")
        out += build_sentence(f"{talker}GGA,{hhmmss},{lat_s},{ns},{lon_s},{ew},{q},{p.sats:02d},{p.hdop:.2f},"
                              f"{alt_msl:.4f},M,{p.geoid_separation_m:.3f},M,1.0,0001")
        return out
