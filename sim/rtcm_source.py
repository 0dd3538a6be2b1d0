"""RTCM 3 a base station sends, for the caster emulator: 1005 (station position)
and MSM4 observations (1074 GPS, 1124 BeiDou) once per second. Pure: the epoch
time and the base position are passed in.

The frames are laid out field by field as RTCM 10403.3 defines them (DF002...,
MSM header DF393-DF396, satellite data DF397/DF398, signal data DF400-DF403,
DF420) and decode with pyrtcm (tests/test_ntrip.py); the observation values are
plausible (ranges 20,000-26,000 km, C/N0 40-50 dB-Hz), not a physical model:
the receiver emulator only needs frames that arrive and check.
"""

from __future__ import annotations

import math

from rowpilot.protocol.geodesy import geodetic_to_ecef
from rowpilot.protocol.rtcm import build_frame

LIGHT_MS_M = 299_792.458  # metres per light-millisecond


class BitWriter:
    def __init__(self) -> None:
        self._value = 0
        self._bits = 0

    def put(self, value: int, bits: int, signed: bool = False) -> None:
        if signed:
            value &= (1 << bits) - 1
        if not 0 <= value < (1 << bits):
            raise ValueError(f"{value} does not fit in {bits} bits")
        self._value = (self._value << bits) | value
        self._bits += bits

    def bytes(self) -> bytes:
        pad = (-self._bits) % 8
        return (self._value << pad).to_bytes((self._bits + pad) // 8, "big")


def frame_1005(station_id: int, lat_deg: float, lon_deg: float, height_m: float) -> bytes:
    """Stationary RTK reference station ARP (ECEF in 0.1 mm)."""
    x, y, z = geodetic_to_ecef(lat_deg, lon_deg, height_m)
    w = BitWriter()
    w.put(1005, 12)
    w.put(station_id, 12)
    w.put(0, 6)  # ITRF realisation year
    w.put(1, 1)  # GPS
    w.put(0, 1)  # GLONASS
    w.put(0, 1)  # Galileo
    w.put(0, 1)  # reference station (not physical)
    w.put(round(x * 10_000), 38, signed=True)
    w.put(0, 1)  # single receiver oscillator
    w.put(0, 1)  # reserved
    w.put(round(y * 10_000), 38, signed=True)
    w.put(0, 2)  # quarter cycle indicator
    w.put(round(z * 10_000), 38, signed=True)
    return build_frame(w.bytes())


def frame_msm4(number: int, station_id: int, epoch_ms: int, sats: list[int], t_s: float) -> bytes:
    """An MSM4 (1074 GPS, 1124 BeiDou...) with one signal (L1 C/A: mask bit 2)."""
    w = BitWriter()
    w.put(number, 12)
    w.put(station_id, 12)
    w.put(epoch_ms % (1 << 30), 30)
    w.put(0, 1)  # multiple message bit: last of the epoch
    w.put(0, 3)  # IODS
    w.put(0, 7)  # reserved
    w.put(0, 2)  # clock steering
    w.put(0, 2)  # external clock
    w.put(0, 1)  # divergence-free smoothing
    w.put(0, 3)  # smoothing interval
    mask = 0
    for sv in sats:
        mask |= 1 << (64 - sv)
    w.put(mask, 64)
    w.put(1 << (32 - 2), 32)  # signal mask: one signal
    n = len(sats)
    w.put((1 << n) - 1, n)  # cell mask: every satellite has it
    ranges = [20_000_000.0 + 6_000_000.0 * (0.5 + 0.5 * math.sin(0.001 * t_s + sv)) for sv in sats]
    for r in ranges:
        w.put(int(r / LIGHT_MS_M) & 0xFF, 8)
    for r in ranges:
        w.put(int(((r / LIGHT_MS_M) % 1.0) * 1024) & 0x3FF, 10)
    for i in range(n):
        w.put(round(100 * math.sin(t_s + i)), 15, signed=True)  # fine pseudorange
    for i in range(n):
        w.put(round(1000 * math.cos(t_s + i)), 22, signed=True)  # fine phaserange
    for _ in range(n):
        w.put(15, 4)  # lock time: locked for long
    for _ in range(n):
        w.put(0, 1)  # half-cycle ambiguity
    for i in range(n):
        w.put(40 + (i * 3) % 10, 6)  # C/N0
    return build_frame(w.bytes())


class BaseStation:
    """The frames of one base station, epoch after epoch."""

    def __init__(self, station_id: int, lat_deg: float, lon_deg: float, height_m: float) -> None:
        self.station_id = station_id
        self._arp = frame_1005(station_id, lat_deg, lon_deg, height_m)
        self.gps = [2, 5, 7, 9, 13, 15, 20, 24, 28, 30]
        self.beidou = [6, 9, 14, 19, 20, 26, 29, 35]

    def epoch(self, t_unix: float) -> list[bytes]:
        """1005 and the MSM4 of the epoch at ``t_unix`` (GPS time of week, ms)."""
        tow_ms = int(round((t_unix + 18.0) * 1000.0)) % (7 * 86400 * 1000)
        return [self._arp, frame_msm4(1074, self.station_id, tow_ms, self.gps, t_unix),
                frame_msm4(1124, self.station_id, tow_ms, self.beidou, t_unix)]
