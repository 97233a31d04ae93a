"""Reader for libRSF's plain-text data sets (one measurement per line), as event streams.

libRSF (TU Chemnitz, Tim Pfeifer; https://github.com/TUC-ProAut/libRSF) stores a data set as
text lines whose first word names the measurement. The three this reader understands, as the
data sets' readme documents them (columns 1-based, whitespace-separated):

* ``range2 t range var x y id snr``: a 2-D range (m) with its variance (m^2) to the UWB
  module ``id`` at the surveyed position ``(x, y)`` (m, world frame); ``snr`` is unused (0);
* ``odom2diff t v_right v_left v_y wheelbase var_r var_l var_y``: differential-drive wheel
  speeds (m/s) and the wheel distance (m); the readme numbers the three variances 9-11, the
  files have them in columns 7-9 (nine columns in all), which is what is read. The robot's
  speed is ``(v_r + v_l) / 2`` and its turn rate ``(v_r - v_l) / wheelbase``;
* ``point2 t x y c11 c12 c21 c22``: ground truth position (m; the covariance is zeros).

Input files hold ``range2`` and ``odom2diff`` lines; ground-truth files ``point2`` lines. Blank
lines and lines starting with ``#`` are skipped. Anything else is an error naming the file
and line (:class:`LibrsfError`). The anchors' positions come from the ``range2`` lines
themselves (an anchor whose position changes between lines is an error: it is surveyed).

The data sets have one robot (subject 1 here) and no heading truth: the ground truth's heading
is taken from its direction of travel (:func:`heading_from_path`), which is what a
differential-drive robot driving forward does; heading figures are therefore approximate.

Used with the Labyrinth UWB set (``../shared/datasets/labyrinth-uwb/``, libRSF
``datasets/Indoor_UWB``): Copyright 2017-2023 Tim Pfeifer (TU Chemnitz), Creative Commons
Attribution-ShareAlike 4.0 International.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gateway.estimator.events import Odometry, RangeReading, Ranges, time_order
from gateway.estimator.models import wrap

ROBOT = 1
ANCHOR_MOVED_M = 1e-3  # an anchor's lines may disagree on its position by at most this
MIN_TRAVEL_FOR_HEADING_M = 0.05  # the path's direction is taken over at least this distance
FIELDS = {"range2": 7, "odom2diff": 6, "point2": 3}  # numbers after the type, at least
INPUT_TYPES = ("range2", "odom2diff")


class LibrsfError(ValueError):
    """Not a libRSF data set file; the message names the file and line."""


@dataclass
class LibrsfData:
    path: Path
    odometry: np.ndarray  # (K,3) t s, v m/s, w rad/s
    ranges: np.ndarray  # (M,4) t s, anchor id, range m, sigma m
    anchors: dict[int, np.ndarray] = field(default_factory=dict)  # id -> (x, y) m
    groundtruth: np.ndarray | None = None  # (G,4) t, x, y, heading (unwrapped, from the path)

    @property
    def start_time(self) -> float:
        return float(min(self.odometry[0, 0], self.ranges[0, 0]))

    def initial_pose(self) -> tuple[float, np.ndarray]:
        """Ground-truth pose at the first odometry time (needs ``groundtruth``)."""
        if self.groundtruth is None:
            raise LibrsfError(f"{self.path}: no ground truth loaded (--ground-truth)")
        t0 = float(self.odometry[0, 0])
        return t0, interp_truth(self.groundtruth, np.array([t0]))[0]


def _rows(path: Path, allowed: tuple[str, ...]) -> dict[str, list[tuple[int, list[float]]]]:
    out: dict[str, list[tuple[int, list[float]]]] = {k: [] for k in allowed}
    with open(path, encoding="utf-8", errors="replace") as fh:
        for n, line in enumerate(fh, 1):
            words = line.split()
            if not words or words[0].startswith("#"):
                continue
            kind = words[0]
            if kind not in allowed:
                raise LibrsfError(
                    f"{path}:{n}: unknown measurement type {kind[:40]!r} "
                    f"(this file may hold {', '.join(allowed)})"
                )
            if len(words) - 1 < FIELDS[kind]:
                raise LibrsfError(
                    f"{path}:{n}: {kind} needs at least {FIELDS[kind]} numbers, got "
                    f"{len(words) - 1}"
                )
            try:
                vals = [float(w) for w in words[1:]]
            except ValueError:
                raise LibrsfError(
                    f"{path}:{n}: {kind}: not a number in {line.strip()[:80]!r}"
                ) from None
            if not all(math.isfinite(v) for v in vals):
                raise LibrsfError(f"{path}:{n}: {kind}: values must be finite")
            out[kind].append((n, vals))
    return out


def _ranges(path: Path, rows: list[tuple[int, list[float]]]) -> tuple[np.ndarray, dict]:
    anchors: dict[int, np.ndarray] = {}
    out = []
    for n, (t, r, var, x, y, aid, *_) in rows:
        if r < 0:
            raise LibrsfError(f"{path}:{n}: range2: negative range {r} m")
        if var <= 0:
            raise LibrsfError(f"{path}:{n}: range2: variance must be > 0 (got {var})")
        if aid != int(aid) or aid < 0:
            raise LibrsfError(f"{path}:{n}: range2: module id {aid} is not an id")
        pos = np.array([x, y])
        known = anchors.setdefault(int(aid), pos)
        if np.hypot(*(known - pos)) > ANCHOR_MOVED_M:
            raise LibrsfError(
                f"{path}:{n}: range2: module {int(aid)} at ({x}, {y}), earlier at "
                f"({known[0]}, {known[1]}): a surveyed anchor does not move"
            )
        out.append((t, int(aid), r, math.sqrt(var)))
    return np.array(out, float).reshape(-1, 4), anchors


def _odometry(path: Path, rows: list[tuple[int, list[float]]]) -> np.ndarray:
    out = []
    for n, (t, vr, vl, _vy, base, *_) in rows:
        if base <= 0:
            raise LibrsfError(f"{path}:{n}: odom2diff: wheel distance must be > 0 (got {base})")
        out.append((t, 0.5 * (vr + vl), (vr - vl) / base))
    return np.array(out, float).reshape(-1, 3)


def load(input_file: str | Path, ground_truth: str | Path | None = None) -> LibrsfData:
    """Read an input file (``range2``/``odom2diff``) and, optionally, its ground truth."""
    path = Path(input_file)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    rows = _rows(path, INPUT_TYPES)
    ranges, anchors = _ranges(path, rows["range2"])
    odo = _odometry(path, rows["odom2diff"])
    if not len(odo):
        raise LibrsfError(f"{path}: no odom2diff lines (the robot's odometry)")
    if not len(ranges):
        raise LibrsfError(f"{path}: no range2 lines")
    odo = odo[np.argsort(odo[:, 0], kind="stable")]
    ranges = ranges[np.argsort(ranges[:, 0], kind="stable")]
    gt = None
    if ground_truth is not None:
        gpath = Path(ground_truth)
        if not gpath.is_file():
            raise FileNotFoundError(f"{gpath}: no such file")
        pts = np.array([v[:3] for _, v in _rows(gpath, ("point2",))["point2"]], float)
        if len(pts) < 2:
            raise LibrsfError(f"{gpath}: needs at least 2 point2 lines")
        pts = pts[np.argsort(pts[:, 0], kind="stable")]
        gt = np.column_stack([pts, heading_from_path(pts[:, 1:3])])
    return LibrsfData(path, odo, ranges, anchors, gt)


def heading_from_path(xy: np.ndarray) -> np.ndarray:
    """Unwrapped heading (rad) of a path ``(G,2)``: the direction to the first point at least
    :data:`MIN_TRAVEL_FOR_HEADING_M` ahead (the last direction held near the end, the first
    one before the robot moves)."""
    g = len(xy)
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    ahead = np.searchsorted(dist, dist + MIN_TRAVEL_FOR_HEADING_M)
    heading = np.full(g, np.nan)
    ok = ahead < g
    d = xy[np.minimum(ahead, g - 1)] - xy
    heading[ok] = np.arctan2(d[ok, 1], d[ok, 0])
    if not ok.any():
        return np.zeros(g)
    valid = np.flatnonzero(ok)
    heading = np.interp(np.arange(g), valid, np.unwrap(heading[valid]))
    return heading


def interp_truth(gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ground truth (t, x, y, unwrapped heading) at times ``t`` -> (len(t), 3)."""
    cols = [np.interp(t, gt[:, 0], gt[:, k]) for k in (1, 2, 3)]
    cols[2] = wrap(cols[2])
    return np.column_stack(cols)


def events(data: LibrsfData, duration: float | None = None) -> list[Odometry | Ranges]:
    """Odometry and range events of the robot (subject :data:`ROBOT`) merged by time; ranges
    taken at one time form one batch, each with the file's own sigma."""
    t_end = data.start_time + duration if duration is not None else math.inf
    evs: list[Odometry | Ranges] = [
        Odometry(float(t), ROBOT, float(v), float(w)) for t, v, w in data.odometry if t <= t_end
    ]
    r = data.ranges[data.ranges[:, 0] <= t_end]
    if len(r):
        times, starts = np.unique(r[:, 0], return_index=True)
        for t, a, b in zip(times, starts, [*starts[1:], len(r)], strict=True):
            items = tuple(
                RangeReading(int(aid), False, float(rg), float(sd), None)
                for _, aid, rg, sd in r[a:b]
            )
            evs.append(Ranges(float(t), ROBOT, items))
    evs.sort(key=time_order)
    return evs
