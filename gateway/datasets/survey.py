"""Surveyed landmark maps: a CSV file of ``id,x,y[,sigma_x,sigma_y]`` (world frame, metres).

One landmark per line; ``#`` starts a comment; a first line whose ``id`` is not a number is a
header. ``sigma_x``/``sigma_y`` (m, 1 sigma) default to ``default_sigma_m``. Ids are the
subjects robots report (SPEC.md: 0-65535). Every error names the line.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

MAX_LANDMARK_ID = 65535


class SurveyError(ValueError):
    """The file is not a surveyed map; the message names the line."""


def parse_survey(
    text: str, default_sigma_m: float = 0.01, source: str = "map"
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Landmark id -> (position (2,), covariance (2,2) diag(sigma_x^2, sigma_y^2))."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    rows = csv.reader(io.StringIO(text))
    for n, row in enumerate(rows, 1):
        cells = [c.strip() for c in row]
        if not cells or not cells[0] or cells[0].startswith("#"):
            continue
        if "#" in ",".join(cells):
            cells = [c for c in ",".join(cells).split("#", 1)[0].split(",") if c.strip()]
            cells = [c.strip() for c in cells]
        if not out and n <= 2 and not _is_number(cells[0]):
            continue  # a header line
        if len(cells) not in (3, 5):
            raise SurveyError(
                f"{source}:{n}: expected id,x,y or id,x,y,sigma_x,sigma_y (got {len(cells)} fields)"
            )
        try:
            lid = int(cells[0])
            vals = [float(c) for c in cells[1:]]
        except ValueError:
            raise SurveyError(f"{source}:{n}: not a number in {','.join(cells)!r}") from None
        if not 0 <= lid <= MAX_LANDMARK_ID:
            raise SurveyError(f"{source}:{n}: landmark id {lid} outside 0-{MAX_LANDMARK_ID}")
        if not all(math.isfinite(v) for v in vals):
            raise SurveyError(f"{source}:{n}: values must be finite")
        sx, sy = (vals[2], vals[3]) if len(vals) == 4 else (default_sigma_m, default_sigma_m)
        if sx <= 0 or sy <= 0:
            raise SurveyError(f"{source}:{n}: sigmas must be > 0 (got {sx}, {sy})")
        if lid in out:
            raise SurveyError(f"{source}:{n}: landmark {lid} listed twice")
        out[lid] = (np.array(vals[:2]), np.diag([sx * sx, sy * sy]))
    if not out:
        raise SurveyError(f"{source}: no landmarks in it")
    return out


def load_survey(
    path: str | Path, default_sigma_m: float = 0.01
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SurveyError(f"{p}: cannot read the surveyed map: {exc}") from None
    return parse_survey(text, default_sigma_m, str(p))


def format_survey(landmarks: dict[int, tuple[np.ndarray, np.ndarray]]) -> str:
    """The CSV form of ``landmarks`` (e.g. a mapped run kept as the site's survey)."""
    lines = ["id,x,y,sigma_x,sigma_y"]
    for lid, (m, c) in sorted(landmarks.items()):
        sx, sy = math.sqrt(max(c[0][0], 1e-12)), math.sqrt(max(c[1][1], 1e-12))
        lines.append(f"{lid},{m[0]:.4f},{m[1]:.4f},{sx:.4f},{sy:.4f}")
    return "\n".join(lines) + "\n"


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
