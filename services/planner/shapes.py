"""The benchmark and test field shapes, in local metres (``rowpilot bench plan``, tests).

Each is a shapely Polygon (holes = obstacles). ``hundred_ha`` is the timing field:
100 ha with a pond and four power poles.
"""

from __future__ import annotations

import math

from shapely.geometry import Point, Polygon

__all__ = ["SHAPES", "hundred_ha"]


def rectangle() -> Polygon:
    return Polygon([(0, 0), (240, 0), (240, 120), (0, 120)])


def l_shape() -> Polygon:
    return Polygon([(0, 0), (220, 0), (220, 90), (90, 90), (90, 220), (0, 220)])


def trapezoid() -> Polygon:
    return Polygon([(0, 0), (260, 0), (200, 140), (40, 140)])


def pond() -> Polygon:
    pond_ring = Point(120, 80).buffer(22, quad_segs=12)
    return Polygon([(0, 0), (250, 0), (250, 160), (0, 160)], [pond_ring.exterior.coords])


def power_poles() -> Polygon:
    """Two power poles (1 m lattice footprint) in a 250 x 150 m field, 80 m apart."""
    poles = [Point(85, 70).buffer(1.0, quad_segs=4), Point(165, 82).buffer(1.0, quad_segs=4)]
    return Polygon([(0, 0), (250, 0), (250, 150), (0, 150)], [p.exterior.coords for p in poles])


def curved_contour() -> Polygon:
    """A long field following a contour: an annular sector, 60 m wide, ~520 m along its middle."""
    r_in, r_out, sweep = 300.0, 360.0, math.radians(90.0)
    n = 60
    outer = [(r_out * math.cos(sweep * i / n), r_out * math.sin(sweep * i / n)) for i in range(n + 1)]
    inner = [(r_in * math.cos(sweep * i / n), r_in * math.sin(sweep * i / n)) for i in range(n, -1, -1)]
    return Polygon(outer + inner)


def irregular() -> Polygon:
    """A made-up field with the features of real ones (not digitised from any source):
    a skewed quadrilateral with a cut corner, a bay along a ditch and a slightly bowed edge."""
    return Polygon([(0, 0), (180, -22), (265, -8), (300, 60), (312, 140), (240, 168), (205, 120),
                    (160, 118), (140, 175), (60, 190), (18, 150), (-10, 70)])


def hundred_ha() -> Polygon:
    """100 ha (1000 x 1000 m), a 60 m pond and four power poles."""
    holes = [Point(420, 560).buffer(30, quad_segs=12)]
    holes += [Point(x, y).buffer(1.0, quad_segs=4) for x, y in ((200, 250), (700, 260), (300, 820), (780, 700))]
    return Polygon([(0, 0), (1000, 0), (1000, 1000), (0, 1000)], [h.exterior.coords for h in holes])


SHAPES = {
    "rectangle": rectangle,
    "l-shape": l_shape,
    "trapezoid": trapezoid,
    "pond": pond,
    "power-poles": power_poles,
    "curved-contour": curved_contour,
    "irregular": irregular,
}
