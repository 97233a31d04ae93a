"""The floor plan: a PNG or SVG image placed in the map frame.

Image pixels are (u right, v down) from the image's top-left corner; the map frame is metres,
x right and y up. A placement is an affine map ``[x, y] = M @ [u, v, 1]`` (``M`` 2x3), given
one of three ways:

- ``reference_points``: two points (a similarity: scale, rotation, shift; the image is never
  mirrored) or three (a full affine: also stretch and shear), each ``{pixel = [u, v],
  map = [x, y]}``;
- ``metres_per_pixel`` with ``origin_pixel`` (the pixel at map (0, 0)) and ``rotation_deg``
  (the image's +u axis from map +x, counter-clockwise).

Points that coincide, three points on one line, a zero or negative scale, or a placement that
mirrors the image are refused with a ``PlanError`` (one line). So is a file that is neither a
PNG nor an SVG with a size.
"""

from __future__ import annotations

import math
import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MIN_SPAN_PX = 1.0  # reference points closer than this (pixels) cannot place a plan
MIN_SPAN_M = 1e-3
SVG_LENGTH = re.compile(r"^\s*([0-9.]+(?:[eE][-+]?[0-9]+)?)\s*(px)?\s*$")


class PlanError(ValueError):
    """The floor plan cannot be used; the message says why in one line."""


@dataclass(frozen=True, slots=True)
class FloorPlan:
    """An image of ``width_px`` x ``height_px`` and its placement ``matrix`` (pixel -> map m)."""

    path: Path
    media_type: str
    width_px: float
    height_px: float
    matrix: tuple[tuple[float, float, float], tuple[float, float, float]]

    def to_map(self, u: float, v: float) -> tuple[float, float]:
        m = np.asarray(self.matrix)
        x, y = m @ np.array([u, v, 1.0])
        return float(x), float(y)

    def corners(self) -> list[tuple[float, float]]:
        """The image's corners in the map frame (m): top-left, top-right, bottom-right,
        bottom-left."""
        w, h = self.width_px, self.height_px
        return [self.to_map(u, v) for u, v in ((0, 0), (w, 0), (w, h), (0, h))]

    @property
    def metres_per_pixel(self) -> float:
        m = np.asarray(self.matrix)[:, :2]
        return float(math.sqrt(abs(np.linalg.det(m))))


def image_size(path: Path) -> tuple[str, float, float]:
    """(media type, width px, height px) of a PNG or an SVG; ``PlanError`` otherwise."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlanError(f"floor plan {path}: cannot read: {exc.strerror or exc}") from None
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise PlanError(f"floor plan {path}: a truncated PNG (no IHDR header)")
        w, h = struct.unpack(">II", data[16:24])
        if not w or not h:
            raise PlanError(f"floor plan {path}: the PNG is {w}x{h} pixels")
        return "image/png", float(w), float(h)
    head = data[:512].lstrip().lower()
    if head.startswith((b"<?xml", b"<svg", b"<!--", b"<!doctype svg")):
        return ("image/svg+xml", *_svg_size(path, data))
    raise PlanError(f"floor plan {path}: not a PNG or SVG image")


def _svg_size(path: Path, data: bytes) -> tuple[float, float]:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise PlanError(f"floor plan {path}: not well-formed SVG: {exc}") from None
    if not root.tag.endswith("svg"):
        raise PlanError(f"floor plan {path}: the root element is <{root.tag}>, not <svg>")
    w, h = (SVG_LENGTH.match(root.get(k, "")) for k in ("width", "height"))
    if w and h:
        return float(w.group(1)), float(h.group(1))
    box = (root.get("viewBox") or "").replace(",", " ").split()
    if len(box) == 4:
        try:
            bw, bh = float(box[2]), float(box[3])
        except ValueError:
            bw = bh = 0.0
        if bw > 0 and bh > 0:
            return bw, bh
    raise PlanError(f"floor plan {path}: the SVG gives no size (width/height in px or a viewBox)")


def _pair(v: Any, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise PlanError(f"floor plan: {what} must be two finite numbers, got {v!r}")
    return a


def matrix_from_points(points: list[dict[str, Any]]) -> np.ndarray:
    """The 2x3 pixel -> map matrix from 2 or 3 ``{pixel, map}`` reference points."""
    if len(points) not in (2, 3):
        raise PlanError(f"floor plan: give 2 or 3 reference points, got {len(points)}")
    px = np.array(
        [_pair(p.get("pixel"), f"reference point {i + 1} pixel") for i, p in enumerate(points)]
    )
    mp = np.array(
        [_pair(p.get("map"), f"reference point {i + 1} map") for i, p in enumerate(points)]
    )
    for a in range(len(points)):
        for b in range(a + 1, len(points)):
            if np.hypot(*(px[a] - px[b])) < MIN_SPAN_PX or np.hypot(*(mp[a] - mp[b])) < MIN_SPAN_M:
                raise PlanError(f"floor plan: reference points {a + 1} and {b + 1} coincide")
    if len(points) == 2:
        # Complex numbers: map = k * conj-flipped pixel + c (v points down, y up).
        p1, p2 = complex(px[0, 0], -px[0, 1]), complex(px[1, 0], -px[1, 1])
        m1, m2 = complex(*mp[0]), complex(*mp[1])
        k = (m2 - m1) / (p2 - p1)
        c = m1 - k * p1
        return np.array([[k.real, k.imag, c.real], [k.imag, -k.real, c.imag]])
    a = np.column_stack([px, np.ones(3)])
    if abs(np.linalg.det(a)) < 1e-6 * max(1.0, np.abs(px).max() ** 2):
        raise PlanError("floor plan: the three reference pixels lie on one line")
    m = np.linalg.solve(a, mp).T  # (2, 3)
    if abs(np.linalg.det(m[:, :2])) < 1e-12:
        raise PlanError("floor plan: the three reference map points lie on one line")
    return m


def matrix_from_scale(
    metres_per_pixel: float, origin_pixel: Any, rotation_deg: float
) -> np.ndarray:
    if not (math.isfinite(metres_per_pixel) and metres_per_pixel > 0):
        raise PlanError(f"floor plan: metres_per_pixel must be > 0, got {metres_per_pixel}")
    if not math.isfinite(rotation_deg):
        raise PlanError("floor plan: rotation_deg must be a finite number")
    u0, v0 = _pair(origin_pixel, "origin_pixel")
    th = math.radians(rotation_deg)
    c, s = math.cos(th) * metres_per_pixel, math.sin(th) * metres_per_pixel
    lin = np.array([[c, s], [s, -c]])  # rotate after flipping v (down) to y (up)
    return np.column_stack([lin, -lin @ np.array([u0, v0])])


def load_plan(
    path: str | Path,
    reference_points: list[dict[str, Any]] | None = None,
    metres_per_pixel: float | None = None,
    origin_pixel: Any = (0.0, 0.0),
    rotation_deg: float = 0.0,
) -> FloorPlan:
    """Read the image's size and build its placement; ``PlanError`` on any fault."""
    p = Path(path)
    if not p.is_file():
        raise PlanError(f"floor plan {p}: no such file")
    media, w, h = image_size(p)
    if reference_points and metres_per_pixel is not None:
        raise PlanError("floor plan: give reference_points or metres_per_pixel, not both")
    if reference_points:
        m = matrix_from_points(reference_points)
    elif metres_per_pixel is not None:
        m = matrix_from_scale(metres_per_pixel, origin_pixel, rotation_deg)
    else:
        raise PlanError("floor plan: place it with reference_points or metres_per_pixel")
    if np.linalg.det(m[:, :2]) > 0:  # a v-down image kept unmirrored has a negative determinant
        raise PlanError("floor plan: the placement mirrors the image (check the reference points)")
    (a, b, c), (d, e, f) = (float(v) for v in m[0]), (float(v) for v in m[1])
    return FloorPlan(p, media, w, h, ((a, b, c), (d, e, f)))
