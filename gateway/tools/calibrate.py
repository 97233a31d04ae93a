"""``zigloc calibrate``: fit the range sensor's model and noise from a journal and a surveyed map.

No motion capture needed. The journal (the daemon's raw radio traffic) is replayed through the
same pipeline as ``zigloc replay``, with the surveyed map framing every pose (robots join by
search; see ``gateway.estimator.joining``). Each landmark sighting is then compared with what a
sensor at the robot's *estimated* pose would have seen of the surveyed landmark:

* range model ``r_measured = r * (1 + k0 + k2 * b**2) + bias`` (``SensorNoise.range_*``) by
  linear least squares on ``r_measured - r`` against ``(r, r b^2, 1)``;
* noise: ``sigma_range_m + sigma_range_per_m * r`` fitted to the residual sd in range bands,
  and the bearing residual sd.

The estimated poses carry the filter's error, and the filter ran with the sensor model being
fitted, so the fit is iterated (``passes``, default 2: the second replay uses the first fit).
Pose error inflates the fitted noise a little; that is the noise the filter must then allow for.
Sightings more than 1 m / 0.3 rad off (misidentified barcodes) are dropped and counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gateway.config import load_config
from gateway.core.registry import Registry
from gateway.datasets.survey import load_survey
from gateway.estimator.config import SensorNoise
from gateway.estimator.events import EstimatorEvent, Observations
from gateway.estimator.models import wrap
from gateway.runtime.feed import EstimatorFeed
from gateway.tools.replay import feed_journal

OUTLIER_RANGE_M = 1.0
OUTLIER_BEARING_RAD = 0.3
RANGE_BANDS_M = ((0.0, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 5.0), (5.0, 100.0))


@dataclass
class SensorFit:
    k0: float
    k2: float
    bias_m: float
    sigma_range_m: float
    sigma_range_per_m: float
    sigma_bearing_rad: float
    max_bearing_rad: float  # the largest |bearing| seen: the fit's validity (half field of view)
    n: int
    outliers: int
    residual_sd_before_m: float
    residual_sd_after_m: float
    bands: list[tuple[float, float, float, int]]  # lo, hi, residual sd m, count

    def sensor_overrides(self) -> dict[str, float]:
        return {
            "range_scale_error": round(self.k0, 4),
            "range_scale_per_rad2": round(self.k2, 3),
            "range_bias_m": round(self.bias_m, 4),
            "sigma_range_m": round(self.sigma_range_m, 4),
            "sigma_range_per_m": round(self.sigma_range_per_m, 4),
            "sigma_bearing_rad": round(self.sigma_bearing_rad, 4),
            "range_calibration_max_bearing_rad": round(self.max_bearing_rad, 3),
        }

    def toml(self) -> str:
        lines = ["[estimator.filter.sensor]"]
        lines += [f"{k} = {v}" for k, v in self.sensor_overrides().items()]
        return "\n".join(lines) + "\n"


def _replay(
    journal: Path, config: str | None, surveyed: dict[int, Any], sensor: dict[str, float] | None,
    profile: str | None, estimator: str, clock_scale: float | None,
) -> tuple[list[tuple[int, float, int, float, float]], dict[int, np.ndarray]]:  # fmt: skip
    """Replay; return the landmark sightings (robot, t, landmark, range, bearing) and each
    robot's estimated track (T,4: t, x, y, yaw)."""
    overrides: dict[str, Any] = {}
    if profile:
        overrides["estimator"] = {"profile": profile}
    cfg = load_config(config, overrides)
    fc = cfg.estimator.filter_config()
    if sensor:
        fc = fc.model_copy(update={"sensor": fc.sensor.model_copy(update=sensor)})
    registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
    feed = EstimatorFeed(fc, estimator, 10**9, lambda poses: None, surveyed=surveyed)
    seen: list[tuple[int, float, int, float, float]] = []
    put = feed.put

    def record(ev: EstimatorEvent, arrival: float) -> bool:
        if isinstance(ev, Observations):
            seen.extend(
                (ev.robot, ev.t, o.subject, o.range, o.bearing)
                for o in ev.items
                if not o.is_robot and o.subject in surveyed
            )
        return put(ev, arrival)

    feed.put = record  # type: ignore[method-assign]
    tracks: dict[int, list[tuple[float, float, float, float]]] = {}

    def sample() -> None:
        for rid, e in feed.est.estimate().items():
            tr = tracks.setdefault(rid, [])
            if not tr or e.t > tr[-1][0]:
                tr.append((e.t, float(e.mean[0]), float(e.mean[1]), float(e.mean[2])))

    feed_journal(journal, registry, feed, clock_scale or cfg.estimator.clock_scale, sample)
    return seen, {r: np.array(v) for r, v in tracks.items() if len(v) > 1}


def fit_sensor(
    sightings: list[tuple[int, float, int, float, float]],
    tracks: dict[int, np.ndarray],
    surveyed: dict[int, Any],
) -> SensorFit:
    rows = [s for s in sightings if s[0] in tracks]
    if not rows:
        raise ValueError("no sightings of surveyed landmarks by a localized robot")
    a = np.array([(s[1], s[3], s[4]) for s in rows])
    rid = np.array([s[0] for s in rows])
    lm = np.array([surveyed[s[2]][0] for s in rows])
    pose = np.empty((len(rows), 3))
    for r, tr in tracks.items():
        sel = rid == r
        th = np.unwrap(tr[:, 3])
        pose[sel] = np.column_stack(
            [np.interp(a[sel, 0], tr[:, 0], tr[:, k]) for k in (1, 2)]
            + [np.interp(a[sel, 0], tr[:, 0], th)]
        )
    inside = np.array(
        [tracks[r][0, 0] <= t <= tracks[r][-1, 0] for r, t in zip(rid, a[:, 0], strict=True)]
    )
    d = lm - pose[:, :2]
    r_true = np.hypot(d[:, 0], d[:, 1])
    b_true = wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2])
    rm, bm = a[:, 1], a[:, 2]
    ok = inside & (np.abs(rm - r_true) < OUTLIER_RANGE_M)
    ok &= np.abs(wrap(bm - b_true)) < OUTLIER_BEARING_RAD
    r_true, b_true, rm, bm = r_true[ok], b_true[ok], rm[ok], bm[ok]
    if len(rm) < 10:
        raise ValueError(f"only {len(rm)} usable sightings: too few to fit")
    A = np.column_stack([r_true, r_true * bm**2, np.ones_like(r_true)])
    dr = rm - r_true
    (k0, k2, bias), *_ = np.linalg.lstsq(A, dr, rcond=None)
    res = dr - A @ np.array([k0, k2, bias])
    bands = []
    for lo, hi in RANGE_BANDS_M:
        sel = (r_true >= lo) & (r_true < hi)
        if sel.sum() >= 10:
            bands.append((lo, hi, float(np.std(res[sel])), int(sel.sum())))
    if len(bands) >= 2:
        mid = np.array(
            [(min(lo, r_true.max()) + min(hi, r_true.max())) / 2 for lo, hi, *_ in bands]
        )
        sd = np.array([b[2] for b in bands])
        w = np.array([b[3] for b in bands], float)
        slope, icpt = np.polyfit(mid, sd, 1, w=np.sqrt(w))
        slope = max(float(slope), 0.0)
        icpt = max(float(icpt), 0.005)
    else:
        slope, icpt = 0.0, float(np.std(res))
    return SensorFit(
        float(k0), float(k2), float(bias), icpt, slope, float(np.std(wrap(bm - b_true))),
        min(float(np.max(np.abs(bm))) + 0.01, float(np.pi)), len(rm), int((~ok).sum()),
        float(np.std(dr)), float(np.std(res)), bands,
    )  # fmt: skip


def calibrate(
    journal: str | Path,
    survey: str | Path,
    config: str | None = None,
    passes: int = 2,
    profile: str | None = None,
    estimator: str = "ekf-slam",
    clock_scale: float | None = None,
) -> list[SensorFit]:
    """Fit the sensor from ``journal`` against ``survey``; one fit per pass (the last is the
    answer). EKF-SLAM by default: deterministic, so two runs of the same journal agree."""
    surveyed = load_survey(survey)
    fits: list[SensorFit] = []
    sensor: dict[str, float] | None = None
    for _ in range(max(1, passes)):
        seen, tracks = _replay(
            Path(journal), config, surveyed, sensor, profile, estimator, clock_scale
        )
        fit = fit_sensor(seen, tracks, surveyed)
        fits.append(fit)
        SensorNoise(**fit.sensor_overrides())  # one the estimator refuses: an error here
        # The next replay corrects the ranges by this fit; its noise stays the profile's: the
        # fitted noise carries the pose error, and a filter told so trusts its sensor less,
        # localizes worse and inflates the next fit (measured: residual 0.13 -> 0.17 m).
        sensor = {k: v for k, v in fit.sensor_overrides().items() if not k.startswith("sigma")}
    return fits
