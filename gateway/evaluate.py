"""``zigloc eval mrclam``: run an estimator over the MRCLAM data set and score it."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from gateway.datasets import mrclam
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, mrclam_config
from gateway.estimator.metrics import Track, landmark_rmse, summarize, track_metrics
from gateway.estimator.stream import StreamingEstimator
from gateway.tum import write_tum

SAMPLE_PERIOD_S = 0.5  # estimates are scored on this grid for every robot
ROBOT_SUBJECT_MAX = 5


def to_obs(obs: tuple[tuple[int, float, float], ...]) -> list[Obs]:
    return [Obs(s, s <= ROBOT_SUBJECT_MAX, r, b) for s, r, b in obs]


def run_mrclam(
    directory: str | Path,
    estimator: str = "pso-fastslam",
    config: FilterConfig | None = None,
    robots: list[int] | None = None,
    duration: float | None = None,
    trajectory_dir: str | Path | None = None,
) -> dict[str, Any]:
    data = mrclam.load(directory, robots, duration)
    cfg = config or mrclam_config()
    est = StreamingEstimator(cfg, estimator)
    for rid in data.robots:
        t0, pose = data.initial_pose(rid)
        est.add_robot(rid, t0, pose)
    evs = mrclam.events(data)
    tracks = {rid: Track.empty() for rid in data.robots}
    next_sample = data.start_time
    wall0 = time.perf_counter()
    for e in evs:
        if e.t >= next_sample:
            _sample(est, tracks)
            next_sample += SAMPLE_PERIOD_S
        if e.kind == 0:
            est.odometry(e.robot, e.t, e.v, e.w)
        else:
            est.observe(e.robot, e.t, [o for o in to_obs(e.obs) if o.subject in data.robots
                                        or o.subject > ROBOT_SUBJECT_MAX])
    est.flush()
    _sample(est, tracks)
    wall = time.perf_counter() - wall0
    return score(data, est, tracks, wall, estimator, cfg, trajectory_dir)


def _sample(est: StreamingEstimator, tracks: dict[int, Track]) -> None:
    for rid, e in est.estimate().items():
        tracks[rid].add(e.t, e.mean, e.cov)


def score(data: mrclam.MrclamData, est: StreamingEstimator, tracks: dict[int, Track],
          wall: float, estimator: str, cfg: FilterConfig, trajectory_dir: str | Path | None
          ) -> dict[str, Any]:
    per_robot = {}
    for rid, tr in tracks.items():
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, np.asarray(tr.t))
        per_robot[rid] = track_metrics(tr, truth)
        if trajectory_dir is not None:
            write_tum(Path(trajectory_dir) / f"robot{rid}.tum", tr)
    lm_rmse, n_lm = landmark_rmse(est.landmarks(), data.landmarks)
    span = max(float(r.odometry[-1, 0]) for r in data.robots.values()) - data.start_time
    out: dict[str, Any] = {
        "estimator": estimator,
        "particles": cfg.particles if estimator in ("pso-fastslam", "fastslam") else None,
        **summarize(per_robot),
        "rmse_landmark_m": lm_rmse,
        "landmarks_estimated": n_lm,
        "steps": est.counters.odometry + est.counters.observations,
        "observation_events": est.counters.observations,
        "wall_s": wall,
        "data_s": span,
        "realtime_factor": span / wall if wall > 0 else float("inf"),
        "robots": {str(k): v for k, v in per_robot.items()},
    }
    return out
