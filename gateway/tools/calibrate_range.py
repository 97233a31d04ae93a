"""``zigloc calibrate --dataset``: a range-only sensor's bias and scale from surveyed anchors.

UWB two-way ranges are typically a few percent long plus a constant (the antenna delay; see
``../shared/notes/range_only.md`` section 4), so the model is ``r_measured = (1 + k) r + b``
(``RangeSensor.range_scale_error`` ``k`` and ``range_bias_m`` ``b``). No motion capture is
needed: the data set is replayed through the estimator (EKF-SLAM, deterministic) with the
surveyed anchors framing every pose and the robots joining by search (no start poses), and
each range to a surveyed anchor is compared with the distance from the robot's *estimated*
position at that instant. ``r_measured - r`` is fitted by least squares against ``(r, 1)``;
readings more than ``max(OUTLIER_M, 5 MAD)`` off the first fit (non-line-of-sight, a wrong
anchor) are dropped and counted, and the noise ``sigma_range_m + sigma_range_per_m r`` is
fitted to the residual sd in range bands. The estimated poses were computed with the sensor
model being fitted, so the fit is iterated: each replay corrects the ranges by the last fit.

Data sets: a libRSF text file (its ``range2`` lines name the anchors' surveyed positions) or
an MRCLAM directory read range-only (its ``Landmark_Groundtruth.dat`` is the survey); a
surveyed-map CSV (``--map``) replaces the file's own survey. The fitted section is a
``[estimator.filter.range_sensor]`` TOML table that ``zigloc eval --config`` and the daemon
read.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gateway.datasets import librsf, mrclam
from gateway.estimator.config import FilterConfig, RangeSensor
from gateway.estimator.events import Observations, Odometry, Ranges
from gateway.tools.evaluate import KNOWN_MAP_SIGMA_FLOOR_M, run_events

OUTLIER_M = 0.5
BANDS_M = ((0.0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 5.0), (5.0, 1e9))


@dataclass
class RangeFit:
    scale_error: float
    bias_m: float
    sigma_range_m: float
    sigma_range_per_m: float
    n: int
    outliers: int
    residual_sd_before_m: float
    residual_sd_after_m: float

    def overrides(self) -> dict[str, float]:
        """The fitted ``[estimator.filter.range_sensor]`` settings: a line, so the profile's
        bearing-dependent term (``range_scale_per_rad2``) is set to 0 with it."""
        return {
            "range_scale_error": round(self.scale_error, 4),
            "range_scale_per_rad2": 0.0,
            "range_bias_m": round(self.bias_m, 4),
            "sigma_range_m": round(self.sigma_range_m, 4),
            "sigma_range_per_m": round(self.sigma_range_per_m, 4),
        }

    def toml(self) -> str:
        lines = ["[estimator.filter.range_sensor]"]
        return "\n".join(lines + [f"{k} = {v}" for k, v in self.overrides().items()]) + "\n"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def fit_ranges(measured: np.ndarray, true: np.ndarray) -> RangeFit:
    """Least-squares ``measured = (1 + k) true + b`` with outliers dropped, and the noise."""
    if len(measured) < 10:
        raise ValueError(f"only {len(measured)} ranges to surveyed anchors: too few to fit")
    A = np.column_stack([true, np.ones_like(true)])
    dr = measured - true
    coef, *_ = np.linalg.lstsq(A, dr, rcond=None)
    res = dr - A @ coef
    mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    ok = np.abs(res) < max(OUTLIER_M, 5.0 * mad)
    coef, *_ = np.linalg.lstsq(A[ok], dr[ok], rcond=None)
    res = dr[ok] - A[ok] @ coef
    r = true[ok]
    mids, sds, ns = [], [], []
    for lo, hi in BANDS_M:
        sel = (r >= lo) & (r < hi)
        if sel.sum() >= 10:
            mids.append(float(np.median(r[sel])))
            sds.append(float(np.std(res[sel])))
            ns.append(float(sel.sum()))
    if len(mids) >= 2:
        slope, icpt = np.polyfit(mids, sds, 1, w=np.sqrt(ns))
        slope, icpt = max(float(slope), 0.0), max(float(icpt), 0.005)
    else:
        slope, icpt = 0.0, max(float(np.std(res)), 0.005)
    return RangeFit(float(coef[0]), float(coef[1]), icpt, slope, int(ok.sum()), int((~ok).sum()),
                    float(np.std(dr)), float(np.std(res)))  # fmt: skip


Truth = dict[int, Any]  # robot -> callable(times (T,)) -> positions (T,2)


def _dataset(
    kind: str, path: str | Path, with_truth: bool
) -> tuple[list[Odometry | Observations | Ranges], dict[int, np.ndarray], list[int], Truth | None]:
    """(events, surveyed anchors id -> (x, y), robot ids, ground truth if asked) of a
    range-only data set (a libRSF file's truth: the file beside it, ``_Input`` -> ``_GT``)."""
    if kind == "librsf":
        gt = str(path).replace("_Input", "_GT") if with_truth else None
        if gt == str(path):
            raise ValueError(f"{path}: no ground-truth file beside it (name *_Input*)")
        d = librsf.load(path, gt)
        truth = None
        if d.groundtruth is not None:
            g = d.groundtruth
            truth = {librsf.ROBOT: lambda t: librsf.interp_truth(g, t)[:, :2]}
        return librsf.events(d), d.anchors, [librsf.ROBOT], truth
    data = mrclam.load(path)
    truth = None
    if with_truth:
        truth = {
            r: (lambda t, g=data.robots[r].groundtruth: mrclam.interp_pose(g, t)[:, :2])
            for r in data.robots
        }
    return mrclam.events(data, range_only=True), data.landmarks, sorted(data.robots), truth


def _pairs(
    evs: list[Odometry | Observations | Ranges], points: dict[int, np.ndarray], where: Truth
) -> tuple[np.ndarray, np.ndarray]:
    """(measured, true) range of every reading to a surveyed point, the observer at
    ``where[robot](t)``."""
    meas, true = [], []
    for rid, at in where.items():
        mine = [e for e in evs if isinstance(e, Ranges) and e.robot == rid]
        if not mine:
            continue
        pos = at(np.array([e.t for e in mine]))
        for e, p in zip(mine, pos, strict=True):
            if not np.all(np.isfinite(p)):
                continue
            for o in e.items:
                if not o.is_robot and o.subject in points:
                    meas.append(o.range)
                    true.append(float(np.hypot(*(points[o.subject] - p))))
    return np.array(meas), np.array(true)


def calibrate_dataset(
    kind: str,
    path: str | Path,
    config: FilterConfig,
    survey: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    passes: int = 2,
    estimator: str = "ekf-slam",
    use_truth: bool = False,
) -> list[RangeFit]:
    """One fit per pass (the last is the answer); ``config`` the fleet's filter settings.
    ``use_truth``: the data set's ground-truth positions instead of the estimated ones (one
    pass, no estimator: the fit a motion-capture site gets)."""
    evs, anchors, robots, truth = _dataset(kind, path, use_truth)
    if survey is None:
        floor = np.eye(2) * KNOWN_MAP_SIGMA_FLOOR_M**2
        survey = {k: (np.asarray(v, float), floor) for k, v in anchors.items()}
    points = {k: m for k, (m, _) in survey.items()}
    if truth is not None:
        return [fit_ranges(*_pairs(evs, points, truth))]
    t0 = min(e.t for e in evs)
    initial = {r: (t0, np.zeros(3)) for r in robots}
    landmark_min = min(points) if points else max(robots) + 1
    fits: list[RangeFit] = []
    cfg = config
    for _ in range(max(1, passes)):
        res = run_events(
            evs, initial, lambda rid, t: np.zeros((len(t), 3)), points, estimator, cfg,
            landmark_min, known_map=survey, unknown_start=True,
        )  # fmt: skip
        where: Truth = {}
        for rid, tr in res["_tracks"].items():
            if len(tr.t) >= 2:
                tt, xy = np.asarray(tr.t), np.asarray(tr.mean)[:, :2]
                where[rid] = lambda t, tt=tt, xy=xy: np.where(
                    ((t >= tt[0]) & (t <= tt[-1]))[:, None],
                    np.column_stack([np.interp(t, tt, xy[:, 0]), np.interp(t, tt, xy[:, 1])]),
                    np.nan,
                )
        meas, true = _pairs(evs, points, where)
        if not len(meas):
            raise ValueError("no robot was localized against the surveyed anchors")
        fit = fit_ranges(meas, true)
        fits.append(fit)
        # The next replay corrects the ranges by this fit (its noise stays the profile's).
        rs: RangeSensor = cfg.range_sensor.model_copy(
            update={
                "range_scale_error": fit.scale_error,
                "range_bias_m": fit.bias_m,
                "range_scale_per_rad2": 0.0,  # the fit is a line
            }
        )
        RangeSensor.model_validate(rs.model_dump())  # one the estimator refuses: an error here
        cfg = cfg.model_copy(update={"range_sensor": rs})
    return fits
