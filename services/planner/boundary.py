"""Field boundaries from GeoJSON, KML, ISOXML (TASKDATA.XML) and shapefiles.

Every reader returns a :class:`Field`: the workable area in local metres (a
shapely Polygon or MultiPolygon whose holes are the obstacles) about an origin
(:class:`rowpilot.protocol.geodesy.LocalFrame`, exact WGS-84 -> ENU), which the
mission file stores so the navigator's fixes and the plan share one frame.

Which polygon is what:

* GeoJSON (RFC 7946, [lon, lat]): Polygon (holes = obstacles), MultiPolygon,
  Feature, FeatureCollection. A feature whose ``properties.role`` is
  ``obstacle`` (or ``pond``, ``pole``, ``hole``) is an obstacle; a Point feature
  with ``properties.radius_m`` is a round obstacle (a power pole, a tree).
  Without roles, a polygon lying inside another one is an obstacle.
* KML (Google Earth): every Placemark's Polygon (outerBoundaryIs, innerBoundaryIs)
  and MultiGeometry; a polygon inside another is an obstacle; a Placemark named
  or described ``obstacle``/``pond``/``pole`` is one; Points need a radius
  (``radius_m`` in ExtendedData), else they are ignored.
* ISOXML (ISO 11783-10 TASKDATA.XML): PFD partfields, their PLN polygons
  (A = 1 partfield boundary, 9 mainfield: the field; 3 water, 4 building,
  6 obstacle: obstacles), each PLN's LSG line strings (A = 1 exterior, 2 interior)
  of PNT points (C = latitude, D = longitude). ``field_id`` picks a PFD by its
  A (id) or C (designator); default the first with a boundary.
* Shapefile (.shp, with pyshp): polygon records; the first field of type C named
  ``role`` marks obstacles as in GeoJSON; inside-another means obstacle.

Bad input is a :class:`BoundaryError` naming the file and the feature
(``field.geojson: features[2].geometry: self-intersection at (12.3, 4.5)``).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any

import shapely
from shapely.geometry import MultiPolygon, Point, Polygon
from shapely.validation import explain_validity

from rowpilot.protocol.geodesy import LocalFrame
from rowpilot.services.runtime.errors import ServiceError

__all__ = ["BoundaryError", "Field", "load_boundary", "field_from_local", "OBSTACLE_ROLES"]

OBSTACLE_ROLES = frozenset({"obstacle", "pond", "pole", "hole", "water", "building", "tree"})
_POINT_SEGMENTS = 16  # a round obstacle's polygon has 4 * 16 sides


class BoundaryError(ServiceError):
    """A boundary file that cannot be read or gives no usable field; names file and feature."""


@dataclass(frozen=True)
class Field:
    """A field in local metres: ``area`` (holes = obstacles) about ``origin``."""

    name: str
    origin: LocalFrame
    area: Polygon | MultiPolygon
    source: str = ""

    @property
    def obstacles(self) -> list[Polygon]:
        return [Polygon(ring) for poly in _parts(self.area) for ring in poly.interiors]

    @property
    def outer(self) -> Polygon | MultiPolygon:
        """The field without its holes."""
        parts = [Polygon(p.exterior) for p in _parts(self.area)]
        return parts[0] if len(parts) == 1 else MultiPolygon(parts)


def _parts(geom) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


# -- assembling a field ----------------------------------------------------------------------


@dataclass
class _Shape:
    where: str
    exterior: list[tuple[float, float]]  # lon, lat
    holes: list[list[tuple[float, float]]]
    role: str | None = None  # "field", "obstacle" or None (decided by containment)
    radius_m: float | None = None  # a point obstacle


def _ring(coords: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(coords, list):
        raise BoundaryError(f"{where}: a ring must be a list of positions")
    out = []
    for i, c in enumerate(coords):
        if (not isinstance(c, (list, tuple)) or len(c) < 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c[:3])):
            raise BoundaryError(f"{where}[{i}]: expected [lon, lat] numbers, got {c!r}")
        lon, lat = float(c[0]), float(c[1])
        if not (math.isfinite(lon) and math.isfinite(lat)):
            raise BoundaryError(f"{where}[{i}]: coordinates must be finite numbers")
        out.append((lon, lat))
    return out


def _local_ring(frame: LocalFrame, ring: list[tuple[float, float]], where: str) -> list[tuple[float, float]]:
    pts = []
    for i, (lon, lat) in enumerate(ring):
        try:
            e, n, _ = frame.to_enu(lat, lon, frame.origin_alt_m)
        except ValueError as err:
            raise BoundaryError(f"{where}[{i}]: {err}") from err
        pts.append((e, n))
    return pts


def _polygon(exterior, holes, where: str) -> Polygon:
    distinct = {(round(x, 6), round(y, 6)) for x, y in exterior}
    if len(distinct) < 3:
        raise BoundaryError(f"{where}: a polygon needs at least 3 distinct points, got {len(distinct)}")
    for k, hole in enumerate(holes):
        if len({(round(x, 6), round(y, 6)) for x, y in hole}) < 3:
            raise BoundaryError(f"{where}: hole {k} needs at least 3 distinct points")
    poly = Polygon(exterior, holes)
    if not poly.is_valid:
        raise BoundaryError(f"{where}: invalid polygon: {explain_validity(poly)} (local metres about the origin)")
    if poly.area < 1.0:
        raise BoundaryError(f"{where}: polygon area {poly.area:.3f} m^2 is too small for a field")
    return poly


def _assemble(shapes: list[_Shape], source: str, name: str, origin: LocalFrame | None = None) -> Field:
    if not any(s.radius_m is None for s in shapes):
        raise BoundaryError(f"{source}: no polygon (a field boundary needs a Polygon or MultiPolygon)")
    first = next(s for s in shapes if s.radius_m is None)
    lons = [p[0] for s in shapes for p in s.exterior]
    lats = [p[1] for s in shapes for p in s.exterior]
    if origin is None:
        try:
            # The origin: the first boundary's first vertex, rounded (a reproducible frame).
            origin = LocalFrame(round(first.exterior[0][1], 7), round(first.exterior[0][0], 7), 0.0)
        except ValueError as err:
            raise BoundaryError(f"{first.where}: {err}") from err
    if max(lons) - min(lons) > 1.0 or max(lats) - min(lats) > 1.0:
        raise BoundaryError(f"{source}: the shapes span more than 1 degree: not one field")
    polys: list[tuple[_Shape, Polygon]] = []
    for s in shapes:
        ext = _local_ring(origin, s.exterior, s.where)
        if s.radius_m is not None:
            if not (s.radius_m > 0.0 and math.isfinite(s.radius_m)):
                raise BoundaryError(f"{s.where}: radius_m = {s.radius_m!r} must be a positive number")
            polys.append((s, Point(ext[0]).buffer(s.radius_m, quad_segs=_POINT_SEGMENTS)))
            continue
        holes = [_local_ring(origin, h, f"{s.where} hole {k}") for k, h in enumerate(s.holes)]
        polys.append((s, _polygon(ext, holes, s.where)))
    fields = [(s, p) for s, p in polys if s.role == "field"]
    obstacles = [(s, p) for s, p in polys if s.role == "obstacle" or s.radius_m is not None]
    undecided = [(s, p) for s, p in polys if s.role is None and s.radius_m is None]
    # Without a role: a polygon inside another undecided or field polygon is an obstacle.
    candidates = fields + undecided
    for s, p in undecided:
        inside = any(q is not p and q.area > p.area and q.contains(p) for _, q in candidates)
        (obstacles if inside else fields).append((s, p))
    if not fields:
        raise BoundaryError(f"{source}: every polygon is marked as an obstacle: no field boundary")
    area = shapely.union_all([p for _, p in fields])
    for s, p in obstacles:
        if not area.intersects(p):
            raise BoundaryError(f"{s.where}: obstacle lies outside the field boundary")
        area = area.difference(p)
    area = shapely.make_valid(area) if not area.is_valid else area
    parts = [g for g in _parts(area) if g.area >= 1.0]
    if not parts:
        raise BoundaryError(f"{source}: the obstacles cover the whole field")
    area = parts[0] if len(parts) == 1 else MultiPolygon(parts)
    return Field(name=name, origin=origin, area=area, source=source)


def field_from_local(area: Polygon | MultiPolygon, origin: LocalFrame, name: str = "field") -> Field:
    """A field already in local metres (tests, benchmarks)."""
    if not area.is_valid:
        raise BoundaryError(f"{name}: invalid polygon: {explain_validity(area)}")
    return Field(name=name, origin=origin, area=area, source=name)


# -- GeoJSON ------------------------------------------------------------------------------------


def _role(props: dict[str, Any]) -> str | None:
    role = props.get("role")
    if role is None:
        return None
    text = str(role).strip().lower()
    if text in OBSTACLE_ROLES:
        return "obstacle"
    if text in ("field", "boundary", "outer"):
        return "field"
    return None


def _geojson_shapes(geom: Any, where: str, props: dict[str, Any]) -> Iterable[_Shape]:
    if not isinstance(geom, dict):
        raise BoundaryError(f"{where}: missing geometry object")
    kind, coords = geom.get("type"), geom.get("coordinates")
    role = _role(props)
    if kind == "Polygon":
        if not isinstance(coords, list) or not coords:
            raise BoundaryError(f"{where}: Polygon coordinates must be a non-empty list of rings")
        rings = [_ring(r, f"{where}.coordinates[{i}]") for i, r in enumerate(coords)]
        yield _Shape(where, rings[0], rings[1:], role)
    elif kind == "MultiPolygon":
        if not isinstance(coords, list):
            raise BoundaryError(f"{where}: MultiPolygon coordinates must be a list of polygons")
        for i, poly in enumerate(coords):
            yield from _geojson_shapes({"type": "Polygon", "coordinates": poly}, f"{where}.coordinates[{i}]", props)
    elif kind == "Point":
        radius = props.get("radius_m")
        if radius is None:
            return  # a marker without a size is not an obstacle
        if isinstance(radius, bool) or not isinstance(radius, (int, float)):
            raise BoundaryError(f"{where}: properties.radius_m must be a number, got {radius!r}")
        yield _Shape(where, _ring([coords], f"{where}.coordinates"), [], "obstacle", float(radius))
    elif kind == "GeometryCollection":
        for i, g in enumerate(geom.get("geometries") or []):
            yield from _geojson_shapes(g, f"{where}.geometries[{i}]", props)
    elif kind in ("LineString", "MultiLineString", "MultiPoint"):
        return  # guidance lines and markers: not part of the boundary
    else:
        raise BoundaryError(f"{where}: geometry type {kind!r} is not a Polygon or MultiPolygon")


def _load_geojson(file: FilePath, text: str) -> list[_Shape]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise BoundaryError(f"{file}: not valid JSON: {err.msg} at line {err.lineno} column {err.colno}") from err
    if not isinstance(doc, dict):
        raise BoundaryError(f"{file}: top level must be a GeoJSON object")
    shapes: list[_Shape] = []
    if doc.get("type") == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise BoundaryError(f"{file}: FeatureCollection without a 'features' list")
        for i, f in enumerate(features):
            where = f"{file}: features[{i}]"
            if not isinstance(f, dict) or f.get("type") != "Feature":
                raise BoundaryError(f"{where}: not a GeoJSON Feature")
            props = f.get("properties") or {}
            if not isinstance(props, dict):
                raise BoundaryError(f"{where}: properties must be an object")
            shapes += _geojson_shapes(f.get("geometry"), f"{where}.geometry", props)
    elif doc.get("type") == "Feature":
        shapes += _geojson_shapes(doc.get("geometry"), f"{file}: feature.geometry", doc.get("properties") or {})
    else:
        shapes += _geojson_shapes(doc, f"{file}: geometry", {})
    return shapes


# -- KML ------------------------------------------------------------------------------------------


def _strip_ns(root: ET.Element) -> None:
    for el in root.iter():
        if isinstance(el.tag, str) and "}" in el.tag:
            el.tag = el.tag.split("}", 1)[1]


def _kml_coords(el: ET.Element | None, where: str) -> list[tuple[float, float]]:
    if el is None or el.text is None:
        raise BoundaryError(f"{where}: LinearRing without coordinates")
    pts = []
    for i, tup in enumerate(el.text.split()):
        parts = tup.split(",")
        try:
            lon, lat = float(parts[0]), float(parts[1])
        except (ValueError, IndexError) as err:
            raise BoundaryError(f"{where}: coordinate {i} {tup!r} is not lon,lat[,alt]") from err
        if not (math.isfinite(lon) and math.isfinite(lat)):
            raise BoundaryError(f"{where}: coordinate {i} {tup!r} is not finite")
        pts.append((lon, lat))
    return pts


def _load_kml(file: FilePath, text: str) -> list[_Shape]:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise BoundaryError(f"{file}: not valid XML: {err}") from err
    _strip_ns(root)
    shapes: list[_Shape] = []
    for i, pm in enumerate(root.iter("Placemark")):
        label = (pm.findtext("name") or "").strip()
        where = f"{file}: Placemark[{i}]" + (f" {label!r}" if label else "")
        words = f"{label} {pm.findtext('description') or ''}".lower().split()
        role = "obstacle" if OBSTACLE_ROLES & set(words) else None
        data = {d.get("name"): (d.findtext("value") or "").strip() for d in pm.iter("Data")}
        if data.get("role"):
            role = _role({"role": data["role"]})
        for k, poly in enumerate(pm.iter("Polygon")):
            pw = f"{where}.Polygon[{k}]"
            outer = poly.find("outerBoundaryIs/LinearRing/coordinates")
            ext = _kml_coords(outer, f"{pw}.outerBoundaryIs")
            holes = [_kml_coords(h.find("LinearRing/coordinates"), f"{pw}.innerBoundaryIs[{j}]")
                     for j, h in enumerate(poly.findall("innerBoundaryIs"))]
            shapes.append(_Shape(pw, ext, holes, role))
        for k, point in enumerate(pm.iter("Point")):
            if "radius_m" not in data:
                continue
            try:
                radius = float(data["radius_m"])
            except ValueError as err:
                raise BoundaryError(f"{where}: radius_m {data['radius_m']!r} is not a number") from err
            pts = _kml_coords(point.find("coordinates"), f"{where}.Point[{k}]")
            shapes.append(_Shape(f"{where}.Point[{k}]", pts[:1], [], "obstacle", radius))
    if not shapes:
        raise BoundaryError(f"{file}: no Placemark with a Polygon")
    return shapes


# -- ISOXML ---------------------------------------------------------------------------------------

_ISO_FIELD_PLN = {"1", "9"}  # partfield boundary, mainfield
_ISO_OBSTACLE_PLN = {"3", "4", "6"}  # water surface, building, obstacle


def _iso_ring(lsg: ET.Element, where: str) -> list[tuple[float, float]]:
    pts = []
    for i, pnt in enumerate(lsg.findall("PNT")):
        try:
            lat, lon = float(pnt.get("C", "")), float(pnt.get("D", ""))
        except ValueError as err:
            raise BoundaryError(f"{where}.PNT[{i}]: C (latitude) and D (longitude) must be numbers") from err
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise BoundaryError(f"{where}.PNT[{i}]: coordinates must be finite")
        pts.append((lon, lat))
    return pts


def _load_isoxml(file: FilePath, text: str, field_id: str | None) -> tuple[list[_Shape], str]:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise BoundaryError(f"{file}: not valid XML: {err}") from err
    _strip_ns(root)
    pfds = list(root.iter("PFD"))
    if not pfds:
        raise BoundaryError(f"{file}: no PFD (partfield) element")
    chosen = [p for p in pfds if field_id in (p.get("A"), p.get("C"))] if field_id else pfds
    if not chosen:
        names = ", ".join(f"{p.get('A')} ({p.get('C')})" for p in pfds)
        raise BoundaryError(f"{file}: no PFD with id or designator {field_id!r} (there are: {names})")
    for pfd in chosen:
        pid = pfd.get("A") or "?"
        shapes: list[_Shape] = []
        for i, pln in enumerate(pfd.findall("PLN")):
            kind = pln.get("A", "")
            where = f"{file}: PFD {pid} PLN[{i}] (A={kind})"
            if kind not in _ISO_FIELD_PLN | _ISO_OBSTACLE_PLN:
                continue
            exterior, holes = None, []
            for j, lsg in enumerate(pln.findall("LSG")):
                ring = _iso_ring(lsg, f"{where}.LSG[{j}]")
                if lsg.get("A") == "1":
                    if exterior is not None:
                        raise BoundaryError(f"{where}: more than one exterior LSG (A=1)")
                    exterior = ring
                elif lsg.get("A") == "2":
                    holes.append(ring)
            if exterior is None:
                raise BoundaryError(f"{where}: no exterior LSG (A=1)")
            shapes.append(_Shape(where, exterior, holes, "field" if kind in _ISO_FIELD_PLN else "obstacle"))
        if any(s.role == "field" for s in shapes):
            return shapes, pfd.get("C") or pid
    raise BoundaryError(f"{file}: no PFD has a boundary polygon (PLN A=1 or 9 with an LSG A=1)")


# -- shapefile ------------------------------------------------------------------------------------


def _load_shapefile(file: FilePath) -> list[_Shape]:
    try:
        import shapefile  # pyshp: the plan extra
    except ImportError as err:  # pragma: no cover - the plan extra installs it
        raise BoundaryError(f"{file}: reading shapefiles needs pyshp (pip install 'rowpilot[plan]')") from err
    try:
        reader = shapefile.Reader(str(file))
    except Exception as err:  # noqa: BLE001 - pyshp raises its own and OSErrors
        raise BoundaryError(f"{file}: cannot read shapefile: {err}") from err
    with reader:
        names = [f[0].lower() for f in reader.fields[1:]]
        shapes: list[_Shape] = []
        for i, rec in enumerate(reader.iterShapeRecords()):
            where = f"{file}: record {i}"
            props = dict(zip(names, rec.record)) if names else {}
            geo = rec.shape.__geo_interface__
            shapes += _geojson_shapes(geo, where, props)
    return shapes


# -- dispatch -------------------------------------------------------------------------------------


def load_boundary(file: str | FilePath, field_id: str | None = None, origin: LocalFrame | None = None) -> Field:
    """Read a boundary file (``.geojson/.json``, ``.kml``, ``.xml`` ISOXML, ``.shp``).

    ``origin``: the local frame to plan in. It must be the GNSS origin the vehicle's
    gnss service uses (``[gnss] origin_lat_deg/lon_deg``): the navigator compares
    the mission's metres with the fixes' metres. Default: the first boundary vertex.
    """
    file = FilePath(file)
    suffix = file.suffix.lower()
    name = file.stem
    if suffix == ".shp":
        shapes = _load_shapefile(file)
    else:
        try:
            text = file.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as err:
            raise BoundaryError(f"{file}: cannot read: {getattr(err, 'strerror', None) or err}") from err
        if suffix in (".geojson", ".json"):
            shapes = _load_geojson(file, text)
        elif suffix == ".kml":
            shapes = _load_kml(file, text)
        elif suffix == ".xml":
            shapes, name = _load_isoxml(file, text, field_id)
        else:
            raise BoundaryError(f"{file}: unknown boundary type {suffix!r} (use .geojson, .kml, .xml ISOXML or .shp)")
    return _assemble(shapes, str(file), name, origin)
