"""Range-sensor calibration from ground truth: the residuals of a data set's sightings.

The MRCLAM cameras report, for a target at true range r (m) and bearing b (rad, body frame),
``r_measured ~ r * (1 + k0 + k2 * b**2)``: a per-camera scale error ``k0`` and an off-axis
term ``k2`` close to -1/2, the signature of a camera that measures depth along its optical
axis (``r cos b``) instead of range. :func:`fit_range_model` finds ``(k0, k2)`` by linear
least squares on the range residuals against Vicon poses; the estimator inverts the model
(``SensorNoise.range_scale_error`` / ``range_scale_per_rad2``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.datasets.mrclam import MrclamData, interp_pose
from gateway.estimator.config import SensorNoise
from gateway.estimator.models import calibrated_range, wrap

OUTLIER_RANGE_M = 1.0
OUTLIER_BEARING_RAD = 0.3


@dataclass(frozen=True)
class Sightings:
    """Measured and true range/bearing of every sighting of one kind, outliers dropped."""

    t: np.ndarray  # s, data-set clock
    robot: np.ndarray  # observer id
    range_measured: np.ndarray  # m
    bearing_measured: np.ndarray  # rad
    range_true: np.ndarray  # m, from Vicon poses
    bearing_true: np.ndarray  # rad
    outliers: int


@dataclass(frozen=True)
class RangeModel:
    k0: float
    k2: float  # 1/rad^2
    residual_sd_before_m: float
    residual_sd_after_m: float
    n: int


def sightings(data: MrclamData, of_robots: bool) -> Sightings:
    """Landmark sightings (``of_robots=False``) or robot-robot sightings, with truth."""
    rows: list[tuple[np.ndarray, ...]] = []
    for rid, r in data.robots.items():
        m = r.measurements
        if of_robots:
            m = m[np.isin(m[:, 1], list(data.robots))]
        else:
            m = m[np.isin(m[:, 1], list(data.landmarks))]
        if not len(m):
            continue
        pose = interp_pose(r.groundtruth, m[:, 0])
        target = np.empty((len(m), 2))
        for subject in np.unique(m[:, 1]).astype(int):
            sel = m[:, 1] == subject
            if of_robots:
                target[sel] = interp_pose(data.robots[subject].groundtruth, m[sel, 0])[:, :2]
            else:
                target[sel] = data.landmarks[subject]
        d = target - pose[:, :2]
        rt = np.hypot(d[:, 0], d[:, 1])
        bt = wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2])
        rows.append((m[:, 0], np.full(len(m), rid), m[:, 2], m[:, 3], rt, bt))
    t, robot, rm, bm, rt, bt = (np.concatenate(c) for c in zip(*rows, strict=True))
    ok = (np.abs(rm - rt) < OUTLIER_RANGE_M) & (np.abs(wrap(bm - bt)) < OUTLIER_BEARING_RAD)
    return Sightings(t[ok], robot[ok], rm[ok], bm[ok], rt[ok], bt[ok], int(np.sum(~ok)))


def fit_range_model(s: Sightings) -> RangeModel:
    """Least-squares ``(k0, k2)`` of ``r_measured - r = r * (k0 + k2 * b**2)``."""
    a = np.column_stack([s.range_true, s.range_true * s.bearing_measured**2])
    dr = s.range_measured - s.range_true
    (k0, k2), *_ = np.linalg.lstsq(a, dr, rcond=None)
    after = dr - a @ np.array([k0, k2])
    return RangeModel(float(k0), float(k2), float(np.std(dr)), float(np.std(after)), len(dr))


def calibrated_ranges(s: Sightings, sensor: SensorNoise) -> np.ndarray:
    """The sightings' ranges (m) as the estimator sees them with ``sensor``'s calibration."""
    return calibrated_range(s.range_measured, s.bearing_measured, sensor)
