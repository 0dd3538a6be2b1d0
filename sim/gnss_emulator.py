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
from rowpilot.protocol.rtcm import RtcmFramer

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
class CorrectionsParams:
    """How the receiver's solution follows its RTCM corrections (assumed,
    typical of RTK receivers: a fix is held a few seconds into an outage, then
    float with an error that grows as the corrections age, then the
    autonomous solution; after they return, float until the ambiguities are
    fixed again)."""

    max_age_s: float = 5.0  # corrections older than this: RTK fixed -> float
    float_age_s: float = 30.0  # older than this: float -> single (autonomous)
    convergence_s: float = 5.0  # fresh corrections for this long: float -> fixed


class CorrectionsModel:
    """The receiver's view of its corrections: bytes written to its port
    (``rowpilot gnss`` forwarding gnss/rtcm) are framed and CRC-checked like
    a receiver does; only whole frames count. Times are the caller's clock."""

    def __init__(self, params: CorrectionsParams) -> None:
        self.params = params
        self.framer = RtcmFramer()
        self.last_at: float | None = None
        self.fresh_since: float | None = None  # start of the current run of fresh corrections

    def feed(self, data: bytes, now: float) -> int:
        frames = self.framer.feed(data)
        if frames:
            if self.last_at is None or now - self.last_at > self.params.max_age_s:
                self.fresh_since = now
            self.last_at = now
        return len(frames)

    def age_s(self, now: float) -> float | None:
        return None if self.last_at is None else max(0.0, now - self.last_at)

    def quality(self, now: float) -> GgaFixQuality:
        age = self.age_s(now)
        p = self.params
        if age is None or age > p.float_age_s:
            return GgaFixQuality.GPS
        if age > p.max_age_s:
            return GgaFixQuality.RTK_FLOAT
        assert self.fresh_since is not None
        return GgaFixQuality.RTK_FIXED if now - self.fresh_since >= p.convergence_s else GgaFixQuality.RTK_FLOAT

    def error_scale(self, now: float) -> float:
        """Float error grows with the corrections' age past max_age_s (x5 at float_age_s)."""
        age = self.age_s(now)
        p = self.params
        if age is None or age <= p.max_age_s:
            return 1.0
        return 1.0 + 4.0 * min(1.0, (age - p.max_age_s) / max(p.float_age_s - p.max_age_s, 1e-6))


# Worst first: an injected quality (sim/control) and the corrections' combine to the worse.
_QUALITY_RANK = {GgaFixQuality.INVALID: 0, GgaFixQuality.GPS: 1, GgaFixQuality.DGPS: 2,
                 GgaFixQuality.RTK_FLOAT: 3, GgaFixQuality.RTK_FIXED: 4}


def worse_quality(a: GgaFixQuality, b: GgaFixQuality) -> GgaFixQuality:
    return a if _QUALITY_RANK.get(a, 0) <= _QUALITY_RANK.get(b, 0) else b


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
        # The injected quality (sim/control); with corrections modelled, the
        # solution is the worse of it and what the corrections allow.
        self.forced_quality = GgaFixQuality.RTK_FIXED
        self.corrections: CorrectionsModel | None = None
        self._error_scale = 1.0

    def model_corrections(self, params: CorrectionsParams) -> CorrectionsModel:
        """From now on the solution depends on RTCM written to the receiver (:meth:`rtcm_in`)."""
        self.corrections = CorrectionsModel(params)
        return self.corrections

    def rtcm_in(self, data: bytes, now: float) -> int:
        """Bytes the host wrote to the receiver's port; returns the whole RTCM frames in them."""
        return 0 if self.corrections is None else self.corrections.feed(data, now)

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def _rms(self) -> tuple[float, float]:
        h, v = _ERROR_RMS_M.get(self.quality, (0.0, 0.0))
        ppm = self.params.baseline_to_base_km * 1e3 * 1e-6
        return (h + ppm) * self._error_scale, (v + ppm) * self._error_scale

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
        """Inject a quality. Without a corrections model it is the solution; with
        one, a limit: the solution is the worse of the two (RTK fixed: no limit)."""
        self.forced_quality = GgaFixQuality(quality)
        if self.corrections is None:
            self._set_solution(self.forced_quality)

    def _set_solution(self, quality: GgaFixQuality) -> None:
        if quality != self.quality:
            self.quality = quality
            self._err = np.zeros(3)  # a new solution: its error starts afresh

    def epoch(self, t_unix: float, truth: TrueAntenna) -> bytes:
        """The sentences of the epoch measured at ``t_unix`` (write them latency_s later)."""
        p = self.params
        diff_age = "1.0"
        if self.corrections is not None:
            self._set_solution(worse_quality(self.corrections.quality(t_unix), self.forced_quality))
            self._error_scale = self.corrections.error_scale(t_unix)
            age = self.corrections.age_s(t_unix)
            # GGA field 13: the age of the corrections in use; empty without any.
            diff_age = "" if age is None or self.quality not in (
                GgaFixQuality.RTK_FIXED, GgaFixQuality.RTK_FLOAT, GgaFixQuality.DGPS) else f"{age:.1f}"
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
                              f"{alt_msl:.4f},M,{p.geoid_separation_m:.3f},M,{diff_age},{'0001' if diff_age else ''}")
        return out
