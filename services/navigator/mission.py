"""Mission files: the local-frame origin, the plan parameters and the segments, as JSON.

Format (``"format": "rowpilot-mission"``, ``"version": 1``)::

    {"format": "rowpilot-mission", "version": 1, "mission_id": "cherry-3",
     "origin": {"lat_deg": 40.1, "lon_deg": 116.2, "alt_m": 50.0},      # or null
     "plan": {"a_east_m": 0, ..., "side": "right", "vehicle_kind": "tracked"},  # or null
     "segments": [
       {"type": "line", "kind": "row", "row": 0, "start_m": [0, 0], "end_m": [0, 70]},
       {"type": "arc", "kind": "turn", "row": null, "start_m": [0, 70],
        "start_heading_deg": 0, "radius_m": 4.5, "turn_deg": -90},
       {"type": "curve", "kind": "row", "row": 1, "points_m": [[9, 79], [12, 70], ...],
        "spacing_m": 0.5}]}

A ``curve`` (an AB curve: a recorded drive or a drawn polyline) is loaded as an
arc chain (services/navigator/curves.py): resampled every ``spacing_m`` and each
step an arc of the local curvature, so the controllers see its curvature.

The segments are authoritative (a plan may have been edited by hand after it
was generated); a file with a plan and no segments is generated from the plan.
Arcs are written as a start pose and a turn (+ left) so that the file reads in
the navigator's conventions. Decoding uses msgspec (types, unknown keys refused,
the offending JSON path reported); every error is a :class:`MissionError` that
names the file.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path as FilePath

import msgspec

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.messages import NavPlan, VehicleKind
from rowpilot.services.navigator.curves import arc_chain
from rowpilot.services.navigator.paths import ArcSegment, Path, PathError, PathSegment, Segment, SegmentKind
from rowpilot.services.navigator.plans import FieldPlan, PlanError, PlanParams, Side, plan_field, to_nav_plan
from rowpilot.services.runtime.errors import ServiceError

__all__ = [
    "FORMAT",
    "VERSION",
    "Mission",
    "MissionError",
    "load_mission",
    "mission_from_json",
    "mission_from_plan",
    "mission_to_json",
    "save_mission",
]

FORMAT = "rowpilot-mission"
VERSION = 1


class MissionError(ServiceError):
    """A mission file that cannot be read, decoded or turned into a path."""


@dataclass(frozen=True)
class Mission:
    mission_id: str
    path: Path
    origin: LocalFrame | None = None
    plan: PlanParams | None = None
    # The line's nudge (supervisor/line_shift, through the supervisor's checks): the whole path is driven
    # moved by this; the segments stay as planned, so a return needs nothing else.
    nudge_east_m: float = 0.0
    nudge_north_m: float = 0.0

    def nav_plan(self, stamp: float) -> NavPlan:
        """The nav/plan message for monitors."""
        return to_nav_plan(
            self.path,
            self.mission_id,
            stamp,
            None if self.origin is None else self.origin.origin_lat_deg,
            None if self.origin is None else self.origin.origin_lon_deg,
        )


def mission_from_plan(plan: FieldPlan, mission_id: str, origin: LocalFrame | None = None) -> Mission:
    return Mission(mission_id, plan.path, origin, plan.params)


# -- file schema (private) ------------------------------------------------------------------

_Point = tuple[float, float]


class _Origin(msgspec.Struct, forbid_unknown_fields=True):
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


class _Plan(msgspec.Struct, forbid_unknown_fields=True):
    a_east_m: float
    a_north_m: float
    b_east_m: float
    b_north_m: float
    row_spacing_m: float
    row_count: int
    side: Side
    vehicle_kind: VehicleKind
    headland_width_m: float = 8.0
    headland_offset_m: float = 2.0
    min_turn_radius_m: float = 4.5


class _Line(msgspec.Struct, tag_field="type", tag="line", forbid_unknown_fields=True):
    kind: SegmentKind
    start_m: _Point
    end_m: _Point
    row: int | None = None


class _Arc(msgspec.Struct, tag_field="type", tag="arc", forbid_unknown_fields=True):
    kind: SegmentKind
    start_m: _Point
    start_heading_deg: float
    radius_m: float
    turn_deg: float
    row: int | None = None


class _Curve(msgspec.Struct, tag_field="type", tag="curve", forbid_unknown_fields=True):
    kind: SegmentKind
    points_m: list[_Point]
    row: int | None = None
    spacing_m: float = 0.5


class _Nudge(msgspec.Struct, forbid_unknown_fields=True):
    east_m: float
    north_m: float


class _MissionDoc(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    format: str = FORMAT
    version: int = VERSION
    mission_id: str
    origin: _Origin | None = None
    plan: _Plan | None = None
    nudge: _Nudge | None = None
    segments: list[_Line | _Arc | _Curve] = []


# -- encode --------------------------------------------------------------------------------


def _segment_doc(seg: PathSegment) -> _Line | _Arc:
    if isinstance(seg, Segment):
        return _Line(kind=seg.kind, start_m=seg.start, end_m=seg.end, row=seg.row)
    return _Arc(
        kind=seg.kind,
        start_m=seg.start,
        start_heading_deg=seg.start_heading_deg,
        radius_m=seg.radius_m,
        turn_deg=seg.turn_deg,
        row=seg.row,
    )


def mission_to_json(mission: Mission) -> bytes:
    origin = None
    if mission.origin is not None:
        o = mission.origin
        origin = _Origin(o.origin_lat_deg, o.origin_lon_deg, o.origin_alt_m)
    plan = None if mission.plan is None else _Plan(**asdict(mission.plan))
    doc = _MissionDoc(
        mission_id=mission.mission_id,
        origin=origin,
        plan=plan,
        nudge=(None if mission.nudge_east_m == 0.0 and mission.nudge_north_m == 0.0
               else _Nudge(mission.nudge_east_m, mission.nudge_north_m)),
        segments=[_segment_doc(s) for s in mission.path.segments],
    )
    return msgspec.json.format(msgspec.json.encode(doc), indent=2) + b"\n"


def save_mission(mission: Mission, file: str | FilePath) -> None:
    """Write atomically (temporary file in the same directory, then rename)."""
    file = FilePath(file)
    data = mission_to_json(mission)
    try:
        fd, tmp = tempfile.mkstemp(prefix=file.name + ".", suffix=".tmp", dir=file.parent or ".")
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            os.replace(tmp, file)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError as err:
        raise MissionError(f"{file}: cannot write mission: {err}") from err


# -- decode --------------------------------------------------------------------------------


def mission_from_json(data: bytes | str, source: str = "<mission>") -> Mission:
    try:
        doc = msgspec.json.decode(data, type=_MissionDoc)
    except msgspec.ValidationError as err:
        raise MissionError(f"{source}: {err}") from err
    except msgspec.DecodeError as err:
        raise MissionError(f"{source}: not valid JSON: {err}") from err
    if doc.format != FORMAT:
        raise MissionError(f"{source}: format {doc.format!r} is not {FORMAT!r}")
    if doc.version != VERSION:
        raise MissionError(f"{source}: mission file version {doc.version} not supported (only {VERSION})")
    origin = None
    if doc.origin is not None:
        try:
            origin = LocalFrame(doc.origin.lat_deg, doc.origin.lon_deg, doc.origin.alt_m)
        except ValueError as err:
            raise MissionError(f"{source}: origin: {err}") from err
    plan = None
    if doc.plan is not None:
        try:
            plan = PlanParams(**msgspec.structs.asdict(doc.plan))
        except PlanError as err:
            raise MissionError(f"{source}: {err}") from err
    if doc.segments:
        path = _path_from_docs(doc.segments, source)
    elif plan is not None:
        try:
            path = plan_field(plan).path
        except PlanError as err:
            raise MissionError(f"{source}: {err}") from err
    else:
        raise MissionError(f"{source}: a mission needs segments or a plan")
    nudge = doc.nudge or _Nudge(0.0, 0.0)
    if not (math.isfinite(nudge.east_m) and math.isfinite(nudge.north_m)) or max(abs(nudge.east_m),
                                                                                   abs(nudge.north_m)) > 10.0:
        raise MissionError(f"{source}: nudge ({nudge.east_m}, {nudge.north_m}) m must be finite and within 10 m")
    return Mission(doc.mission_id, path, origin, plan, nudge.east_m, nudge.north_m)


def _path_from_docs(docs: list[_Line | _Arc | _Curve], source: str) -> Path:
    segments: list[PathSegment] = []
    for i, d in enumerate(docs):
        if d.row is not None and d.row < 0:
            raise MissionError(f"{source}: segments[{i}].row = {d.row} must not be negative")
        try:
            if isinstance(d, _Line):
                segments.append(Segment(*d.start_m, *d.end_m, d.kind, d.row))
            elif isinstance(d, _Curve):
                if not 0.05 <= d.spacing_m <= 10.0:
                    raise PathError(f"spacing_m = {d.spacing_m} must be in [0.05, 10] m")
                segments.extend(arc_chain(d.points_m, d.spacing_m, d.kind, d.row))
            else:
                segments.append(
                    ArcSegment.from_start(*d.start_m, d.start_heading_deg, d.radius_m, d.turn_deg, d.kind, d.row)
                )
        except PathError as err:
            raise MissionError(f"{source}: segments[{i}]: {err}") from err
    return Path(tuple(segments))


def load_mission(file: str | FilePath) -> Mission:
    file = FilePath(file)
    try:
        data = file.read_bytes()
    except OSError as err:
        raise MissionError(f"{file}: cannot read mission: {err.strerror or err}") from err
    return mission_from_json(data, str(file))
