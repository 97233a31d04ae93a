"""The estimator feed: robot messages -> estimator events, run on a worker thread.

The serial loop never waits for the estimator: events go into a bounded queue. When it is full,
the oldest *observation* event is dropped first (losing a correction only loses information,
the filter stays consistent); only when none is queued is the new event dropped. Odometry is
kept longest because a lost command becomes unmodelled motion. Drops are counted by kind.

The worker publishes poses (at most ``publish_hz`` per robot) through a callback, and measures
frame-arrival -> pose-published latency.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import structlog
from pydantic import BaseModel, Field

from gateway.api.schema import landmark_object, no_fix_pose_object, pose_object
from gateway.core.counters import Counters, Histogram
from gateway.estimator.base import EstimatorError
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import EstimatorEvent, Observations, Ranges
from gateway.estimator.stream import StreamingEstimator

log = structlog.get_logger("zigloc.estimator")

LATENCY_SAMPLES = 20000


FEED_COUNTERS = (
    "snapshot_rejected",
    "queued",
    "processed",
    "dropped_observations",
    "dropped_odometry",
    "rejected",
    "max_queue_depth",
    "published",
)


class FeedCounters(Counters):
    """The feed's counters, and the last ``LATENCY_SAMPLES`` frame->pose latencies (ms)."""

    def __init__(self) -> None:
        super().__init__(FEED_COUNTERS)
        self.latency_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.latency_hist = Histogram()  # seconds, for the metrics endpoint

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self)
        if self.latency_ms:
            lat = np.asarray(self.latency_ms)
            out["latency_p50_ms"] = round(float(np.percentile(lat, 50)), 3)
            out["latency_p99_ms"] = round(float(np.percentile(lat, 99)), 3)
        return out


class EstimatorFeed:
    def __init__(
        self,
        config: FilterConfig,
        estimator: str,
        queue_size: int,
        publish: Callable[[list[dict[str, Any]]], None],
        publish_hz: float = 20.0,
        clock: Callable[[], float] = time.monotonic,
        surveyed: dict[int, Any] | None = None,
    ) -> None:
        self.est = StreamingEstimator(config, estimator)
        if surveyed:  # every pose in the surveyed map's frame
            self.est.set_surveyed_map(surveyed)
        self.name = estimator
        self.queue: deque[tuple[EstimatorEvent, float]] = deque()  # (event, arrival s)
        self.queue_size = queue_size
        self.cv = threading.Condition()
        self.publish = publish
        self.min_publish_gap = 1.0 / publish_hz
        self.last_published: dict[int, float] = {}
        self._held: dict[int, float] = {}  # robot -> arrival of its newest unpublished event
        self.counters = FeedCounters()
        self.heartbeat = time.monotonic()
        self.clock = clock
        self.poses: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="zigloc-estimator", daemon=True)
        self.fleet_now: Callable[[], float] = lambda: 0.0
        self.robot_time: Callable[[int, float], float | None] = lambda rid, t: None

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        with self.cv:
            self._stop = True
            self.cv.notify()
        self._thread.join(timeout=5)

    # --- producer side (event loop) ------------------------------------------------------
    def put(self, event: EstimatorEvent, arrival: float) -> bool:
        """Queue ``event`` that arrived at ``arrival`` (gateway monotonic s); False: dropped."""
        with self.cv:
            if len(self.queue) >= self.queue_size:
                victim = next((i for i, q in enumerate(self.queue) if _correction(q[0])), None)
                if victim is not None:
                    del self.queue[victim]
                    self.counters["dropped_observations"] += 1
                elif _correction(event):
                    self.counters["dropped_observations"] += 1
                    return False
                else:
                    self.counters["dropped_odometry"] += 1
                    return False
            self.queue.append((event, arrival))
            self.counters["queued"] += 1
            c = self.counters
            c["max_queue_depth"] = max(c["max_queue_depth"], len(self.queue))
            self.cv.notify()
        return True

    def depth(self) -> int:
        return len(self.queue)

    # --- worker --------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self.cv:
                while not self.queue and not self._stop:
                    # Held poses (rate-limited) go out when their gap has passed, even if no
                    # further event arrives: the last estimate of a robot is always published.
                    self.cv.wait(timeout=self.min_publish_gap if self._held else 1.0)
                    self.heartbeat = time.monotonic()
                    if self._held and not self.queue:
                        break
                if self._stop:
                    return
                batch = list(self.queue)
                self.queue.clear()
                self._busy = True
            try:
                self._process(batch)
            except Exception:  # the worker must survive any single bad batch
                log.exception("estimator_batch_failed", events=len(batch))
            finally:
                self._busy = False
                self.heartbeat = time.monotonic()

    def _process(self, batch: list[tuple[EstimatorEvent, float]]) -> None:
        touched: dict[int, float] = {}
        with self._lock:
            for ev, arrival in batch:
                try:
                    self.est.push(ev)
                except EstimatorError as exc:
                    self.counters["rejected"] += 1
                    log.warning(
                        "event_rejected", robot=ev.robot, kind=type(ev).__name__, reason=str(exc)
                    )
                self.counters["processed"] += 1
                touched[ev.robot] = max(touched.get(ev.robot, 0.0), arrival)
            for rid, arrival in touched.items():  # the newest unpublished arrival per robot
                if self.est.has_robot(rid):
                    self._held[rid] = max(self._held.get(rid, arrival), arrival)
            now = self.clock()
            due = [
                rid
                for rid in self._held
                if now - self.last_published.get(rid, -math.inf) >= self.min_publish_gap
            ]
            out = []
            ests = self.est.estimate(robots=due)  # one pass over the particles for all of them
            fleet_now = self.fleet_now()
            for rid, e in ests.items():
                self.last_published[rid] = now
                p = pose_object(e, fleet_now, robot_time=self.robot_time(e.robot, e.t))
                self.poses[rid] = p
                out.append(p)
            held = self.est.joining_status()
            for rid in due:
                if rid in held:
                    self.last_published[rid] = now
                    p = _no_fix(rid, held[rid], fleet_now)
                    self.poses[rid] = p
                    out.append(p)
            done = self.clock()
            for rid in [*ests, *(r for r in due if r in held)]:
                lat_s = done - self._held.pop(rid)
                self.counters.latency_ms.append(lat_s * 1000.0)
                self.counters.latency_hist.observe(lat_s)
        if out:
            self.counters["published"] += len(out)
            self.publish(out)

    # --- queries (any thread) ------------------------------------------------------------
    def current_poses(self) -> list[dict[str, Any]]:
        """Every robot's pose: mode 3 with the estimate, mode 1 while it is being searched."""
        with self._lock:
            ests = self.est.estimate()
            now = self.fleet_now()
            out = [
                pose_object(e, now, robot_time=self.robot_time(e.robot, e.t)) for e in ests.values()
            ]
            out += [_no_fix(r, s, now) for r, s in self.est.joining_status().items()]
        return sorted(out, key=lambda p: p["robot"])

    def landmark_map(self) -> list[dict[str, Any]]:
        with self._lock:
            lms = self.est.landmarks()
            surveyed = self.est.surveyed
        return [landmark_object(k, m, c, k in surveyed) for k, (m, c) in sorted(lms.items())]

    def process_pending(self) -> None:
        """Process what is queued on the caller's thread (offline replays; no worker)."""
        with self.cv:
            batch = list(self.queue)
            self.queue.clear()
        if batch:
            self._process(batch)

    def flush(self) -> None:
        with self._lock:
            self.est.flush()

    # --- persistence ---------------------------------------------------------------------
    def snapshot(self, path: Path) -> None:
        """Write poses and map atomically (tmp file + rename)."""
        data = {
            "estimator": self.name,
            "time": time.time(),
            "poses": [p for p in self.current_poses() if p["mode"] == 3],
            "landmarks": self.landmark_map(),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, path)

    def restore(self, path: Path, fleet_t: float) -> int:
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
            self.counters["snapshot_rejected"] += 1
            return 0
        n = 0
        with self._lock:
            for p in snap.poses:
                if self.est.has_robot(p.robot):
                    continue
                cov = np.asarray(p.cov).reshape(3, 3) + np.diag([0.01, 0.01, 0.005])
                try:
                    self.est.add_robot(p.robot, fleet_t, (p.x, p.y, p.yaw), cov)
                except EstimatorError as exc:
                    log.warning("snapshot_pose_rejected", robot=p.robot, error=str(exc))
                    continue
                n += 1
            lms = {
                lm.id: (np.array([lm.x, lm.y]), np.asarray(lm.cov).reshape(2, 2))
                for lm in snap.landmarks
            }
            seed = getattr(self.est.backend, "seed_landmarks", None)
            if seed and lms:
                seed(lms)
        return n


def _correction(event: EstimatorEvent) -> bool:
    """Observations lose only information when dropped; commands and hellos are kept longer."""
    return isinstance(event, Observations | Ranges)


def _no_fix(robot: int, status: dict[str, Any], fleet_now: float) -> dict[str, Any]:
    return no_fix_pose_object(
        robot, status["t"], fleet_now, status["reason"], status["anchors"], status["rejoin"]
    )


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
