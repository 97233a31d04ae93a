"""Named zones: simple polygons in the map frame (metres), from ``[[site.zones]]`` tables
(``name``, ``points = [[x, y], ...]``) or a GeoJSON file whose polygons are in map metres.

A polygon with fewer than 3 corners, a non-finite corner, no area, or edges that cross is
refused with a ``ZoneError`` naming the zone; so are two zones with one name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class ZoneError(ValueError):
    """A zone definition is invalid; the message names the zone and what is wrong."""


@dataclass(frozen=True, slots=True)
class Zone:
    """A simple polygon, corners ``points`` (x, y) m in the map frame, not closed (the last
    corner joins the first)."""

    name: str
    points: tuple[tuple[float, float], ...]

    @property
    def xy(self) -> np.ndarray:
        return np.asarray(self.points, dtype=float)

    @property
    def area_m2(self) -> float:
        p = self.xy
        return float(abs(_signed_area(p)))

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        p = self.xy
        return (
            float(p[:, 0].min()),
            float(p[:, 1].min()),
            float(p[:, 0].max()),
            float(p[:, 1].max()),
        )

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Which of the points (x, y) (any equal shapes, m) are inside (even-odd rule)."""
        p = self.xy
        x0, y0 = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        xs, ys = np.asarray(x, float)[..., None], np.asarray(y, float)[..., None]
        straddles = (y0 > ys) != (y1 > ys)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = x0 + (ys - y0) * (x1 - x0) / (y1 - y0)
        crossings = np.count_nonzero(straddles & (xs < x_cross), axis=-1)
        return (crossings % 2) == 1

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "points": [[round(x, 4), round(y, 4)] for x, y in self.points],
            "area_m2": round(self.area_m2, 3),
        }


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    """Whether segments ab and cd share a point (touching and overlapping included)."""
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    if (
        ((d1 > 0) != (d2 > 0))
        and d1 != 0
        and d2 != 0
        and ((d3 > 0) != (d4 > 0))
        and d3 != 0
        and d4 != 0
    ):
        return True

    def on(p: np.ndarray, q: np.ndarray, r: np.ndarray, cr: float) -> bool:
        return (
            cr == 0
            and min(p[0], q[0]) <= r[0] <= max(p[0], q[0])
            and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])
        )

    return on(c, d, a, d1) or on(c, d, b, d2) or on(a, b, c, d3) or on(a, b, d, d4)


def self_intersection(points: np.ndarray) -> tuple[int, int] | None:
    """The first pair of non-adjacent edges (i, j) that touch or cross; None if simple."""
    n = len(points)
    for i in range(n):
        a, b = points[i], points[(i + 1) % n]
        for j in range(i + 1, n):
            if j == i or (j + 1) % n == i or (i + 1) % n == j:
                continue  # adjacent edges share a corner by construction
            if _segments_cross(a, b, points[j], points[(j + 1) % n]):
                return i, j
    return None


def make_zone(name: Any, points: Any) -> Zone:
    """A validated zone; ``ZoneError`` says what is wrong with it."""
    if not isinstance(name, str) or not name.strip():
        raise ZoneError(f"zone {name!r}: a zone needs a non-empty name")
    try:
        p = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ZoneError(f"zone {name!r}: points must be a list of [x, y] pairs in metres") from None
    if p.ndim != 2 or p.shape[1] != 2:
        raise ZoneError(f"zone {name!r}: points must be a list of [x, y] pairs in metres")
    if len(p) > 1 and np.allclose(p[0], p[-1]):
        p = p[:-1]  # a closed ring (GeoJSON repeats the first corner)
    if len(p) < 3:
        raise ZoneError(f"zone {name!r}: a polygon needs at least 3 corners, got {len(p)}")
    if not np.isfinite(p).all():
        raise ZoneError(f"zone {name!r}: a corner is not a finite number")
    hit = self_intersection(p)
    if hit is not None:
        i, j = hit
        raise ZoneError(
            f"zone {name!r}: the polygon intersects itself (edge {i}-{i + 1} crosses edge "
            f"{j}-{(j + 1) % len(p)}); list the corners in order around the zone"
        )
    if abs(_signed_area(p)) < 1e-9:
        raise ZoneError(f"zone {name!r}: the polygon has no area (its corners are collinear)")
    return Zone(name.strip(), tuple((float(x), float(y)) for x, y in p))


def zones_from_tables(tables: list[dict[str, Any]]) -> list[Zone]:
    """``[[site.zones]]`` tables -> zones (each ``name`` and ``points``)."""
    out = []
    for i, t in enumerate(tables):
        if not isinstance(t, dict) or "name" not in t or "points" not in t:
            raise ZoneError(f"site.zones[{i}]: each zone needs name and points")
        out.append(make_zone(t["name"], t["points"]))
    return out


def _features(doc: Any) -> list[dict[str, Any]]:
    kind = doc.get("type") if isinstance(doc, dict) else None
    if kind == "FeatureCollection":
        return list(doc.get("features") or [])
    if kind == "Feature":
        return [doc]
    if kind in ("Polygon", "MultiPolygon"):
        return [{"type": "Feature", "geometry": doc, "properties": {}}]
    raise ZoneError("not GeoJSON: expected a FeatureCollection, Feature or Polygon")


def zones_from_geojson(path: str | Path) -> list[Zone]:
    """Polygons of a GeoJSON file, coordinates in map metres (not longitude/latitude); each
    feature's ``properties.name`` names its zone (``zone N`` when absent). Holes are refused."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ZoneError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ZoneError(f"{p}: not JSON: {exc}") from None
    out = []
    try:
        feats = _features(doc)
    except ZoneError as exc:
        raise ZoneError(f"{p}: {exc}") from None
    for n, f in enumerate(feats, 1):
        geom = (f or {}).get("geometry") or {}
        name = ((f or {}).get("properties") or {}).get("name") or f"zone {n}"
        polys = [geom.get("coordinates")] if geom.get("type") == "Polygon" else None
        if geom.get("type") == "MultiPolygon":
            polys = geom.get("coordinates") or []
        if polys is None:
            raise ZoneError(f"{p}: feature {n} ({name!r}) is a {geom.get('type')}, not a Polygon")
        for k, rings in enumerate(polys):
            if not isinstance(rings, list) or not rings:
                raise ZoneError(f"{p}: feature {n} ({name!r}) has no coordinates")
            if len(rings) > 1:
                raise ZoneError(f"{p}: zone {name!r}: polygons with holes are not supported")
            label = name if len(polys) == 1 else f"{name} {k + 1}"
            try:
                out.append(make_zone(label, rings[0]))
            except ZoneError as exc:
                raise ZoneError(f"{p}: {exc}") from None
    return out


def check_unique(zones: list[Zone]) -> list[Zone]:
    seen: set[str] = set()
    for z in zones:
        if z.name in seen:
            raise ZoneError(f"zone {z.name!r} is defined twice")
        seen.add(z.name)
    return zones


def polygon_centroid(z: Zone) -> tuple[float, float]:
    p = z.xy
    a = _signed_area(p)
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    c = x * yn - xn * y
    if not math.isfinite(a) or a == 0:
        return float(x.mean()), float(y.mean())
    return float(((x + xn) * c).sum() / (6 * a)), float(((y + yn) * c).sum() / (6 * a))
