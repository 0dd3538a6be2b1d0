"""Outputs of a coverage plan: the mission, GeoJSON (QGIS, Google Earth), a PNG preview, metrics JSON."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path as FilePath

from rowpilot.services.navigator.mission import Mission, save_mission
from rowpilot.services.navigator.paths import SegmentKind
from rowpilot.services.planner.boundary import _parts
from rowpilot.services.planner.coverage import CoveragePlan
from rowpilot.services.runtime.errors import ServiceError

__all__ = ["ExportError", "plan_geojson", "plan_mission", "write_outputs", "write_png"]


class ExportError(ServiceError):
    """An output file that cannot be written."""


def plan_mission(plan: CoveragePlan, mission_id: str) -> Mission:
    return Mission(mission_id, plan.path, plan.field.origin, None)


def _lonlat(plan: CoveragePlan, coords) -> list[list[float]]:
    frame = plan.field.origin
    out = []
    for x, y in coords:
        lat, lon, _ = frame.to_geodetic(x, y, 0.0)
        out.append([round(lon, 9), round(lat, 9)])
    return out


def _poly_coords(plan: CoveragePlan, poly) -> list[list[list[float]]]:
    return [_lonlat(plan, poly.exterior.coords)] + [_lonlat(plan, r.coords) for r in poly.interiors]


def plan_geojson(plan: CoveragePlan) -> dict:
    """FeatureCollection in lon/lat (RFC 7946): boundary, inner area, headland passes, swaths, route."""
    feats = []

    def add(geom: dict, **props) -> None:
        feats.append({"type": "Feature", "properties": props, "geometry": geom})

    for poly in _parts(plan.field.area):
        add({"type": "Polygon", "coordinates": _poly_coords(plan, poly)}, role="field", name=plan.field.name)
    for poly in _parts(plan.inner):
        add({"type": "Polygon", "coordinates": _poly_coords(plan, poly)}, role="inside-headlands")
    for i, line in enumerate(plan.headland_lines):
        add({"type": "LineString", "coordinates": _lonlat(plan, line.coords)}, role="headland-pass", index=i)
    for i, s in enumerate(plan.swaths):
        add({"type": "LineString", "coordinates": _lonlat(plan, [s.start, s.end])}, role="swath", index=i,
            cell=s.cell, strip=s.strip)
    # The route, one feature per run of segments of one kind (with arcs sampled every 5 deg).
    run: list[tuple[float, float]] = []
    kind = None
    for seg in plan.path.segments:
        pts = _seg_points(seg)
        if kind is not None and seg.kind is not kind:
            add({"type": "LineString", "coordinates": _lonlat(plan, run)}, role="route", kind=kind.value)
            run = []
        if not run:
            run = list(pts)
        else:
            run += pts[1:]
        kind = seg.kind
    if run and kind is not None:
        add({"type": "LineString", "coordinates": _lonlat(plan, run)}, role="route", kind=kind.value)
    return {"type": "FeatureCollection", "features": feats, "properties": plan.metrics}


def _seg_points(seg) -> list[tuple[float, float]]:
    if hasattr(seg, "radius_m"):
        n = max(2, math.ceil(abs(seg.turn_deg) / 5.0) + 1)
        return [seg.point_at(seg.length_m * i / (n - 1)) for i in range(n)]
    return [seg.start, seg.end]


def write_png(plan: CoveragePlan, file: str | FilePath, baseline: CoveragePlan | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    for poly in _parts(plan.field.area):
        ax.fill(*poly.exterior.xy, color="#e8f3dc", zorder=0)
        ax.plot(*poly.exterior.xy, color="#2f5d1e", lw=1.5)
        for r in poly.interiors:
            ax.fill(*r.xy, color="#9cc3e6", zorder=1)
            ax.plot(*r.xy, color="#2f5d8e", lw=1.2)
    for poly in _parts(plan.inner):
        ax.plot(*poly.exterior.xy, color="#999999", lw=0.6, ls="--")
        for r in poly.interiors:
            ax.plot(*r.xy, color="#999999", lw=0.6, ls="--")
    colours = {SegmentKind.ROW: "#1f5fbf", SegmentKind.TURN: "#d9541e", SegmentKind.HEADLAND: "#e3a21a"}
    for seg in plan.path.segments:
        xs, ys = zip(*_seg_points(seg))
        ax.plot(xs, ys, color=colours[seg.kind], lw=0.9 if seg.kind is SegmentKind.ROW else 0.7)
    m = plan.metrics
    heading = m.get("swath_heading_deg")
    lines = f"at {heading} deg" if heading is not None else "(curved passes)"
    ax.set_title(f"{plan.field.name}: {m.get('swaths')} swaths {lines}, "
                 f"{m.get('pattern')}, covered {100 * m.get('covered_fraction', 0):.2f} %\n"
                 f"working {m.get('working_length_m')} m, non-working {m.get('non_working_length_m')} m, "
                 f"{m.get('turns')} turns", fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    fig.tight_layout()
    try:
        fig.savefig(file)
    except OSError as err:
        raise ExportError(f"{file}: cannot write the preview: {err}") from err
    finally:
        plt.close(fig)


def _write_atomic(file: FilePath, data: bytes) -> None:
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
        raise ExportError(f"{file}: cannot write: {err}") from err


def write_outputs(plan: CoveragePlan, out_dir: str | FilePath, mission_id: str, png: bool = True) -> dict[str, str]:
    """mission.json, plan.geojson, metrics.json and preview.png into ``out_dir``; returns the paths."""
    out = FilePath(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ExportError(f"{out}: cannot create the output directory: {err}") from err
    files = {"mission": out / "mission.json", "geojson": out / "plan.geojson", "metrics": out / "metrics.json"}
    save_mission(plan_mission(plan, mission_id), files["mission"])
    _write_atomic(files["geojson"], json.dumps(plan_geojson(plan)).encode() + b"\n")
    _write_atomic(files["metrics"], json.dumps(plan.metrics, indent=2).encode() + b"\n")
    if png:
        files["png"] = out / "preview.png"
        write_png(plan, files["png"])
    return {k: str(v) for k, v in files.items()}



