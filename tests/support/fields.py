"""Field shapes in local metres and writers for the boundary formats (tests and benchmarks share
the shapes through rowpilot.services.planner.shapes; this writes them as files)."""

from __future__ import annotations

import json
from pathlib import Path

from shapely.geometry import Polygon

from rowpilot.protocol.geodesy import LocalFrame

ORIGIN = LocalFrame(52.1, 5.2, 0.0)


def lonlat(ring, frame: LocalFrame = ORIGIN) -> list[list[float]]:
    out = []
    for x, y in ring:
        lat, lon, _ = frame.to_geodetic(x, y, 0.0)
        out.append([lon, lat])
    return out


def geojson_polygon(poly: Polygon, frame: LocalFrame = ORIGIN) -> dict:
    return {"type": "Polygon",
            "coordinates": [lonlat(poly.exterior.coords, frame)] + [lonlat(r.coords, frame) for r in poly.interiors]}


def write_geojson(path: Path, *features: dict) -> Path:
    path.write_text(json.dumps({"type": "FeatureCollection", "features": list(features)}))
    return path


def feature(geometry: dict, **props) -> dict:
    return {"type": "Feature", "properties": props, "geometry": geometry}


def kml(polys: list[tuple[str, Polygon]], frame: LocalFrame = ORIGIN) -> str:
    marks = []
    for name, poly in polys:
        def ring(coords):
            return " ".join(f"{lon},{lat},0" for lon, lat in lonlat(coords, frame))
        inner = "".join(f"<innerBoundaryIs><LinearRing><coordinates>{ring(r.coords)}</coordinates></LinearRing>"
                        f"</innerBoundaryIs>" for r in poly.interiors)
        marks.append(f"<Placemark><name>{name}</name><Polygon><outerBoundaryIs><LinearRing><coordinates>"
                     f"{ring(poly.exterior.coords)}</coordinates></LinearRing></outerBoundaryIs>{inner}</Polygon>"
                     f"</Placemark>")
    return ('<?xml version="1.0" encoding="UTF-8"?><kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
            + "".join(marks) + "</Document></kml>")


def isoxml(outer: Polygon, obstacles: list[Polygon], frame: LocalFrame = ORIGIN) -> str:
    def lsg(coords, kind):
        pts = "".join(f'<PNT A="2" C="{lat:.9f}" D="{lon:.9f}"/>' for lon, lat in lonlat(coords, frame))
        return f'<LSG A="{kind}">{pts}</LSG>'
    holes = "".join(lsg(r.coords, 2) for r in outer.interiors)
    plns = f'<PLN A="1" C="boundary">{lsg(outer.exterior.coords, 1)}{holes}</PLN>'
    plns += "".join(f'<PLN A="6" C="pole">{lsg(o.exterior.coords, 1)}</PLN>' for o in obstacles)
    return ('<?xml version="1.0" encoding="UTF-8"?><ISO11783_TaskData VersionMajor="4" VersionMinor="0" '
            'DataTransferOrigin="1"><PFD A="PFD1" C="North field" D="0">' + plns + "</PFD></ISO11783_TaskData>")
