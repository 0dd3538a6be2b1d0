"""Foxglove channels of a recording, derived from the rowpilot ones. Pure.

Foxglove draws a map, a 3D scene and a plan only for channels with its own
schema names. Beside the raw rowpilot channels (which stay exactly as
published), ``rowpilot record`` therefore writes, per vehicle:

| topic | schema | from |
| --- | --- | --- |
| ``foxglove/<vehicle>/fix`` | ``foxglove.LocationFix`` | every ``gnss/fix``: latitude, longitude, altitude; the ENU covariance from GST (the error ellipse when the receiver gives it, else the per-axis sigmas); heading and ENU velocity when known |
| ``foxglove/<vehicle>/plan`` | ``foxglove.GeoJSON`` | ``nav/plan`` (when its content changes): every segment a LineString in WGS-84 about the plan's origin, ``kind``, ``row`` and a map style |
| ``foxglove/<vehicle>/tf`` | ``foxglove.FrameTransform`` | every ``gnss/fix`` with local coordinates: ``<vehicle>/local`` (ENU about the configured origin, metres) to ``<vehicle>/gnss`` (the antenna), rotated by the latest heading |

Message encoding ``json``, schema encoding ``jsonschema``, the schema data
Foxglove's own JSON schemas (``foxglove_schemas/``, from the ``@foxglove/schemas``
package, MIT: see the README there); tests validate every message against them.
Times are the source message's ``stamp`` (wall clock). The reader
(:class:`~rowpilot.services.recorder.mcapio.RecordingReader`) skips these channels
unless asked for them, so replay and report see the recording as published.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, Final

from rowpilot.protocol import messages as m
from rowpilot.protocol.errors import InvalidKeyError, MessageDecodeError
from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.protocol.keys import Signal, parse_key

SCHEMA_DIR: Final = Path(__file__).resolve().parent / "foxglove_schemas"
ROOT: Final = "foxglove"
LOCATION_FIX: Final = "foxglove.LocationFix"
GEOJSON: Final = "foxglove.GeoJSON"
FRAME_TRANSFORM: Final = "foxglove.FrameTransform"
SCHEMA_FILES: Final[dict[str, str]] = {LOCATION_FIX: "LocationFix.json", GEOJSON: "GeoJSON.json",
                                       FRAME_TRANSFORM: "FrameTransform.json"}
# A heading older than this (by the messages' stamps) is not used for a fix.
HEADING_MAX_AGE_S: Final = 1.0

# foxglove.PositionCovarianceType
COVARIANCE_UNKNOWN, COVARIANCE_APPROXIMATED, COVARIANCE_DIAGONAL_KNOWN, COVARIANCE_KNOWN = 0, 1, 2, 3


@cache
def schema(name: str) -> bytes:
    """Foxglove's JSON schema of ``name`` (e.g. ``foxglove.LocationFix``)."""
    return (SCHEMA_DIR / SCHEMA_FILES[name]).read_bytes()


def is_derived_schema(name: str) -> bool:
    return name.startswith("foxglove.")


@dataclass(frozen=True)
class Derived:
    """One Foxglove message: its topic, schema name and JSON payload."""

    topic: str
    schema: str
    payload: bytes


def topic(vehicle: str, name: str) -> str:
    return f"{ROOT}/{vehicle}/{name}"


def timestamp(stamp_s: float) -> dict[str, int]:
    """UNIX seconds -> Foxglove's ``{"sec", "nsec"}``."""
    stamp_s = max(0.0, stamp_s)
    sec = math.floor(stamp_s)
    nsec = int(round((stamp_s - sec) * 1e9))  # the fraction alone: no float rounding of 1e18 ns
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return {"sec": int(sec), "nsec": nsec}


def covariance(fix: m.GnssFix) -> tuple[list[float], int]:
    """The fix's ENU position covariance (row-major 3x3, m^2) and its type.

    KNOWN from GST's error ellipse (semi-major and semi-minor 1-sigma axes, the
    major axis ``sigma_orientation_deg`` clockwise from true north) and the
    height sigma; DIAGONAL_KNOWN from GST's east, north and up sigmas; else
    UNKNOWN (zeros)."""
    a, b, theta = fix.sigma_major_m, fix.sigma_minor_m, fix.sigma_orientation_deg
    up = fix.sigma_up_m
    if a is not None and b is not None and theta is not None and up is not None:
        t = math.radians(theta)
        s, c = math.sin(t), math.cos(t)
        ee = a * a * s * s + b * b * c * c
        nn = a * a * c * c + b * b * s * s
        en = (a * a - b * b) * s * c
        return [ee, en, 0.0, en, nn, 0.0, 0.0, 0.0, up * up], COVARIANCE_KNOWN
    se, sn = fix.sigma_east_m, fix.sigma_north_m
    if se is not None and sn is not None and up is not None:
        return [se * se, 0.0, 0.0, 0.0, sn * sn, 0.0, 0.0, 0.0, up * up], COVARIANCE_DIAGONAL_KNOWN
    return [0.0] * 9, COVARIANCE_UNKNOWN


def location_fix(vehicle: str, fix: m.GnssFix, heading_deg: float | None) -> dict[str, Any]:
    cov, kind = covariance(fix)
    doc: dict[str, Any] = {
        "timestamp": timestamp(fix.stamp),
        "frame_id": f"{vehicle}/gnss",
        "latitude": fix.lat_deg,
        "longitude": fix.lon_deg,
        "altitude": fix.alt_m if fix.alt_m is not None else 0.0,
        "position_covariance": cov,
        "position_covariance_type": kind,
    }
    if heading_deg is not None:
        doc["heading"] = math.radians(heading_deg)  # clockwise from north, as Foxglove's
    if fix.speed_mps is not None and fix.course_deg is not None:
        c = math.radians(fix.course_deg)
        doc["velocity"] = {"x": fix.speed_mps * math.sin(c), "y": fix.speed_mps * math.cos(c), "z": 0.0}
    return doc


def frame_transform(vehicle: str, fix: m.GnssFix, heading_deg: float | None) -> dict[str, Any] | None:
    if fix.east_m is None or fix.north_m is None:
        return None
    # Heading (clockwise from north) -> yaw about up (counter-clockwise from east).
    yaw = math.radians(90.0 - heading_deg) if heading_deg is not None else 0.0
    return {
        "timestamp": timestamp(fix.stamp),
        "parent_frame_id": f"{vehicle}/local",
        "child_frame_id": f"{vehicle}/gnss",
        "translation": {"x": fix.east_m, "y": fix.north_m, "z": fix.up_m if fix.up_m is not None else 0.0},
        "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)},
    }


_STYLE: Final[dict[str, dict[str, Any]]] = {
    "row": {"color": "#2e86de", "weight": 3, "opacity": 1.0},
    "headland": {"color": "#8d98a5", "weight": 2, "opacity": 0.8},
    "turn": {"color": "#8d98a5", "weight": 2, "opacity": 0.8},
}


def plan_geojson(plan: m.NavPlan) -> dict[str, Any] | None:
    """The plan as a GeoJSON FeatureCollection (None without an origin: the local
    frame cannot be placed on the map)."""
    if plan.origin_lat_deg is None or plan.origin_lon_deg is None:
        return None
    frame = LocalFrame(plan.origin_lat_deg, plan.origin_lon_deg, 0.0)
    features = []
    for index, seg in enumerate(plan.segments):
        coords = []
        for east, north in seg.points:
            lat, lon, _alt = frame.to_geodetic(east, north, 0.0)
            coords.append([round(lon, 9), round(lat, 9)])
        if len(coords) < 2:
            continue
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                         "properties": {"mission_id": plan.mission_id, "segment": index, "kind": seg.kind,
                                        "row": seg.row, "style": _STYLE.get(seg.kind, _STYLE["turn"])}})
    return {"type": "FeatureCollection", "features": features}


def _dumps(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


@dataclass
class _Vehicle:
    heading: tuple[float, float, int] | None = None  # (heading_deg, stamp, priority: 0 gnss, 1 compass)
    plan: tuple[Any, ...] | None = None  # what the last plan written was made of


@dataclass
class FoxgloveChannels:
    """Turns recorded samples into Foxglove messages, one vehicle at a time (the
    latest heading of each vehicle is kept for its fixes, the last plan written so
    that an unchanged plan is not written again)."""

    _vehicles: dict[str, _Vehicle] = field(default_factory=dict)
    written: int = 0

    def derive(self, key: str, payload: bytes) -> list[Derived]:
        """The Foxglove messages for one recorded sample (often none). Total:
        a key or payload rowpilot cannot read gives nothing."""
        try:
            parsed = parse_key(key)
        except InvalidKeyError:
            return []
        signal = parsed.known
        if signal not in (Signal.GNSS_FIX, Signal.GNSS_HEADING, Signal.COMPASS_ATTITUDE, Signal.NAV_PLAN):
            return []
        try:
            msg = m.decode_signal(signal, payload, key)
        except MessageDecodeError:
            return []
        veh = self._vehicles.setdefault(parsed.vehicle, _Vehicle())
        out: list[Derived] = []
        if signal is Signal.GNSS_HEADING or signal is Signal.COMPASS_ATTITUDE:
            priority = 0 if signal is Signal.GNSS_HEADING else 1
            previous = veh.heading
            # The dual-antenna heading wins while fresh; the compass otherwise.
            if previous is None or priority <= previous[2] or msg.stamp - previous[1] > HEADING_MAX_AGE_S:
                veh.heading = (msg.heading_deg, msg.stamp, priority)
        elif signal is Signal.GNSS_FIX:
            heading = None
            if veh.heading is not None and abs(msg.stamp - veh.heading[1]) <= HEADING_MAX_AGE_S:
                heading = veh.heading[0]
            out.append(Derived(topic(parsed.vehicle, "fix"), LOCATION_FIX,
                               _dumps(location_fix(parsed.vehicle, msg, heading))))
            tf = frame_transform(parsed.vehicle, msg, heading)
            if tf is not None:
                out.append(Derived(topic(parsed.vehicle, "tf"), FRAME_TRANSFORM, _dumps(tf)))
        elif signal is Signal.NAV_PLAN:
            # nav/plan repeats every 5 s: converted (every point to WGS-84) only when it changed.
            made_of = (msg.mission_id, msg.origin_lat_deg, msg.origin_lon_deg, msg.segments)
            if made_of != veh.plan:
                doc = plan_geojson(msg)
                if doc is not None:
                    veh.plan = made_of
                    text = json.dumps(doc, separators=(",", ":"))
                    out.append(Derived(topic(parsed.vehicle, "plan"), GEOJSON, _dumps({"geojson": text})))
        self.written += len(out)
        return out
