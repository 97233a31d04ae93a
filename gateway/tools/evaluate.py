"""``zigloc eval mrclam`` and ``zigloc sim``: run an estimator over an event stream and score it."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gateway.datasets import mrclam
from gateway.datasets.mrclam import Event
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, mrclam_config
from gateway.estimator.metrics import Track, landmark_rmse, summarize, track_metrics
from gateway.estimator.stream import StreamingEstimator
from gateway.tools.tum import write_tum

SAMPLE_PERIOD_S = 0.5  # estimates are scored on this grid for every robot
KNOWN_MAP_SIGMA_FLOOR_M = 0.001


def to_obs(
    obs: tuple[tuple[int, float, float], ...], robots: Sequence[int], landmark_min: int
) -> list[Obs]:
    """Data-set tuples -> Obs; subjects that are neither known robots nor landmarks are dropped."""
    return [Obs(s, s in robots, r, b) for s, r, b in obs if s in robots or s >= landmark_min]


def run_events(
    events: Sequence[Event],
    initial: dict[int, tuple[float, np.ndarray]],
    truth_at: Callable[[int, np.ndarray], np.ndarray],
    landmarks_truth: dict[int, np.ndarray],
    estimator: str,
    cfg: FilterConfig,
    landmark_min: int,
    trajectory_dir: str | Path | None = None,
    on_sample: Callable[[StreamingEstimator], None] | None = None,
    known_map: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    est = StreamingEstimator(cfg, estimator)
    seed = getattr(est.backend, "seed_landmarks", None)
    if known_map and seed is not None:  # localization against a surveyed map
        seed(known_map)
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    robots = list(initial)
    tracks = {rid: Track.empty() for rid in robots}
    t_start = min(t for t, _ in initial.values())
    next_sample = t_start
    wall0 = time.perf_counter()
    for e in events:
        if e.t >= next_sample:
            _sample(est, tracks)
            next_sample += SAMPLE_PERIOD_S
            if on_sample:
                on_sample(est)
        if e.kind == 0:
            est.odometry(e.robot, e.t, e.v, e.w)
        else:
            est.observe(e.robot, e.t, to_obs(e.obs, robots, landmark_min))
    est.flush()
    _sample(est, tracks)
    wall = time.perf_counter() - wall0
    per_robot = {}
    truths = {}
    for rid, tr in tracks.items():
        truths[rid] = truth_at(rid, np.asarray(tr.t))
        per_robot[rid] = track_metrics(tr, truths[rid])
        if trajectory_dir is not None:
            write_tum(Path(trajectory_dir) / f"robot{rid}.tum", tr)
    lm_rmse, n_lm = landmark_rmse(est.landmarks(), landmarks_truth)
    span = (events[-1].t - t_start) if events else 0.0
    return {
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
        "_estimator": est,
        "_tracks": tracks,
        "_truth": truths,
        "_landmarks_truth": landmarks_truth,
    }


def _sample(est: StreamingEstimator, tracks: dict[int, Track]) -> None:
    """Record each robot's estimate, once per estimate time (TUM files need increasing t)."""
    for rid, e in est.estimate().items():
        tr = tracks[rid]
        if not tr.t or e.t > tr.t[-1]:
            tr.add(e.t, e.mean, e.cov)


def run_mrclam(
    directory: str | Path,
    estimator: str = "pso-fastslam",
    config: FilterConfig | None = None,
    robots: list[int] | None = None,
    duration: float | None = None,
    trajectory_dir: str | Path | None = None,
    known_map: bool = False,
) -> dict[str, Any]:
    """Replay MRCLAM; ``known_map`` starts every landmark at its surveyed position (the data
    set's Vicon sigma, floored at 1 mm) instead of mapping it (SLAM, the default)."""
    data = mrclam.load(directory, robots, duration)
    initial = {rid: data.initial_pose(rid) for rid in data.robots}
    surveyed = None
    if known_map:
        surveyed = {
            lid: (xy, np.diag(np.maximum(data.landmark_sigma[lid], KNOWN_MAP_SIGMA_FLOOR_M) ** 2))
            for lid, xy in data.landmarks.items()
        }
    return run_events(
        mrclam.events(data),
        initial,
        lambda rid, t: mrclam.interp_pose(data.robots[rid].groundtruth, t),
        data.landmarks,
        estimator,
        config or mrclam_config(),
        min(data.landmarks, default=max(data.robot_subjects) + 1),
        trajectory_dir,
        known_map=surveyed,
    )


def run_sim(
    scenario: str,
    estimator: str = "pso-fastslam",
    robots: int | None = None,
    particles: int = 100,
    iterations: int | None = None,
    seed: int = 0,
    duration: float | None = None,
    trajectory_dir: str | Path | None = None,
    pso_mode: str | None = None,
    map_consider: bool | None = None,
) -> dict[str, Any]:
    from gateway.tools.sim import LANDMARK_SUBJECT_BASE, simulate

    run = simulate(scenario, robots, seed, duration, particles=particles)
    cfg = run.config
    pso = cfg.pso
    if iterations is not None:
        pso = pso.model_copy(update={"iterations": iterations})
    if pso_mode is not None:
        pso = pso.model_copy(update={"mode": pso_mode})
    cfg = cfg.model_copy(update={"pso": pso})
    if map_consider is not None:
        cfg = cfg.model_copy(update={"map_consider": map_consider})

    def truth_at(rid: int, t: np.ndarray) -> np.ndarray:
        tr = run.truth[rid]
        th = np.unwrap(tr[:, 3])
        out = np.column_stack(
            [
                np.interp(t, tr[:, 0], tr[:, 1]),
                np.interp(t, tr[:, 0], tr[:, 2]),
                np.interp(t, tr[:, 0], th),
            ]
        )
        out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return out

    res = run_events(
        run.events,
        run.initial,
        truth_at,
        run.landmarks,
        estimator,
        cfg,
        LANDMARK_SUBJECT_BASE + 1,
        trajectory_dir,
    )
    res["scenario"] = scenario
    res["seed"] = seed
    return res


def public(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON-safe part of a result."""
    return {k: v for k, v in result.items() if not k.startswith("_")}
