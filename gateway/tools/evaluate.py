"""``zigloc eval mrclam`` and ``zigloc sim``: run an estimator over an event stream and score it."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from gateway.datasets import librsf, mrclam
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, mrclam_config
from gateway.estimator.events import Observations, Odometry, RangeReading, Ranges
from gateway.estimator.metrics import (
    Track,
    aligned,
    landmark_rmse,
    rigid_fit,
    summarize,
    track_metrics,
)
from gateway.estimator.models import wrap
from gateway.estimator.stream import StreamingEstimator
from gateway.tools.tum import write_tum
from gateway.worlds.silence import Silence

SAMPLE_PERIOD_S = 0.5  # estimates are scored on this grid for every robot
KNOWN_MAP_SIGMA_FLOOR_M = 0.001
UNKNOWN_START_SETTLE_S = 60.0  # unknown starts: scored (and aligned) after this much data


def known_subjects(obs: tuple[Obs, ...], robots: Sequence[int], landmark_min: int) -> list[Obs]:
    """The observations of robots in ``robots`` and of landmarks (ids from ``landmark_min``);
    the rest (robots not in the run, unknown subjects) are dropped."""
    return [o for o in obs if (o.subject in robots if o.is_robot else o.subject >= landmark_min)]


def known_ranges(
    items: tuple[RangeReading, ...], robots: Sequence[int], landmark_min: int
) -> tuple[RangeReading, ...]:
    """:func:`known_subjects` for range-only readings."""
    return tuple(
        o for o in items if (o.subject in robots if o.is_robot else o.subject >= landmark_min)
    )


def run_events(
    events: Sequence[Odometry | Observations | Ranges],
    initial: dict[int, tuple[float, np.ndarray]],
    truth_at: Callable[[int, np.ndarray], np.ndarray],
    landmarks_truth: dict[int, np.ndarray],
    estimator: str,
    cfg: FilterConfig,
    landmark_min: int,
    trajectory_dir: str | Path | None = None,
    on_sample: Callable[[StreamingEstimator], None] | None = None,
    known_map: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    unknown_start: bool = False,
    silences: Sequence[Silence] = (),
) -> dict[str, Any]:
    """Replay ``events``; score every robot against ``truth_at``.

    ``unknown_start``: robots are added without start poses (they join by search; see
    ``gateway.estimator.joining``) and are scored after the first
    :data:`UNKNOWN_START_SETTLE_S` of data. Without ``known_map`` the frame is then arbitrary,
    so estimates are first aligned onto the truth by one rigid 2-D transform (rotation and
    translation, no scale; least squares over all robots' samples after the settling time
    together, Kabsch/Umeyama): ``aligned``. With a surveyed map no alignment is done.
    """
    est = StreamingEstimator(cfg, estimator)
    if known_map:  # localization against a surveyed map
        est.set_surveyed_map(known_map)
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, None if unknown_start else pose)
    robots = list(initial)
    tracks = {rid: Track.empty() for rid in robots}
    t_start = min(t for t, _ in initial.values())
    wall0 = time.perf_counter()
    _play(est, events, robots, landmark_min, tracks, t_start, silences, on_sample)
    wall = time.perf_counter() - wall0
    settle = t_start + (UNKNOWN_START_SETTLE_S if unknown_start else -1.0)
    per_robot, truths, alignment = _score(
        tracks, truth_at, settle, unknown_start and not known_map, trajectory_dir
    )
    lms = est.landmarks()
    if alignment is not None:
        R, tvec = alignment
        lms = {k: (R @ m + tvec, R @ c @ R.T) for k, (m, c) in lms.items()}
    lm_rmse, n_lm = landmark_rmse(lms, landmarks_truth)
    span = (events[-1].t - t_start) if events else 0.0
    joins = _joins_json(est, t_start)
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
        "unknown_start": unknown_start,
        "surveyed_map": bool(known_map),
        "scored_after_s": max(0.0, settle - t_start),
        "aligned": alignment is not None,
        **_alignment_json(alignment),
        "joins": joins,
        "never_joined": sorted(r for r in robots if str(r) not in joins and not tracks[r].t),
        "counters": {k: v for k, v in vars(est.counters).items()},
        "_estimator": est,
        "_tracks": tracks,
        "_truth": truths,
        "_landmarks_truth": landmarks_truth,
    }


def _play(
    est: StreamingEstimator,
    events: Sequence[Odometry | Observations | Ranges],
    robots: list[int],
    landmark_min: int,
    tracks: dict[int, Track],
    t_start: float,
    silences: Sequence[Silence],
    on_sample: Callable[[StreamingEstimator], None] | None,
) -> None:
    """Push ``events`` (sightings of unknown subjects left out; a silenced robot's events
    dropped, its first one after marked as after a loss, a reboot re-adding it), sampling
    every robot's estimate every :data:`SAMPLE_PERIOD_S` of data time."""
    next_sample = t_start
    quiet = {s.robot: (t_start + s.start_s, t_start + s.start_s + s.seconds, s) for s in silences}
    resumed: set[int] = set()
    for e in events:
        if e.t >= next_sample:
            _sample(est, tracks)
            next_sample += SAMPLE_PERIOD_S
            if on_sample:
                on_sample(est)
        q = quiet.get(e.robot)
        after_loss = False
        if q is not None and e.t >= q[0]:
            if e.t < q[1]:
                continue  # silent: nothing of this robot reaches the gateway
            if e.robot not in resumed:
                resumed.add(e.robot)
                after_loss = True
                if q[2].reboot:
                    est.add_robot(e.robot, e.t, None)
        match e:
            case Odometry():
                est.push(replace(e, after_loss=True) if after_loss else e)
            case Observations():
                items = tuple(known_subjects(e.items, robots, landmark_min))
                est.push(replace(e, items=items, after_loss=after_loss))
            case Ranges():
                items = known_ranges(e.items, robots, landmark_min)
                est.push(replace(e, items=items, after_loss=after_loss))
    est.flush()
    _sample(est, tracks)


def _score(
    tracks: dict[int, Track],
    truth_at: Callable[[int, np.ndarray], np.ndarray],
    settle: float,
    align: bool,
    trajectory_dir: str | Path | None,
) -> tuple[dict[int, dict[str, Any]], dict[int, np.ndarray], tuple[np.ndarray, np.ndarray] | None]:
    """Each robot's metrics on its samples after ``settle`` (s), the truth at every sample,
    and (``align``) the rigid transform that put the estimates onto the truth first."""
    per_robot: dict[int, dict[str, Any]] = {}
    truths = {}
    scored = {rid: tr.after(settle) for rid, tr in tracks.items()}
    scored_truth = {}
    for rid, tr in tracks.items():
        truths[rid] = truth_at(rid, np.asarray(tr.t))
        scored_truth[rid] = truths[rid][np.asarray(tr.t) > settle]  # Track.after's samples
    alignment = None
    if align:
        pairs = [(np.asarray(tr.mean)[:, :2], scored_truth[rid][:, :2])
                 for rid, tr in scored.items() if tr.t]  # fmt: skip
        if pairs:
            alignment = rigid_fit(
                np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
            )
            scored = {rid: aligned(tr, *alignment) for rid, tr in scored.items()}
    for rid, tr in scored.items():
        if not tr.t:
            per_robot[rid] = {"rmse_position_m": float("nan"), "samples": 0}
            continue
        per_robot[rid] = track_metrics(tr, scored_truth[rid])
        if trajectory_dir is not None:
            write_tum(Path(trajectory_dir) / f"robot{rid}.tum", tr)
    return per_robot, truths, alignment


def _joins_json(est: StreamingEstimator, t_start: float) -> dict[str, list[dict[str, Any]]]:
    """Each robot's joins (and relocalizations), data times from ``t_start``."""
    joins: dict[str, list[dict[str, Any]]] = {}
    for j in est.joins:
        joins.setdefault(str(j.robot), []).append(
            {
                "how": j.how,
                "first_observation_s": round(j.first_observation - t_start, 2),
                "joined_s": round(j.joined - t_start, 2),
                "time_to_join_s": round(j.joined - j.first_observation, 2),
                "sigma_m": round(j.sigma_m, 3),
            }
        )
    return joins


def _alignment_json(alignment: tuple[np.ndarray, np.ndarray] | None) -> dict[str, Any]:
    if alignment is None:
        return {}
    R, t = alignment
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return {"alignment": {"yaw_rad": yaw, "x_m": float(t[0]), "y_m": float(t[1])}}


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
    unknown_start: bool = False,
    silences: Sequence[Silence] = (),
    range_only: bool = False,
) -> dict[str, Any]:
    """Replay MRCLAM; ``known_map`` starts every landmark at its surveyed position (the data
    set's Vicon sigma, floored at 1 mm) instead of mapping it (SLAM, the default);
    ``unknown_start``: no robot gets its Vicon start pose (see :func:`run_events`);
    ``range_only``: the bearings are dropped (range-only readings)."""
    data = mrclam.load(directory, robots, duration)
    initial = {rid: data.initial_pose(rid) for rid in data.robots}
    surveyed = None
    if known_map:
        surveyed = {
            lid: (xy, np.diag(np.maximum(data.landmark_sigma[lid], KNOWN_MAP_SIGMA_FLOOR_M) ** 2))
            for lid, xy in data.landmarks.items()
        }
    return run_events(
        mrclam.events(data, range_only=range_only),
        initial,
        lambda rid, t: mrclam.interp_pose(data.robots[rid].groundtruth, t),
        data.landmarks,
        estimator,
        config or mrclam_config(),
        min(data.landmarks, default=max(data.robot_subjects) + 1),
        trajectory_dir,
        known_map=surveyed,
        unknown_start=unknown_start,
        silences=silences,
    )


def run_librsf(
    input_file: str | Path,
    ground_truth: str | Path,
    estimator: str = "pso-fastslam",
    config: FilterConfig | None = None,
    duration: float | None = None,
    trajectory_dir: str | Path | None = None,
    known_map: bool = False,
    unknown_start: bool = False,
    anchor_sigma_m: float = KNOWN_MAP_SIGMA_FLOOR_M,
) -> dict[str, Any]:
    """Replay a libRSF data set (``gateway.datasets.librsf``) and score it against its ground
    truth; ``known_map``: the anchors' positions from the file are the surveyed map (sigma
    ``anchor_sigma_m``), else they are mapped."""
    data = librsf.load(input_file, ground_truth)
    assert data.groundtruth is not None
    gt = data.groundtruth
    surveyed = None
    if known_map:
        cov = np.eye(2) * anchor_sigma_m**2
        surveyed = {aid: (xy, cov) for aid, xy in data.anchors.items()}
    return run_events(
        librsf.events(data, duration),
        {librsf.ROBOT: data.initial_pose()},
        lambda rid, t: librsf.interp_truth(gt, t),
        data.anchors,
        estimator,
        config or FilterConfig(),
        min(data.anchors) if data.anchors else librsf.ROBOT + 1,
        trajectory_dir,
        known_map=surveyed,
        unknown_start=unknown_start,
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
    from gateway.worlds.sim import LANDMARK_SUBJECT_BASE, simulate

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
        out[:, 2] = wrap(out[:, 2])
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
