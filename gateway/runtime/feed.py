"""The estimator feed: robot messages -> estimator events, run on a worker thread.

The serial loop never waits for the estimator: events go into a bounded queue. When it is full,
the oldest *observation* event is dropped first (losing a correction only loses information,
the filter stays consistent); only when none is queued is the new event dropped. Odometry is
kept longest because a lost command becomes unmodelled motion. Drops are counted by kind.

The worker publishes poses (at most ``publish_hz`` per robot) through a callback, and measures
frame-arrival -> pose-published latency.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from gateway.estimator.base import EstimatorError, Obs, RobotEstimate
from gateway.estimator.config import FilterConfig
from gateway.estimator.stream import StreamingEstimator

log = structlog.get_logger("zigloc.estimator")

LATENCY_SAMPLES = 20000


@dataclass(frozen=True, slots=True)
class FeedEvent:
    kind: str  # "add" | "odometry" | "observe"
    robot: int
    t: float  # fleet time, s
    arrival: float  # gateway monotonic s when the frame arrived
    v: float = 0.0
    w: float = 0.0
    pose: tuple[float, float, float] | None = None
    obs: tuple[Obs, ...] = ()


@dataclass
class FeedCounters:
    queued: int = 0
    processed: int = 0
    dropped_observations: int = 0
    dropped_odometry: int = 0
    rejected: int = 0
    max_depth: int = 0
    published: int = 0
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))

    def to_json(self) -> dict[str, Any]:
        lat = np.asarray(self.latency_ms) if self.latency_ms else None
        out: dict[str, Any] = {
            "queued": self.queued,
            "processed": self.processed,
            "dropped_observations": self.dropped_observations,
            "dropped_odometry": self.dropped_odometry,
            "rejected": self.rejected,
            "max_queue_depth": self.max_depth,
            "published": self.published,
        }
        if lat is not None:
            out["latency_p50_ms"] = round(float(np.percentile(lat, 50)), 3)
            out["latency_p99_ms"] = round(float(np.percentile(lat, 99)), 3)
        return out


def pose_json(
    e: RobotEstimate, fleet_now: float, mode: int = 3, robot_time: float | None = None
) -> dict[str, Any]:
    """A POSE object: world frame, metres, radians; ``cov`` 3x3 row-major, 1-sigma^2 units.

    ``time`` is fleet time (s); ``robot_time`` the same instant on the robot's own clock.
    """
    out = {
        "class": "POSE",
        "robot": e.robot,
        "time": round(e.t, 4),
        "frame": "world",
        "mode": mode,
        "x": round(float(e.mean[0]), 4),
        "y": round(float(e.mean[1]), 4),
        "yaw": round(float(e.mean[2]), 5),
        "cov": [round(float(v), 8) for v in e.cov.reshape(-1)],
        "n_eff": round(e.n_eff, 1),
        "updates": e.updates,
        "age": round(max(0.0, fleet_now - e.t), 3),
    }
    if robot_time is not None:
        out["robot_time"] = round(robot_time, 4)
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
    ) -> None:
        self.est = StreamingEstimator(config, estimator)
        self.name = estimator
        self.queue: deque[FeedEvent] = deque()
        self.queue_size = queue_size
        self.cv = threading.Condition()
        self.publish = publish
        self.min_publish_gap = 1.0 / publish_hz
        self.last_published: dict[int, float] = {}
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
    def put(self, ev: FeedEvent) -> bool:
        with self.cv:
            if len(self.queue) >= self.queue_size:
                victim = next((i for i, q in enumerate(self.queue) if q.kind == "observe"), None)
                if victim is not None:
                    del self.queue[victim]
                    self.counters.dropped_observations += 1
                elif ev.kind == "observe":
                    self.counters.dropped_observations += 1
                    return False
                else:
                    self.counters.dropped_odometry += 1
                    return False
            self.queue.append(ev)
            self.counters.queued += 1
            self.counters.max_depth = max(self.counters.max_depth, len(self.queue))
            self.cv.notify()
        return True

    def depth(self) -> int:
        return len(self.queue)

    # --- worker --------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self.cv:
                while not self.queue and not self._stop:
                    self.cv.wait(timeout=1.0)
                    self.heartbeat = time.monotonic()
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

    def _process(self, batch: list[FeedEvent]) -> None:
        touched: dict[int, float] = {}
        with self._lock:
            for ev in batch:
                try:
                    if ev.kind == "add":
                        if not self.est.has_robot(ev.robot):
                            self.est.add_robot(ev.robot, ev.t, ev.pose or (0.0, 0.0, 0.0))
                    elif ev.kind == "odometry":
                        self.est.odometry(ev.robot, ev.t, ev.v, ev.w)
                    else:
                        self.est.observe(ev.robot, ev.t, ev.obs)
                except EstimatorError as exc:
                    self.counters.rejected += 1
                    log.warning("event_rejected", robot=ev.robot, kind=ev.kind, reason=str(exc))
                self.counters.processed += 1
                touched[ev.robot] = max(touched.get(ev.robot, 0.0), ev.arrival)
            now = self.clock()
            due = [
                rid
                for rid in touched
                if now - self.last_published.get(rid, -math.inf) >= self.min_publish_gap
                and self.est.has_robot(rid)
            ]
            out = []
            ests = self.est.estimate(robots=due)  # one pass over the particles for all of them
            fleet_now = self.fleet_now()
            for rid, e in ests.items():
                self.last_published[rid] = now
                p = pose_json(e, fleet_now, robot_time=self.robot_time(e.robot, e.t))
                self.poses[rid] = p
                out.append(p)
            done = self.clock()
            for rid in ests:
                self.counters.latency_ms.append((done - touched[rid]) * 1000.0)
        if out:
            self.counters.published += len(out)
            self.publish(out)

    # --- queries (any thread) ------------------------------------------------------------
    def current_poses(self) -> list[dict[str, Any]]:
        with self._lock:
            ests = self.est.estimate()
            return [
                pose_json(e, self.fleet_now(), robot_time=self.robot_time(e.robot, e.t))
                for e in ests.values()
            ]

    def landmark_map(self) -> list[dict[str, Any]]:
        with self._lock:
            lms = self.est.landmarks()
        return [
            {
                "id": k,
                "x": round(float(m[0]), 4),
                "y": round(float(m[1]), 4),
                "cov": [round(float(v), 8) for v in c.reshape(-1)],
            }
            for k, (m, c) in sorted(lms.items())
        ]

    def flush(self) -> None:
        with self._lock:
            self.est.flush()

    # --- persistence ---------------------------------------------------------------------
    def snapshot(self, path: Path) -> None:
        """Write poses and map atomically (tmp file + rename)."""
        data = {
            "estimator": self.name,
            "time": time.time(),
            "poses": self.current_poses(),
            "landmarks": self.landmark_map(),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, path)

    def restore(self, path: Path, fleet_t: float) -> int:
        """Start robots at their snapshotted poses (covariance kept) and seed the map."""
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            log.warning("snapshot_unreadable", path=str(path), error=str(exc))
            return 0
        n = 0
        with self._lock:
            for p in data.get("poses", []):
                rid = int(p["robot"])
                if self.est.has_robot(rid):
                    continue
                cov = np.asarray(p["cov"], float).reshape(3, 3) + np.diag([0.01, 0.01, 0.005])
                self.est.add_robot(rid, fleet_t, (p["x"], p["y"], p["yaw"]), cov)
                n += 1
            lms = {
                int(lm["id"]): (
                    np.array([lm["x"], lm["y"]]),
                    np.asarray(lm["cov"], float).reshape(2, 2),
                )
                for lm in data.get("landmarks", [])
            }
            seed = getattr(self.est.backend, "seed_landmarks", None)
            if seed and lms:
                seed(lms)
        return n
