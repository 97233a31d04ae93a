"""Finding held robots: their anchors, the search, and their release onto a track.

The stream (``gateway.estimator.stream``) hands a :class:`Finder` every event of a held robot
(``hold``), every sighting or range of one by a tracked robot (``sighted``), and every tracked
robot that must be re-found (``relocalize``). The finder turns them into search anchors
(``gateway.estimator.joining``), runs the search when the held robot is due
(``gateway.estimator.held``), and when the search finds it (or confirms its track) starts its
track in the back end and gives its held events back to the stream to replay (``replay``).
Counting happens in the stream's counters, once per event.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

from gateway.estimator.base import (
    LOG_RANGE,
    Backend,
    Obs,
    RangeObs,
    RobotEstimate,
    obs_arrays,
    range_arrays,
    range_bearing_scale,
)
from gateway.estimator.config import FilterConfig, RangeSensor, SensorNoise
from gateway.estimator.events import Observations, Odometry, Ranges
from gateway.estimator.held import HeldRobot
from gateway.estimator.joining import Anchor, Found, Kept, SeenAt, SeesLandmark, SeesPoint
from gateway.estimator.tracks import Track, advance

if TYPE_CHECKING:
    from gateway.estimator.stream import StreamCounters

JOIN_FLOOR_SIGMA_M = 0.05  # added to a found start pose's position sigma
JOIN_FLOOR_SIGMA_RAD = 0.03  # and to its heading sigma
BEARINGLESS = 1e6  # rad^2: the bearing variance of a range-only anchor (no bearing at all)
JOIN_SEED_SALT = 7919  # the search's random stream: [config.seed, this]

Target = int | tuple[np.ndarray, np.ndarray]  # a landmark id, or a point's (mean, covariance)


def _sees(
    t: float,
    target: Target,
    z: tuple[float, float],
    r11: float,
    r22: float,
    kb: float = 0.0,
    cmax: float = math.pi,
    fov: float = math.pi,
) -> Anchor:
    if isinstance(target, tuple):
        return SeesPoint(t, target[0], target[1], z, r11, r22, kb, cmax, fov)
    return SeesLandmark(t, target, z, r11, r22, kb, cmax, fov)


def _sighting_anchor(t: float, o: Obs, sensor: SensorNoise, target: Target) -> Anchor:
    """A held robot's range/bearing sighting as a search anchor (calibrated, with its noise)."""
    z, r11, r22 = obs_arrays([o], sensor)
    return _sees(t, target, (float(z[0, 0]), float(z[0, 1])), float(r11[0]), float(r22[0]))


def _range_anchor(t: float, o: RangeObs, sensor: RangeSensor, target: Target) -> Anchor:
    """A range-only reading as a search anchor: a sighting whose bearing says nothing
    (variance :data:`BEARINGLESS`), so each is a ring and the search needs three known
    points, or one seen from several places of the path, to pin the pose down. A sensor
    whose scale depends on the target's bearing keeps that term (``kb``) for the search to
    take at each candidate's predicted bearing, and its field of view."""
    z, var, space = range_arrays([o], sensor)
    r, v = float(z[0]), float(var[0])
    if int(space[0]) == LOG_RANGE:
        r = math.exp(r)
        v *= r * r
    kb = float(range_bearing_scale([o], sensor)[0])
    cmax, fov = sensor.range_scale_max_bearing_rad, sensor.field_of_view_rad
    return _sees(t, target, (r, 0.0), v, BEARINGLESS, kb, cmax, fov)


def _fix_anchor(t: float, observer: RobotEstimate, o: Obs, sensor: SensorNoise) -> SeenAt:
    """A tracked robot (``observer``'s estimate at ``t``) saw the held robot: where that puts
    it (world m) and the covariance from the observer's pose and the sighting's noise."""
    z, r11, r22 = obs_arrays([o], sensor)
    r, b = float(z[0, 0]), float(z[0, 1])
    phi = float(observer.mean[2]) + b
    c, s = math.cos(phi), math.sin(phi)
    fix = observer.mean[:2] + r * np.array([c, s])
    Jx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    Jz = np.array([[c, -r * s], [s, r * c]])
    cov = Jx @ observer.cov @ Jx.T + Jz @ np.diag([r11[0], r22[0]]) @ Jz.T
    return SeenAt(t, fix, cov)


@dataclass(frozen=True, slots=True)
class JoinRecord:
    """When a robot joined (or was relocalized): data times (s) of its first held observation
    and of the join, the search's position sigma (m), and how: ``frame`` / ``joined`` /
    ``kept`` / ``relocalized``."""

    robot: int
    first_observation: float
    joined: float
    sigma_m: float
    how: str


class Finder:
    """The held robots (``held``: robot -> :class:`HeldRobot`) and the joins so far
    (``joins``); ``tracks`` and ``counters`` are the stream's, ``replay(robot, event)`` applies
    a released robot's held event to its new track."""

    def __init__(
        self,
        config: FilterConfig,
        backend: Backend,
        tracks: dict[int, Track],
        counters: StreamCounters,
        replay: Callable[[int, Odometry | Observations | Ranges], None],
    ) -> None:
        self.config, self.backend, self.tracks, self.counters = config, backend, tracks, counters
        self.replay = replay
        self.held: dict[int, HeldRobot] = {}
        self.joins: list[JoinRecord] = []
        self._rng = np.random.default_rng([config.seed, JOIN_SEED_SALT])

    def status(self) -> dict[int, dict[str, object]]:
        """Robots without a pose yet: data time, held anchors, why they are not joined, and
        whether they are relocalizing (else joining)."""
        return {
            r: {
                "t": h.t,
                "since": h.t0,
                "anchors": len(h.anchors),
                "reason": h.reason,
                "rejoin": h.relocalizing,
            }
            for r, h in self.held.items()
        }

    def relocalize(self, robot: int, track: Track, v: float, w: float) -> None:
        """Hold ``robot`` from its clock time and search it; its prediction (mean and
        covariance, gap spread included) is the search's prior and the kept-track test."""
        e = self.backend.robot_estimate(robot, track.t)
        self.held[robot] = HeldRobot(
            t0=track.t,
            v0=v,
            w0=w,
            t=track.t,
            prior=(e.mean.copy(), e.cov.copy()),
            relocalizing=True,
        )

    def hold(self, robot: int, event: Odometry | Observations | Ranges) -> None:
        h = self.held[robot]
        h.hold(event)
        if isinstance(event, Odometry):
            self.counters.held_dropped += h.prune(self.config.join.max_hold_s)
            return
        h.anchors.extend(self._anchors_seen_by(robot, event))
        self._try_join(robot, h)

    def _anchors_seen_by(self, robot: int, event: Observations | Ranges) -> list[Anchor]:
        """The held robot's sightings (or ranges) of landmarks and of tracked robots (their
        pose at this instant is the target)."""
        out = []
        for o in event.items:
            target: Target = o.subject  # a landmark: looked up in the map when searched
            if o.is_robot:
                if o.subject == robot or o.subject not in self.tracks:
                    continue
                if o.subject in self.held or not self.config.cooperative:
                    continue
                target = self._pose_of(o.subject, event.t)
            if isinstance(o, RangeObs):
                out.append(_range_anchor(event.t, o, self._range_sensor(o), target))
            else:
                sensor = self.backend.robot_sensor if o.is_robot else self.config.sensor
                out.append(_sighting_anchor(event.t, cast(Obs, o), sensor, target))
        return out

    def _pose_of(self, robot: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Tracked ``robot``'s position at ``t`` (predicted there): mean (2,) m, cov (2,2)."""
        advance(self.backend, robot, self.tracks[robot], t)
        e = self.backend.robot_estimate(robot, t)
        return e.mean[:2].copy(), e.cov[:2, :2].copy()

    def sighted(self, observer: int, t: float, o: Obs | RangeObs) -> None:
        """``observer`` (tracked, at ``t``) saw (or ranged) held robot ``o.subject``: a fix on
        its position (a ring about the observer)."""
        if not self.config.cooperative:
            return
        h = self.held[o.subject]
        if isinstance(o, RangeObs):
            if t < h.t0:
                return
            e = self.backend.robot_estimate(observer, t)
            target = (e.mean[:2].copy(), e.cov[:2, :2].copy())
            h.anchors.append(_range_anchor(t, o, self._range_sensor(o), target))
        else:
            e = self.backend.robot_estimate(observer, t)
            if t < h.t0:
                return
            h.anchors.append(_fix_anchor(t, e, o, self.backend.robot_sensor))
        self._try_join(o.subject, h)

    def _try_join(self, robot: int, h: HeldRobot) -> None:
        # Pruned first, so the search is due only on anchors it keeps (a late frame's anchors
        # older than the hold window would otherwise leave it none).
        self.counters.held_dropped += h.prune(self.config.join.max_hold_s)
        if not h.due(self.config, len(self.held)):
            return
        self.counters.join_searches += 1
        found = h.locate(self.backend.landmarks(), self.config, self._rng)
        if isinstance(found, Found | Kept):
            self._release(robot, h, found)

    def _release(self, robot: int, h: HeldRobot, found: Found | Kept) -> None:
        """Join ``robot`` where ``found`` puts it at ``h.t0`` (or keep its prediction), then
        replay its held events: commands, and observations of landmarks (its robot-robot
        sightings were used by the search with the other robot's pose at that instant)."""
        del self.held[robot]
        sigma, how = 0.0, "kept"
        if isinstance(found, Found):
            pose0, sigma = found.pose0, found.sigma_m
            how = "relocalized" if h.relocalizing else "joined"
            floor = np.diag([JOIN_FLOOR_SIGMA_M**2] * 2 + [JOIN_FLOOR_SIGMA_RAD**2])
            cov0 = self.config.join.prior_inflation * found.cov0 + floor
            if h.relocalizing:
                self.backend.reset_robot(robot, h.t0, pose0, cov0)
                self.tracks[robot].t = h.t0
                self.counters.rejoins_relocalized += 1
            else:
                self.backend.add_robot(robot, h.t0, pose0, cov0)
                self.tracks[robot] = Track(h.t0)
                self.counters.robots_added += 1
                self.counters.joined += 1
        else:
            self.counters.rejoins_kept += 1
        track = self.tracks[robot]
        track.v, track.w, track.odom_t = h.v0, h.w0, h.t0
        track.disagreeing, track.lost, track.watched_until = 0, 0, -math.inf
        first = h.first_observation if h.first_observation is not None else h.t0
        self.joins.append(JoinRecord(robot, first, h.t, sigma, how))
        for event in sorted(h.events, key=lambda e: (e.t, not isinstance(e, Odometry))):
            self.replay(robot, event)

    def _range_sensor(self, o: RangeObs) -> RangeSensor:
        return self.backend.robot_range_sensor if o.is_robot else self.config.range_sensor
