"""Curved lines as arc chains: AB curves, contour passes, rounded headland passes.

A recorded drive or a drawn polyline is resampled every ``spacing_m`` along its
length and each step becomes a circular arc from one sample to the next whose
curvature is the mean of the discrete curvatures at its two ends (the turn
between the neighbouring chords over their mean length). Arcs through
consecutive samples with those curvatures meet with heading jumps of
(k[i+1] - k[i]) * ds / 2: nothing on a constant-curvature curve, a few
hundredths of a degree where the curvature changes, so the chain is
tangent-continuous in practice and its piecewise-constant curvature is what the
controllers' feed-forward reads (docs/navigation.md, "Curved lines").

Pure Python (the navigator's base install): no numpy, no shapely.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from rowpilot.services.navigator.paths import ArcSegment, PathError, PathSegment, Segment, SegmentKind

__all__ = ["arc_chain", "resample"]

_STRAIGHT_1PM = 1e-5  # curvature below this: a straight segment (radius > 100 km)


def resample(points: Sequence[tuple[float, float]], spacing_m: float) -> list[tuple[float, float]]:
    """Points every ``spacing_m`` along the polyline (the last step shortened to end on the last point)."""
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise PathError(f"curve: spacing {spacing_m!r} m must be a positive number")
    pts = []
    for p in points:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            raise PathError(f"curve: point {p!r} is not finite")
        if not pts or math.dist(p, pts[-1]) > 1e-9:
            pts.append((float(p[0]), float(p[1])))
    if len(pts) < 2:
        raise PathError("curve: needs at least two distinct points")
    cum = [0.0]
    for a, b in zip(pts, pts[1:]):
        cum.append(cum[-1] + math.dist(a, b))
    total = cum[-1]
    n = max(1, round(total / spacing_m))
    step = total / n
    out = [pts[0]]
    j = 0
    for i in range(1, n):
        s = i * step
        while cum[j + 1] < s:
            j += 1
        f = (s - cum[j]) / (cum[j + 1] - cum[j])
        a, b = pts[j], pts[j + 1]
        out.append((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])))
    out.append(pts[-1])
    return out


def _turn(a, b, c) -> float:
    h1 = math.atan2(b[1] - a[1], b[0] - a[0])
    h2 = math.atan2(c[1] - b[1], c[0] - b[0])
    return math.remainder(h2 - h1, 2.0 * math.pi)


def arc_chain(points: Sequence[tuple[float, float]], spacing_m: float = 0.5,
              kind: SegmentKind = SegmentKind.ROW, row: int | None = 0, smooth: int = 1,
              resampled: bool = False) -> list[PathSegment]:
    """The polyline as arcs (and straights) between samples ``spacing_m`` apart.

    ``smooth``: half-width of the moving average applied to the curvatures (in
    samples; 0 for none) so that a digitised or recorded line's noise and a
    buffer's chords do not show as curvature spikes. ``resampled``: the points
    are already evenly spaced.
    """
    pts = list(points) if resampled else resample(points, spacing_m)
    n = len(pts)
    if n == 2:
        return [Segment(*pts[0], *pts[1], kind, row)]
    # Discrete curvature at each interior vertex: turn over the mean of the two chords.
    k_vertex = [0.0] * n
    for i in range(1, n - 1):
        length = 0.5 * (math.dist(pts[i - 1], pts[i]) + math.dist(pts[i], pts[i + 1]))
        k_vertex[i] = _turn(pts[i - 1], pts[i], pts[i + 1]) / length
    k_vertex[0], k_vertex[-1] = k_vertex[1], k_vertex[-2]
    if smooth > 0:
        k_vertex = [sum(k_vertex[max(0, i - smooth):i + smooth + 1]) / len(k_vertex[max(0, i - smooth):i + smooth + 1])
                    for i in range(n)]
    out: list[PathSegment] = []
    for i in range(n - 1):
        a, b = pts[i], pts[i + 1]
        chord = math.dist(a, b)
        k = 0.5 * (k_vertex[i] + k_vertex[i + 1])
        # An arc through both ends needs |k| * chord / 2 <= 1 (at most a half circle).
        if abs(k) < _STRAIGHT_1PM or abs(k) * chord >= 1.999:
            out.append(Segment(*a, *b, kind, row))
            continue
        half = math.asin(abs(k) * chord / 2.0)  # half the arc's turn
        sweep = math.copysign(2.0 * half, k)
        chord_angle = math.atan2(b[1] - a[1], b[0] - a[0])
        start_heading = 90.0 - math.degrees(chord_angle - sweep / 2.0)
        arc = ArcSegment.from_start(a[0], a[1], start_heading, 1.0 / abs(k), math.degrees(sweep), kind, row)
        out.append(arc)
    return out
