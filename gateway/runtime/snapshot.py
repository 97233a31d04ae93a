"""The estimator's snapshot file: every located robot's pose and the landmark map, written
atomically, restored on start (a bad file is set aside, never fatal)."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import structlog
from pydantic import BaseModel, Field

from gateway.estimator.base import EstimatorError
from gateway.runtime.feed import EstimatorFeed

log = structlog.get_logger("zigloc.estimator")


def write_snapshot(feed: EstimatorFeed, path: Path) -> None:
    """Write poses and map atomically (tmp file + rename); nothing before the estimator is
    built (the previous snapshot is not yet restored, and must not be overwritten)."""
    if not feed.built:
        return
    data = {
        "estimator": feed.name,
        "time": time.time(),
        "poses": [p for p in feed.current_poses() if p["mode"] == 3],
        "landmarks": feed.landmark_map(),
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def restore_snapshot(feed: EstimatorFeed, path: Path, fleet_t: float) -> int:
    """Start robots at their snapshotted poses (covariance kept) and seed the map.

    A snapshot that is not valid JSON, or valid JSON with the wrong content, is logged,
    kept aside as ``<name>.bad`` for a person to look at, and the daemon starts empty: a
    bad file must not keep the service down.
    """
    try:
        snap = Snapshot.model_validate_json(path.read_bytes())
    except (OSError, ValueError) as exc:
        aside = path.with_name(path.name + ".bad")
        log.warning(
            "snapshot_invalid_starting_empty",
            path=str(path),
            kept_as=str(aside),
            error=str(exc).splitlines()[0][:300],
        )
        with contextlib.suppress(OSError):
            os.replace(path, aside)
        feed.counters["snapshot_rejected"] += 1
        return 0
    n = 0
    with feed.lock:
        for p in snap.poses:
            if feed.est.has_robot(p.robot):
                continue
            cov = np.asarray(p.cov).reshape(3, 3) + np.diag([0.01, 0.01, 0.005])
            try:
                feed.est.add_robot(p.robot, fleet_t, (p.x, p.y, p.yaw), cov)
            except EstimatorError as exc:
                log.warning("snapshot_pose_rejected", robot=p.robot, error=str(exc))
                continue
            n += 1
        lms = {
            lm.id: (np.array([lm.x, lm.y]), np.asarray(lm.cov).reshape(2, 2))
            for lm in snap.landmarks
        }
        seed = getattr(feed.est.backend, "seed_landmarks", None)
        if seed and lms:
            seed(lms)
    return n


Finite = Annotated[float, Field(allow_inf_nan=False)]


class _SnapPose(BaseModel):
    robot: int = Field(ge=1, le=254)
    x: Finite
    y: Finite
    yaw: Finite
    cov: list[Finite] = Field(min_length=9, max_length=9)


class _SnapLandmark(BaseModel):
    id: int = Field(ge=0, le=65535)
    x: Finite
    y: Finite
    cov: list[Finite] = Field(min_length=4, max_length=4)


class Snapshot(BaseModel):
    """The snapshot file: poses (world frame, m, rad, 3x3 covariance) and the landmark map."""

    poses: list[_SnapPose] = Field(default_factory=list)
    landmarks: list[_SnapLandmark] = Field(default_factory=list)
