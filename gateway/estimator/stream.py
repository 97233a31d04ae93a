"""Streaming event API over any back end: ``odometry``, ``observe``, ``estimate``.

Events carry gateway time (seconds, any epoch). Robots may appear at any time; odometry is a
zero-order hold (a command applies until the next one, across gaps). Events are held for
``reorder_window_s`` and released in time order (ties: odometry before observations, then
arrival order), so moderately out-of-order input is sorted; an event older than what was already
released for its robot is *late*: a late observation within ``late_tolerance_s`` (SPEC.md 7:
5 s) is applied at the robot's current time with the motion since as extra variance
(``late_applied``); a late command, or an older observation, is counted and dropped. An exact
duplicate (same robot, kind, time) is counted and dropped. Bad values raise
:class:`EstimatorError` before anything changes.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from gateway.estimator.base import Backend, EstimatorError, Obs, RobotEstimate
from gateway.estimator.config import ESTIMATORS, FilterConfig
from gateway.estimator.ekfslam import DeadReckoningBackend, EkfSlamBackend
from gateway.estimator.fastslam import ParticleBackend

DUPLICATE_MEMORY = 4096  # recent event keys remembered for duplicate detection


def make_backend(name: str, config: FilterConfig) -> Backend:
    if name == "pso-fastslam":
        return ParticleBackend(
            config.model_copy(update={"pso": config.pso.model_copy(update={"enabled": True})})
        )
    if name == "fastslam":
        return ParticleBackend(
            config.model_copy(update={"pso": config.pso.model_copy(update={"enabled": False})})
        )
    if name == "ekf-slam":
        return EkfSlamBackend(config)
    if name == "dead-reckoning":
        return DeadReckoningBackend(config)
    raise EstimatorError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")


@dataclass(slots=True)
class _RobotClock:
    t: float
    v: float = 0.0
    w: float = 0.0
    odom_t: float | None = None  # time of the newest command applied
    disagreeing: int = 0  # observation frames in a row that disagree with the prediction
    suspect_until: float = -math.inf  # watched for a kidnapping until then (after a gap)


def _aged(o: Obs, lag: float, v: float, w: float) -> Obs:
    """``o`` taken ``lag`` s ago, applied now: the observer moved up to ``|v| lag`` and turned
    up to ``|w| lag`` since (the command holding), added to its range and bearing variance."""
    moved, turned = abs(v) * lag, abs(w) * lag
    return replace(
        o,
        extra_range_var=o.extra_range_var + moved**2,
        extra_bearing_var=o.extra_bearing_var + turned**2 + (moved / max(o.range, 0.3)) ** 2,
    )


@dataclass
class StreamCounters:
    odometry: int = 0
    observations: int = 0
    late: int = 0
    late_applied: int = 0
    gaps: int = 0
    relocalizations: int = 0
    duplicates: int = 0
    invalid: int = 0
    robots_added: int = 0


class StreamingEstimator:
    """Time-ordered event front end. All times in seconds; ranges m; angles rad."""

    def __init__(self, config: FilterConfig | None = None, estimator: str = "pso-fastslam"):
        self.config = config or FilterConfig()
        self.backend = make_backend(estimator, self.config)
        self.estimator = estimator
        self.clocks: dict[int, _RobotClock] = {}
        self.counters = StreamCounters()
        self._heap: list[tuple[float, int, int, str, int, object]] = []
        self._seq = 0
        self._newest = -math.inf
        self._recent: deque[tuple[str, int, float]] = deque(maxlen=DUPLICATE_MEMORY)
        self._recent_set: set[tuple[str, int, float]] = set()
        self.last_update_stats: dict[int, object] = {}
        # Delayed commands land in the future: hold events at least that long to keep order.
        self.window = max(self.config.reorder_window_s, self.config.motion.command_delay_s)

    # --- robots ------------------------------------------------------------------------
    def add_robot(
        self, robot: int, t: float, pose: Iterable[float], cov: np.ndarray | None = None
    ) -> None:
        """Start tracking ``robot`` at ``pose`` (x m, y m, yaw rad) at time ``t``."""
        p = np.asarray(list(pose), float)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(t):
            raise EstimatorError(f"bad initial pose {p!r} at t={t}")
        if robot in self.clocks:
            raise EstimatorError(f"robot {robot} already tracked")
        if cov is None:
            sxy, sth = self.config.initial_sigma_xy, self.config.initial_sigma_theta
            cov = np.diag([sxy**2, sxy**2, sth**2])
        self.backend.add_robot(robot, t, p, np.asarray(cov, float))
        self.clocks[robot] = _RobotClock(t)
        self.counters.robots_added += 1

    def has_robot(self, robot: int) -> bool:
        return robot in self.clocks

    # --- events ------------------------------------------------------------------------
    def odometry(
        self, robot: int, t: float, v: float, w: float, after_loss: bool = False
    ) -> None:
        """Command (v m/s, w rad/s) holding from ``t`` (gateway s) until the next one.

        ``after_loss``: the radio lost this robot's messages just before this one. If the
        odometry also went silent for more than ``motion.gap_s``, what the robot did meanwhile
        is unknown, and its pose uncertainty grows accordingly (``_gap``). A quiet log with no
        loss (MRCLAM's own gaps) is a held command, not a gap."""
        if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(w)):
            self.counters.invalid += 1
            raise EstimatorError(
                f"odometry for robot {robot}: non-finite value (t={t}, v={v}, w={w})"
            )
        self._push(
            t + self.config.motion.command_delay_s, 0, "odometry", robot, (v, w, after_loss)
        )

    def observe(self, robot: int, t: float, observations: Iterable[Obs]) -> None:
        """One batch of range/bearing observations taken by ``robot`` at ``t``."""
        obs = list(observations)
        for o in obs:
            if not (math.isfinite(o.range) and math.isfinite(o.bearing)) or o.range < 0:
                self.counters.invalid += 1
                raise EstimatorError(
                    f"observation by robot {robot} of {o.subject}: range must be finite and "
                    f">= 0, bearing finite (got {o.range}, {o.bearing})"
                )
        if not math.isfinite(t):
            self.counters.invalid += 1
            raise EstimatorError(f"observation time {t} is not finite")
        if obs:
            self._push(t, 1, "observe", robot, obs)

    def _push(self, t: float, prio: int, kind: str, robot: int, payload: object) -> None:
        # A duplicate is a repeated frame: the same robot, kind and (bit-identical) time.
        key = (kind, robot, t)
        recent = self._recent_set
        if key in recent:
            self.counters.duplicates += 1
            return
        if len(self._recent) == DUPLICATE_MEMORY:
            recent.discard(self._recent[0])
        self._recent.append(key)
        recent.add(key)
        heap = self._heap
        if not heap and self.window == 0 and t >= self._newest:
            self._newest = t  # in order and nothing held: no need to queue
            self._apply(t, kind, robot, payload)
            return
        self._seq += 1
        heapq.heappush(heap, (t, prio, self._seq, kind, robot, payload))
        if t > self._newest:
            self._newest = t
        if heap[0][0] <= self._newest - self.window:
            self._release(self._newest - self.window)

    def flush(self) -> None:
        """Release every held event (end of a replay, or before a final estimate)."""
        self._release(math.inf)

    def _release(self, until: float) -> None:
        heap = self._heap
        while heap and heap[0][0] <= until:
            t, _, _, kind, robot, payload = heapq.heappop(heap)
            self._apply(t, kind, robot, payload)

    def _apply(self, t: float, kind: str, robot: int, payload: object) -> None:
        clock = self.clocks.get(robot)
        if clock is None:
            self.add_robot(robot, t, (0.0, 0.0, 0.0), np.diag([1.0, 1.0, 0.5]))
            clock = self.clocks[robot]
        if t < clock.t - 1e-9:
            lag = clock.t - t
            if kind == "odometry" or lag > self.config.late_tolerance_s:
                # A late command is superseded by the newer one already holding; an observation
                # past the tolerance would say more about the delay than about the world.
                self.counters.late += 1
                return
            payload = [_aged(o, lag, clock.v, clock.w) for o in payload]  # type: ignore[attr-defined]
            t = clock.t
            self.counters.late_applied += 1
        if t - clock.t > 0:
            self.backend.predict(robot, t - clock.t, clock.v, clock.w)
            clock.t = t
        if kind == "odometry":
            v, w, after_loss = payload  # type: ignore[misc]
            gap = t - clock.odom_t if clock.odom_t is not None else 0.0
            if after_loss and gap > self.config.motion.gap_s:
                self._gap(robot, gap)
            clock.odom_t = t
            clock.v, clock.w = v, w
            self.counters.odometry += 1
        else:
            for o in payload:  # type: ignore[attr-defined]
                if o.is_robot and o.subject in self.clocks and o.subject != robot:
                    self._advance(o.subject, t)
            stats = self.backend.update(robot, t, payload)  # type: ignore[arg-type]
            self.last_update_stats[robot] = stats
            self.counters.observations += 1
            self._check_lost(robot, clock, stats.nis)

    def _check_lost(self, robot: int, clock: _RobotClock, nis: float) -> None:
        """After a radio gap, observations that disagree with the prediction frame after frame
        (a clear NIS test, not one outlier): the robot was moved while silent, or got lost.
        Its pose spreads by ``relocalize_sigma_*`` so the observations that follow
        re-localize it, instead of being gated away while the map is dragged along."""
        cfg = self.config
        if clock.t > clock.suspect_until:
            return  # no gap lately: disagreement is the filter's business, not a kidnapping
        clock.disagreeing = clock.disagreeing + 1 if nis > cfg.relocalize_nis else 0
        if clock.disagreeing >= cfg.relocalize_frames:
            clock.disagreeing = 0
            s_xy, s_th = cfg.relocalize_sigma_m, cfg.relocalize_sigma_rad
            self.backend.diffuse(robot, np.diag([s_xy**2, s_xy**2, s_th**2]))
            self.counters.relocalizations += 1

    def _gap(self, robot: int, gap: float) -> None:
        """Odometry resumed after ``gap`` s of silence: the robot could have been anywhere a
        robot of ``max_speed_m_s`` reaches (sigma half the distance) and turned as far as
        ``max_turn_rad_s`` allows (at most a uniform heading)."""
        mo = self.config.motion
        s_xy = 0.5 * mo.max_speed_m_s * gap
        s_th = min(0.5 * mo.max_turn_rad_s * gap, math.pi / math.sqrt(3))
        self.backend.diffuse(robot, np.diag([s_xy**2, s_xy**2, s_th**2]))
        self.counters.gaps += 1
        clock = self.clocks[robot]
        clock.suspect_until = clock.t + self.config.relocalize_window_s

    def _advance(self, robot: int, t: float) -> None:
        clock = self.clocks[robot]
        if t > clock.t:
            self.backend.predict(robot, t - clock.t, clock.v, clock.w)
            clock.t = t

    # --- outputs -----------------------------------------------------------------------
    def estimate(
        self, robot: int | None = None, robots: Iterable[int] | None = None
    ) -> dict[int, RobotEstimate]:
        """Current estimate of ``robot``, of ``robots``, or of every robot (at each robot's
        latest released time)."""
        if robot is not None:
            ids = [robot]
        else:
            ids = sorted(self.clocks) if robots is None else list(robots)
        return self.backend.robot_estimates([r for r in ids if r in self.clocks])

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self.backend.landmarks()
