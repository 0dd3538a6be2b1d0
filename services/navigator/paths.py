"""Paths in the local frame: segments, projection, segment switching, loaders.

Conventions (docs/navigation.md):

* Local frame: east/north metres, x = east, y = north (protocol/geodesy.py).
* Headings: degrees clockwise from north (the compass convention, the orchard
  paper's psi). Internally every angle is a mathematical angle (radians,
  counter-clockwise from east); :func:`heading_to_math_rad` and
  :func:`math_rad_to_heading_deg` are the one place that converts.
* Cross-track error ``xte_m``: signed, POSITIVE when the point is LEFT of the
  path (docs/design.md, nav/state). Curvature: positive for a left (counter-clockwise)
  turn. Steering angles and heading errors are positive left as well, so every
  "signed sideways" quantity in the navigator shares one sign.

A :class:`Path` is a sequence of straight :class:`Segment` s (rows, headland
links: the orchard paper's "sequence of straight segments") and
:class:`ArcSegment` s (the wheeled vehicle's headland turns). Projection is
always relative to ONE current segment, and the segment index only moves
forward, one neighbour at a time (:meth:`Path.project`): in a serpentine,
adjacent rows are 5 m apart and a nearest-segment search would jump between them.
"""

from __future__ import annotations

import bisect
import csv
import enum
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, TypeAlias

from rowpilot.protocol.angles import TWO_PI, heading_to_math_rad, math_rad_to_heading_deg, wrap_deg, wrap_rad
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.services.runtime.errors import ServiceError

__all__ = [
    "ArcSegment",
    "CsvColumns",
    "Path",
    "PathError",
    "PathProjection",
    "PathSegment",
    "Segment",
    "SegmentKind",
    "ab_line",
    "ab_line_from_heading",
    "heading_to_math_rad",
    "load_csv_path",
    "load_geojson_path",
    "load_path",
    "math_rad_to_heading_deg",
    "polyline_path",
    "wrap_deg",
    "wrap_rad",
]

_MIN_LENGTH_M = 1e-6  # shorter segments are degenerate (duplicate waypoints)


class PathError(ServiceError):
    """A path, segment or path file that cannot be used; names the file and line/feature."""


class SegmentKind(str, enum.Enum):
    ROW = "row"
    HEADLAND = "headland"
    TURN = "turn"


# -- angles -------------------------------------------------------------------------


# -- segments -----------------------------------------------------------------------


def _segment_kind(value: SegmentKind | str) -> SegmentKind:
    try:
        return SegmentKind(value)
    except ValueError as err:
        raise PathError(f"segment kind {value!r} must be one of {', '.join(k.value for k in SegmentKind)}") from err


def _check_finite(where: str, **values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise PathError(f"{where}: {name} = {value!r} is not a finite number")


@dataclass(frozen=True)
class Segment:
    """A straight segment from start to end (a row line, a headland link)."""

    start_east_m: float
    start_north_m: float
    end_east_m: float
    end_north_m: float
    kind: SegmentKind = SegmentKind.ROW
    row: int | None = None
    _length_m: float = field(init=False, repr=False, compare=False)
    _ux: float = field(init=False, repr=False, compare=False)
    _uy: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_finite(
            "segment",
            start_east_m=self.start_east_m,
            start_north_m=self.start_north_m,
            end_east_m=self.end_east_m,
            end_north_m=self.end_north_m,
        )
        object.__setattr__(self, "kind", _segment_kind(self.kind))
        dx, dy = self.end_east_m - self.start_east_m, self.end_north_m - self.start_north_m
        length = math.hypot(dx, dy)
        if length < _MIN_LENGTH_M:
            raise PathError(f"segment from ({self.start_east_m}, {self.start_north_m}) has zero length")
        object.__setattr__(self, "_length_m", length)
        object.__setattr__(self, "_ux", dx / length)
        object.__setattr__(self, "_uy", dy / length)

    @property
    def length_m(self) -> float:
        return self._length_m

    @property
    def curvature_1pm(self) -> float:
        return 0.0

    @property
    def start(self) -> tuple[float, float]:
        return (self.start_east_m, self.start_north_m)

    @property
    def end(self) -> tuple[float, float]:
        return (self.end_east_m, self.end_north_m)

    @property
    def heading_deg(self) -> float:
        return math_rad_to_heading_deg(math.atan2(self._uy, self._ux))

    def point_at(self, s_m: float) -> tuple[float, float]:
        """Point at distance ``s_m`` from the start (extrapolated beyond the ends)."""
        return (self.start_east_m + s_m * self._ux, self.start_north_m + s_m * self._uy)

    def angle_at(self, s_m: float) -> float:
        """Math angle of the direction of travel (rad, CCW from east)."""
        return math.atan2(self._uy, self._ux)

    def local_projection(self, east_m: float, north_m: float) -> tuple[float, float]:
        """(distance along from the start, signed xte, + left) of a point.

        xte is the distance to the infinite line through the segment (an AB
        line); the along distance is not clamped, so < 0 before the start and
        > length past the end.
        """
        dx, dy = east_m - self.start_east_m, north_m - self.start_north_m
        along = dx * self._ux + dy * self._uy
        # z of direction x offset: positive when the offset points to the left.
        xte = self._ux * dy - self._uy * dx
        return along, xte


@dataclass(frozen=True)
class ArcSegment:
    """A circular arc: centre, radius, start angle and signed sweep (+ = left/CCW).

    ``start_angle_rad`` is the math angle of the radius from the centre to the
    start point. Build one from a pose with :meth:`from_start`.
    """

    centre_east_m: float
    centre_north_m: float
    radius_m: float
    start_angle_rad: float
    sweep_rad: float
    kind: SegmentKind = SegmentKind.TURN
    row: int | None = None

    def __post_init__(self) -> None:
        _check_finite(
            "arc",
            centre_east_m=self.centre_east_m,
            centre_north_m=self.centre_north_m,
            radius_m=self.radius_m,
            start_angle_rad=self.start_angle_rad,
            sweep_rad=self.sweep_rad,
        )
        object.__setattr__(self, "kind", _segment_kind(self.kind))
        if self.radius_m <= 0.0:
            raise PathError(f"arc radius {self.radius_m} m must be positive")
        if not (0.0 < abs(self.sweep_rad) < TWO_PI) or self.radius_m * abs(self.sweep_rad) < _MIN_LENGTH_M:
            raise PathError(f"arc sweep {math.degrees(self.sweep_rad):.3f} deg must be in (0, 360) deg in magnitude")

    @classmethod
    def from_start(
        cls,
        east_m: float,
        north_m: float,
        heading_deg: float,
        radius_m: float,
        turn_deg: float,
        kind: SegmentKind = SegmentKind.TURN,
        row: int | None = None,
    ) -> ArcSegment:
        """The arc that starts at a pose and turns by ``turn_deg`` (+ left) on ``radius_m``."""
        _check_finite("arc", east_m=east_m, north_m=north_m, heading_deg=heading_deg, turn_deg=turn_deg)
        if radius_m <= 0.0 or not math.isfinite(radius_m):
            raise PathError(f"arc radius {radius_m} m must be positive")
        sign = 1.0 if turn_deg >= 0.0 else -1.0
        theta = heading_to_math_rad(heading_deg)
        # The centre lies on the inside of the turn: left normal for a left turn.
        cx = east_m - sign * radius_m * math.sin(theta)
        cy = north_m + sign * radius_m * math.cos(theta)
        start_angle = math.atan2(north_m - cy, east_m - cx)
        return cls(cx, cy, radius_m, start_angle, math.radians(turn_deg), kind, row)

    @property
    def _sign(self) -> float:
        return 1.0 if self.sweep_rad > 0.0 else -1.0

    @property
    def length_m(self) -> float:
        return self.radius_m * abs(self.sweep_rad)

    @property
    def curvature_1pm(self) -> float:
        return self._sign / self.radius_m

    @property
    def start(self) -> tuple[float, float]:
        return self._on_circle(self.start_angle_rad)

    @property
    def end(self) -> tuple[float, float]:
        return self._on_circle(self.start_angle_rad + self.sweep_rad)

    @property
    def start_heading_deg(self) -> float:
        return math_rad_to_heading_deg(self.angle_at(0.0))

    @property
    def turn_deg(self) -> float:
        return math.degrees(self.sweep_rad)

    def _on_circle(self, phi_rad: float) -> tuple[float, float]:
        return (
            self.centre_east_m + self.radius_m * math.cos(phi_rad),
            self.centre_north_m + self.radius_m * math.sin(phi_rad),
        )

    def point_at(self, s_m: float) -> tuple[float, float]:
        """Point at arc length ``s_m``; beyond the ends, along the end tangents."""
        if s_m < 0.0:
            x, y = self.start
            a = self.angle_at(0.0)
            return (x + s_m * math.cos(a), y + s_m * math.sin(a))
        if s_m > self.length_m:
            x, y = self.end
            a = self.angle_at(self.length_m)
            extra = s_m - self.length_m
            return (x + extra * math.cos(a), y + extra * math.sin(a))
        return self._on_circle(self.start_angle_rad + self._sign * s_m / self.radius_m)

    def angle_at(self, s_m: float) -> float:
        s = min(max(s_m, 0.0), self.length_m)
        phi = self.start_angle_rad + self._sign * s / self.radius_m
        return phi + self._sign * math.pi / 2.0

    def local_projection(self, east_m: float, north_m: float) -> tuple[float, float]:
        """(arc length from the start, signed xte, + left) of a point.

        On the arc's angular extent xte is sign * (radius - distance to the
        centre): the inside of a left turn is its left. Outside the extent the
        point is projected onto the tangent line at the nearer end, matching
        :meth:`point_at`'s extrapolation.
        """
        vx, vy = east_m - self.centre_east_m, north_m - self.centre_north_m
        dist = math.hypot(vx, vy)
        sweep = abs(self.sweep_rad)
        rel = 0.0 if dist == 0.0 else (self._sign * (math.atan2(vy, vx) - self.start_angle_rad)) % TWO_PI
        gap_mid = sweep + 0.5 * (TWO_PI - sweep)  # the unswept gap splits at its middle
        if rel > gap_mid:
            rel -= TWO_PI
        if 0.0 <= rel <= sweep:
            return self.radius_m * rel, self._sign * (self.radius_m - dist)
        if rel < 0.0:
            x0, y0 = self.start
            a, base = self.angle_at(0.0), 0.0
        else:
            x0, y0 = self.end
            a, base = self.angle_at(self.length_m), self.length_m
        ux, uy = math.cos(a), math.sin(a)
        dx, dy = east_m - x0, north_m - y0
        return base + dx * ux + dy * uy, ux * dy - uy * dx


PathSegment: TypeAlias = Segment | ArcSegment
"""A path segment: a straight line or an arc."""


# -- projection ---------------------------------------------------------------------


@dataclass(frozen=True)
class PathProjection:
    """A point projected onto the current segment of a path."""

    segment_index: int
    local_s_m: float  # along the segment from its start (unclamped)
    s_m: float  # along the path: segment start + local_s_m
    east_m: float  # nearest point on the segment (clamped to it)
    north_m: float
    xte_m: float  # signed, + when the point is left of the path
    path_heading_deg: float  # at the nearest point
    curvature_1pm: float  # of the segment, + left
    segment_length_m: float
    path_length_m: float
    kind: SegmentKind
    row: int | None
    last_segment: bool

    @property
    def path_angle_rad(self) -> float:
        return heading_to_math_rad(self.path_heading_deg)

    @property
    def distance_to_segment_end_m(self) -> float:
        """Along-track distance left on the current segment (< 0 once past its end)."""
        return self.segment_length_m - self.local_s_m

    @property
    def past_end(self) -> bool:
        return self.local_s_m >= self.segment_length_m

    @property
    def on_segment(self) -> bool:
        """The point projects inside the segment's extent (not before or past it)."""
        return 0.0 <= self.local_s_m <= self.segment_length_m

    @property
    def progress(self) -> float:
        """Fraction of the whole path behind the projection, in [0, 1]."""
        return min(max(self.s_m / self.path_length_m, 0.0), 1.0)

    def heading_error_deg(self, heading_deg: float) -> float:
        """Vehicle heading relative to the path, + when it points LEFT of the path.

        Compass headings grow clockwise, so a left (CCW) deviation is
        path heading minus vehicle heading.
        """
        return wrap_deg(self.path_heading_deg - heading_deg)


@dataclass(frozen=True)
class Path:
    """Segments in travel order, with cumulative distances."""

    segments: tuple[PathSegment, ...]
    _starts_m: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _length_m: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        segments = tuple(self.segments)
        if not segments:
            raise PathError("a path needs at least one segment")
        object.__setattr__(self, "segments", segments)
        starts, total = [], 0.0
        for seg in segments:
            starts.append(total)
            total += seg.length_m
        object.__setattr__(self, "_starts_m", tuple(starts))
        object.__setattr__(self, "_length_m", total)

    def __len__(self) -> int:
        return len(self.segments)

    @property
    def length_m(self) -> float:
        return self._length_m

    def segment_start_m(self, index: int) -> float:
        return self._starts_m[index]

    def index_at(self, s_m: float) -> int:
        """Index of the segment containing path distance ``s_m`` (clamped to the path)."""
        return max(0, min(bisect.bisect_right(self._starts_m, s_m) - 1, len(self.segments) - 1))

    def point_at(self, s_m: float) -> tuple[float, float]:
        """Point at path distance ``s_m``; before the start / past the end along the end tangents."""
        i = self.index_at(s_m)
        return self.segments[i].point_at(s_m - self._starts_m[i])

    def heading_at(self, s_m: float) -> float:
        i = self.index_at(s_m)
        return math_rad_to_heading_deg(self.segments[i].angle_at(s_m - self._starts_m[i]))

    def curvature_at(self, s_m: float) -> float:
        """Curvature (+ left) at path distance ``s_m``; 0 beyond the ends."""
        if s_m < 0.0 or s_m > self._length_m:
            return 0.0
        return self.segments[self.index_at(s_m)].curvature_1pm

    def project_on(self, index: int, east_m: float, north_m: float) -> PathProjection:
        """Project a point onto segment ``index`` (no switching)."""
        if not 0 <= index < len(self.segments):
            raise PathError(f"segment index {index} outside 0..{len(self.segments) - 1}")
        seg = self.segments[index]
        local_s, xte = seg.local_projection(east_m, north_m)
        clamped = min(max(local_s, 0.0), seg.length_m)
        foot_e, foot_n = seg.point_at(clamped)
        return PathProjection(
            segment_index=index,
            local_s_m=local_s,
            s_m=self._starts_m[index] + local_s,
            east_m=foot_e,
            north_m=foot_n,
            xte_m=xte,
            path_heading_deg=math_rad_to_heading_deg(seg.angle_at(clamped)),
            curvature_1pm=seg.curvature_1pm,
            segment_length_m=seg.length_m,
            path_length_m=self._length_m,
            kind=seg.kind,
            row=seg.row,
            last_segment=index == len(self.segments) - 1,
        )

    def project(
        self,
        east_m: float,
        north_m: float,
        segment_index: int = 0,
        switch_window_m: float = 1.0,
        max_advance: int = 4,
    ) -> PathProjection:
        """Project onto the current segment, advancing to the next when it is passed.

        The switching rule never looks back and only ever compares the current
        segment with its successor, so a point can never jump to a row 5 m away
        (that row is at least one headland segment further on):

        * the projection has passed the current segment's end, or
        * within ``switch_window_m`` of the end, the point projects inside the
          next segment and is nearer to it (a vehicle cutting a corner).

        Up to ``max_advance`` segments are passed in one call (short segments at
        speed).
        """
        proj = self.project_on(segment_index, east_m, north_m)
        for _ in range(max_advance):
            if proj.last_segment:
                break
            nxt = self.project_on(proj.segment_index + 1, east_m, north_m)
            if not _should_advance(proj, nxt, switch_window_m):
                break
            proj = nxt
        return proj

    def acquire(
        self,
        east_m: float,
        north_m: float,
        heading_deg: float,
        max_heading_error_deg: float = 60.0,
        max_xte_m: float = 2.5,
    ) -> int | None:
        """Index of the segment a vehicle at this pose is most plausibly on.

        For starting or resuming a mission: among the segments the point
        projects inside, within ``max_xte_m`` and whose direction agrees with
        the heading, the one with the smallest |xte|. None if there is none.
        """
        best: tuple[float, int] | None = None
        for i in range(len(self.segments)):
            proj = self.project_on(i, east_m, north_m)
            if (
                not proj.on_segment
                or abs(proj.xte_m) > max_xte_m
                or abs(proj.heading_error_deg(heading_deg)) > max_heading_error_deg
            ):
                continue
            if best is None or abs(proj.xte_m) < best[0]:
                best = (abs(proj.xte_m), i)
        return None if best is None else best[1]


def _should_advance(cur: PathProjection, nxt: PathProjection, switch_window_m: float) -> bool:
    if cur.past_end:
        return True
    return (
        cur.distance_to_segment_end_m <= switch_window_m
        and nxt.on_segment
        and abs(nxt.xte_m) < abs(cur.xte_m)
    )


# -- constructors -------------------------------------------------------------------


def ab_line(
    a: tuple[float, float],
    b: tuple[float, float],
    extend_m: float = 0.0,
    row: int | None = 0,
) -> Path:
    """A path of one row segment from A to B, optionally extended at both ends."""
    _check_finite("AB line", a_east=a[0], a_north=a[1], b_east=b[0], b_north=b[1], extend_m=extend_m)
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    if length < _MIN_LENGTH_M:
        raise PathError("AB line: A and B are the same point")
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    start = (a[0] - extend_m * ux, a[1] - extend_m * uy)
    end = (b[0] + extend_m * ux, b[1] + extend_m * uy)
    return Path((Segment(*start, *end, SegmentKind.ROW, row),))


def ab_line_from_heading(
    a: tuple[float, float],
    heading_deg: float,
    length_m: float,
    row: int | None = 0,
) -> Path:
    """A path of one row segment from A along a compass heading."""
    if not (length_m > 0.0 and math.isfinite(length_m)):
        raise PathError(f"AB line: length {length_m} m must be positive")
    theta = heading_to_math_rad(heading_deg)
    return ab_line(a, (a[0] + length_m * math.cos(theta), a[1] + length_m * math.sin(theta)), row=row)


def polyline_path(
    points: Sequence[tuple[float, float]],
    kinds: Sequence[SegmentKind] | None = None,
    rows: Sequence[int | None] | None = None,
    where: str = "polyline",
) -> Path:
    """Straight segments through waypoints; segment i takes kinds[i] and rows[i].

    Consecutive duplicate waypoints (a receiver logging while standing still)
    are dropped. Defaults: every segment a row, row 0 (a single guidance line).
    """
    kept: list[tuple[int, tuple[float, float]]] = []
    for i, point in enumerate(points):
        if kept and math.hypot(point[0] - kept[-1][1][0], point[1] - kept[-1][1][1]) < _MIN_LENGTH_M:
            continue
        kept.append((i, point))
    segments = []
    for (i, a), (_j, b) in zip(kept, kept[1:]):
        kind = SegmentKind(kinds[i]) if kinds is not None else SegmentKind.ROW
        row = rows[i] if rows is not None else (0 if kind is SegmentKind.ROW else None)
        segments.append(Segment(a[0], a[1], b[0], b[1], kind, row))
    if not segments:
        raise PathError(f"{where}: needs at least two distinct points")
    return Path(tuple(segments))


# -- loaders ------------------------------------------------------------------------


class CsvColumns(str, enum.Enum):
    """What the two coordinate columns of a header-less CSV are."""

    EAST_NORTH = "east,north"
    LAT_LON = "lat,lon"


_LAT_NAMES = {"lat", "latitude", "lat_deg"}
_LON_NAMES = {"lon", "lng", "long", "longitude", "lon_deg"}
_EAST_NAMES = {"east", "east_m", "e", "x"}
_NORTH_NAMES = {"north", "north_m", "n", "y"}
_ALT_NAMES = {"alt", "alt_m", "altitude", "height", "height_m", "h"}


@dataclass(frozen=True)
class _CsvLayout:
    columns: CsvColumns
    first: int  # index of lat or east
    second: int  # index of lon or north
    alt: int | None = None
    kind: int | None = None
    row: int | None = None


def _split_csv_line(line: str) -> list[str]:
    for delimiter in (",", ";", "\t"):
        if delimiter in line:
            return [f.strip() for f in next(csv.reader([line], delimiter=delimiter))]
    return line.split()


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _layout_from_header(fields: list[str], where: str) -> _CsvLayout:
    names = [f.strip().lower() for f in fields]

    def find(candidates: set[str]) -> int | None:
        hits = [i for i, n in enumerate(names) if n in candidates]
        return hits[0] if hits else None

    east, north, lat, lon = find(_EAST_NAMES), find(_NORTH_NAMES), find(_LAT_NAMES), find(_LON_NAMES)
    extra = {"alt": find(_ALT_NAMES), "kind": find({"kind"}), "row": find({"row"})}
    # Local metres are used as they are when both are present (no conversion error).
    if east is not None and north is not None:
        return _CsvLayout(CsvColumns.EAST_NORTH, east, north, **extra)
    if lat is not None and lon is not None:
        return _CsvLayout(CsvColumns.LAT_LON, lat, lon, **extra)
    raise PathError(f"{where}: header {fields!r} names neither lat,lon nor east,north columns")


def _parse_kind(text: str, where: str) -> SegmentKind:
    try:
        return SegmentKind(text.strip().lower())
    except ValueError as err:
        allowed = ", ".join(k.value for k in SegmentKind)
        raise PathError(f"{where}: kind {text!r} must be one of {allowed}") from err


def _parse_row(text: str, where: str) -> int | None:
    text = text.strip()
    if text == "":
        return None
    try:
        row = int(text)
    except ValueError as err:
        raise PathError(f"{where}: row {text!r} is not an integer") from err
    if row < 0:
        raise PathError(f"{where}: row {row} must not be negative")
    return row


def _to_local(frame: LocalFrame, lat: float, lon: float, alt: float | None, where: str) -> tuple[float, float]:
    try:
        east, north, _up = frame.to_enu(lat, lon, frame.origin_alt_m if alt is None else alt)
    except ValueError as err:
        raise PathError(f"{where}: {err}") from err
    return east, north


def load_csv_path(
    file: str | FilePath,
    frame: LocalFrame | None = None,
    columns: CsvColumns = CsvColumns.EAST_NORTH,
) -> Path:
    """A polyline path from a CSV of waypoints.

    The first non-blank, non-``#`` line is a header if any of its fields is not
    a number; recognised names: lat/latitude/lat_deg, lon/lng/longitude/lon_deg,
    east/east_m/e/x, north/north_m/n/y, optional alt, kind (row|headland|turn)
    and row (the segment from a waypoint to the next takes the waypoint's kind
    and row). Without a header the first two columns are ``columns``. lat/lon
    need ``frame`` (the GNSS origin). Errors name the file and the line.
    """
    file = FilePath(file)
    text = _read_text(file)
    layout: _CsvLayout | None = None
    points: list[tuple[float, float]] = []
    kinds: list[SegmentKind] = []
    rows: list[int | None] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{file}: line {number}"
        fields = _split_csv_line(line)
        if layout is None:
            # Header detection: a data line starts with two numbers.
            if len(fields) < 2 or not (_is_number(fields[0]) and _is_number(fields[1])):
                layout = _layout_from_header(fields, where)
                continue
            layout = _CsvLayout(columns, 0, 1)
        point, kind, row = _csv_waypoint(fields, layout, frame, where)
        points.append(point)
        kinds.append(kind)
        rows.append(row)
    if layout is None or not points:
        raise PathError(f"{file}: no waypoints")
    return polyline_path(points, kinds, rows, where=str(file))


def _csv_waypoint(
    fields: list[str], layout: _CsvLayout, frame: LocalFrame | None, where: str
) -> tuple[tuple[float, float], SegmentKind, int | None]:
    def get(index: int | None) -> str:
        return fields[index] if index is not None and index < len(fields) else ""

    if len(fields) <= max(layout.first, layout.second):
        raise PathError(f"{where}: expected at least {max(layout.first, layout.second) + 1} fields, got {len(fields)}")
    try:
        first, second = float(fields[layout.first]), float(fields[layout.second])
        alt = float(get(layout.alt)) if get(layout.alt) else None
    except ValueError as err:
        raise PathError(f"{where}: not a number ({err})") from err
    if not (math.isfinite(first) and math.isfinite(second)):
        raise PathError(f"{where}: coordinates must be finite numbers")
    kind = _parse_kind(get(layout.kind), where) if get(layout.kind) else SegmentKind.ROW
    # Without a row column a row waypoint is row 0 (one guidance line); others have none.
    row: int | None = 0 if kind is SegmentKind.ROW else None
    if layout.row is not None:
        row = _parse_row(get(layout.row), where)
    if layout.columns is CsvColumns.EAST_NORTH:
        return (first, second), kind, row
    if frame is None:
        raise PathError(f"{where}: lat/lon waypoints need the local frame origin (gnss.origin_lat_deg/lon_deg)")
    return _to_local(frame, first, second, alt, where), kind, row


def load_geojson_path(file: str | FilePath, frame: LocalFrame) -> Path:
    """A path from GeoJSON LineString / MultiLineString geometries (RFC 7946).

    Accepts a FeatureCollection, a Feature or a bare geometry. Coordinates are
    [lon, lat] or [lon, lat, alt] (GeoJSON's order, longitude first). Each line
    becomes a sequence of segments with the feature's ``kind`` and ``row``
    properties (default: row, numbered in file order); consecutive lines that
    do not touch are joined by a headland link. Errors name the file and the
    feature (``features[i]``) and coordinate.
    """
    file = FilePath(file)
    text = _read_text(file)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise PathError(f"{file}: not valid JSON: {err.msg} at line {err.lineno} column {err.colno}") from err
    lines = list(_geojson_lines(doc, str(file)))
    if not lines:
        raise PathError(f"{file}: no LineString or MultiLineString geometry")
    segments: list[Segment] = []
    next_row = 0
    for where, coords, props in lines:
        kind = _parse_kind(str(props.get("kind", "row")), where)
        row_prop = props.get("row")
        if row_prop is not None and (isinstance(row_prop, bool) or not isinstance(row_prop, int) or row_prop < 0):
            raise PathError(f"{where}: properties.row {row_prop!r} must be a non-negative integer")
        row = row_prop if row_prop is not None else (next_row if kind is SegmentKind.ROW else None)
        if kind is SegmentKind.ROW and row is not None:
            next_row = row + 1
        points = [_geojson_point(c, f"{where}.coordinates[{i}]", frame) for i, c in enumerate(coords)]
        line = polyline_path(points, [kind] * len(points), [row] * len(points), where=where).segments
        if segments:
            gap_from, gap_to = segments[-1].end, line[0].start
            if math.hypot(gap_to[0] - gap_from[0], gap_to[1] - gap_from[1]) >= _MIN_LENGTH_M:
                segments.append(Segment(*gap_from, *gap_to, SegmentKind.HEADLAND, None))
        segments.extend(line)  # type: ignore[arg-type]
    return Path(tuple(segments))


def _geojson_lines(doc: Any, source: str) -> Iterable[tuple[str, list[Any], dict[str, Any]]]:
    if not isinstance(doc, dict):
        raise PathError(f"{source}: top level must be a GeoJSON object")
    kind = doc.get("type")
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise PathError(f"{source}: FeatureCollection without a 'features' list")
        for i, feature in enumerate(features):
            yield from _feature_lines(feature, f"{source}: features[{i}]")
    elif kind == "Feature":
        yield from _feature_lines(doc, f"{source}: feature")
    else:
        yield from _geometry_lines(doc, f"{source}: geometry", {})


def _feature_lines(feature: Any, where: str) -> Iterable[tuple[str, list[Any], dict[str, Any]]]:
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise PathError(f"{where}: not a GeoJSON Feature")
    props = feature.get("properties") or {}
    if not isinstance(props, dict):
        raise PathError(f"{where}: properties must be an object")
    yield from _geometry_lines(feature.get("geometry"), f"{where}.geometry", props)


def _geometry_lines(geom: Any, where: str, props: dict[str, Any]) -> Iterable[tuple[str, list[Any], dict[str, Any]]]:
    if not isinstance(geom, dict):
        raise PathError(f"{where}: missing geometry object")
    kind, coords = geom.get("type"), geom.get("coordinates")
    if kind == "LineString":
        if not isinstance(coords, list):
            raise PathError(f"{where}: LineString coordinates must be a list")
        yield where, coords, props
    elif kind == "MultiLineString":
        if not isinstance(coords, list):
            raise PathError(f"{where}: MultiLineString coordinates must be a list")
        for i, line in enumerate(coords):
            if not isinstance(line, list):
                raise PathError(f"{where}.coordinates[{i}]: must be a list of positions")
            yield f"{where}.coordinates[{i}]", line, props
    else:
        raise PathError(f"{where}: geometry type {kind!r} is not LineString or MultiLineString")


def _geojson_point(position: Any, where: str, frame: LocalFrame) -> tuple[float, float]:
    if (
        not isinstance(position, list)
        or len(position) not in (2, 3)
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in position)
    ):
        raise PathError(f"{where}: expected [lon, lat] or [lon, lat, alt] numbers, got {position!r}")
    lon, lat = float(position[0]), float(position[1])
    alt = float(position[2]) if len(position) == 3 else None
    return _to_local(frame, lat, lon, alt, where)


def load_path(file: str | FilePath, frame: LocalFrame | None = None) -> Path:
    """Load a waypoint CSV (``.csv``, ``.txt``) or GeoJSON (``.geojson``, ``.json``)."""
    file = FilePath(file)
    suffix = file.suffix.lower()
    if suffix in (".geojson", ".json"):
        if frame is None:
            raise PathError(f"{file}: GeoJSON is lon/lat; the local frame origin is needed")
        return load_geojson_path(file, frame)
    if suffix in (".csv", ".txt"):
        return load_csv_path(file, frame)
    raise PathError(f"{file}: unknown path file type {suffix!r} (use .csv or .geojson)")


def _read_text(file: FilePath) -> str:
    try:
        return file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise PathError(f"{file}: cannot read: {err}") from err
