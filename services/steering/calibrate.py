"""``rowpilot calibrate was FILE.mcap``: measure the wheel-angle sensor's zero offset and gain.

Procedure (docs/steering.md): on open, level ground, record (``rowpilot record``)
while driving slow full circles with the wheel held still at several angles
(both locks, halves, centre: ``was_calibration_plan``), by hand or in auto. Then
run this on the recording. For every stretch where the ECU's reported wheel
angle stays within ``--hold-tolerance-deg`` while the heading turns through at
least ``--min-turn-deg``, the GNSS antenna's track is fitted with a circle; its
radius, moved to the rear-axle centre with the antenna lever arm, gives the true
right-wheel angle by Ackermann (services/steering/core.py); the reported
sensor angle is the mean over the stretch. A straight stretch is a 0 deg point.
A least-squares line through the points gives ``true = gain * sensor + offset``,
refused when it would be a guess (too few points, too small a span, residuals
above 1 deg). Prints the [steering] lines for the vehicle config.
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass
from pathlib import Path

from rowpilot.protocol.angles import wrap_deg
from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import MessageDecodeError
from rowpilot.protocol.keys import Signal, parse_key
from rowpilot.services.runtime.errors import ServiceError
from rowpilot.services.runtime.service import EXIT_CONFIG, EXIT_OK, resolve_config, setup_logging
from rowpilot.services.steering.core import (CalibrationPoint, WasFit, fit_circle, fit_was_calibration,
                                    rear_axle_radius_from_point_radius_m, right_wheel_reference_from_turn_radius_deg)

log = logging.getLogger(__name__)
EXIT_FAILED = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", metavar="WHAT", required=True)
    was = sub.add_parser("was", help="wheel-angle sensor zero offset and gain from a recording of circles")
    was.add_argument("file", metavar="FILE.mcap", help="recording with steer/status and gnss/fix")
    was.add_argument("--hold-tolerance-deg", type=float, default=0.4)
    was.add_argument("--min-turn-deg", type=float, default=270.0, help="heading change a circle must cover")


@dataclass(frozen=True)
class Sample:
    t: float
    wheel_sensor_deg: float
    east_m: float
    north_m: float


@dataclass(frozen=True)
class HeldStretch:
    sensor_deg: float
    true_deg: float
    radius_m: float | None  # None: driven straight
    samples: int


def _heading_change_deg(pts: list[Sample], spacing_m: float = 1.0) -> float:
    """Total turning of the track (unwrapped, positive LEFT), from the bearings of
    displacements at least ``spacing_m`` long (so that RTK noise does not add up)."""
    total = 0.0
    prev = None
    anchor = pts[0]
    for b in pts[1:]:
        de, dn = b.east_m - anchor.east_m, b.north_m - anchor.north_m
        if math.hypot(de, dn) < spacing_m:
            continue
        bearing = math.degrees(math.atan2(de, dn))  # clockwise from north
        if prev is not None:
            total -= wrap_deg(bearing - prev)
        prev = bearing
        anchor = b
    return total


def held_stretches(samples: list[Sample], *, wheelbase_m: float, kingpin_track_m: float, forward_m: float,
                   left_m: float, hold_tolerance_deg: float, min_turn_deg: float) -> list[HeldStretch]:
    """Split the run where the wheel was held still and measure each stretch."""
    out: list[HeldStretch] = []
    start = 0
    for i in range(1, len(samples) + 1):
        window = samples[start:i]
        angles = [s.wheel_sensor_deg for s in window]
        if i < len(samples) and max(angles + [samples[i].wheel_sensor_deg]) - min(
                angles + [samples[i].wheel_sensor_deg]) <= 2 * hold_tolerance_deg:
            continue
        stretch = _measure(window, wheelbase_m, kingpin_track_m, forward_m, left_m, min_turn_deg)
        if stretch is not None:
            out.append(stretch)
        start = i
    return out


def _measure(window: list[Sample], wheelbase_m: float, track_m: float, forward_m: float, left_m: float,
             min_turn_deg: float) -> HeldStretch | None:
    if len(window) < 20:
        return None
    sensor = sum(s.wheel_sensor_deg for s in window) / len(window)
    turn = _heading_change_deg(window)
    length = sum(math.hypot(b.east_m - a.east_m, b.north_m - a.north_m) for a, b in zip(window, window[1:]))
    if abs(turn) < 5.0 and length > 20.0:
        return HeldStretch(sensor, 0.0, None, len(window))  # straight: the true angle is 0
    if abs(turn) < min_turn_deg:
        return None
    circle = fit_circle([(s.east_m, s.north_m) for s in window])
    rear = rear_axle_radius_from_point_radius_m(circle.radius_m, forward_m, left_m, turning_left=turn > 0)
    true = right_wheel_reference_from_turn_radius_deg(rear, wheelbase_m, track_m)
    return HeldStretch(sensor, true, circle.radius_m, len(window))


def samples_from_recording(path: Path, vehicle: str | None) -> list[Sample]:
    """Pair every gnss/fix with the latest steer/status wheel angle before it."""
    from rowpilot.services.recorder.mcapio import RecordingReader

    out: list[Sample] = []
    wheel: float | None = None
    for rec in RecordingReader(path):
        try:
            parsed = parse_key(rec.key)
        except ValueError:
            continue
        if vehicle and parsed.vehicle != vehicle:
            continue
        try:
            if parsed.known is Signal.STEER_STATUS:
                st = m.decode(rec.payload, m.SteerStatus, rec.key)
                wheel = st.wheel_angle_deg
            elif parsed.known is Signal.GNSS_FIX and wheel is not None:
                fix = m.decode(rec.payload, m.GnssFix, rec.key)
                if fix.quality == m.GgaFixQuality.RTK_FIXED and fix.east_m is not None and fix.north_m is not None:
                    out.append(Sample(fix.stamp, wheel, fix.east_m, fix.north_m))
        except MessageDecodeError:
            continue
    return out


def calibrate(samples: list[Sample], *, wheelbase_m: float, kingpin_track_m: float, forward_m: float,
              left_m: float, hold_tolerance_deg: float = 0.4, min_turn_deg: float = 270.0
              ) -> tuple[WasFit, list[HeldStretch]]:
    stretches = held_stretches(samples, wheelbase_m=wheelbase_m, kingpin_track_m=kingpin_track_m,
                               forward_m=forward_m, left_m=left_m, hold_tolerance_deg=hold_tolerance_deg,
                               min_turn_deg=min_turn_deg)
    fit = fit_was_calibration(CalibrationPoint(s.sensor_deg, s.true_deg) for s in stretches)
    return fit, stretches


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        cfg = resolve_config(args, default_kind=m.VehicleKind.WHEELED, only_kind=m.VehicleKind.WHEELED)
        samples = samples_from_recording(Path(args.file), args.vehicle)
        fit, stretches = calibrate(samples, wheelbase_m=cfg.wheeled.wheelbase_m,
                                   kingpin_track_m=cfg.wheeled.kingpin_track_m, forward_m=cfg.antenna.forward_m,
                                   left_m=cfg.antenna.left_m, hold_tolerance_deg=args.hold_tolerance_deg,
                                   min_turn_deg=args.min_turn_deg)
    except ServiceError as err:
        log.error("calibrate was: %s", err)
        return EXIT_FAILED if "calibration" in type(err).__name__.lower() else EXIT_CONFIG
    for s in stretches:
        where = "straight" if s.radius_m is None else f"circle r={s.radius_m:.2f} m"
        print(f"held {s.sensor_deg:+7.2f} deg (sensor) -> {s.true_deg:+7.2f} deg (true), {where}, {s.samples} fixes")
    cal = fit.calibration
    print(f"fit over {fit.points} points, span {fit.span_deg:.1f} deg: rms residual {fit.rms_residual_deg:.3f} deg,"
          f" max {fit.max_residual_deg:.3f} deg")
    print("[steering]")
    print(f"was_zero_offset_deg = {cal.zero_offset_deg:.3f}")
    print(f"was_gain = {cal.gain:.4f}")
    return EXIT_OK
