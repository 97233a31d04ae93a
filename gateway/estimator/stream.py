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

Frames and joining (``gateway.estimator.joining``): with a surveyed map
(:meth:`StreamingEstimator.set_surveyed_map`) every pose is in the map's frame; without one, the
first robot to report defines the world frame at its start (the origin, heading +x), and the
others join it. A robot added without a start pose is not guessed: its events are held and its
start pose searched against what is known until one pose explains them unambiguously; it is
then added with the search's covariance and its held events are replayed (its robot-robot
sightings, used by the search with the other robot's pose *at that instant*, are not replayed:
the other robot has moved on since). A robot that reboots, or whose odometry resumes after a
radio loss of more than ``join.rejoin_gap_s``, is held the same way: if its prediction explains
its new observations it keeps its track (``rejoins_kept``), otherwise it is re-localized by the
search (``rejoins_relocalized``); either way it no longer drags the map with a wrong pose.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from gateway.estimator.base import Backend, EstimatorError, Obs, RobotEstimate, obs_arrays
from gateway.estimator.config import ESTIMATORS, FilterConfig
from gateway.estimator.ekfslam import DeadReckoningBackend, EkfSlamBackend
from gateway.estimator.events import AddRobot, EstimatorEvent, Observations, Odometry, Ranges
from gateway.estimator.fastslam import ParticleBackend
from gateway.estimator.groups import GroupedBackend
from gateway.estimator.joining import (
    SEEN,
    SEES,
    Anchor,
    compose,
    laplace_at,
    rebase,
    relative_path,
    search,
    start_from,
)
from gateway.estimator.models import wrap

DUPLICATE_MEMORY = 4096  # recent event keys remembered for duplicate detection


def make_backend(name: str, config: FilterConfig) -> Backend:
    """The back end ``name``; the joint filters as independent groups of robots
    (``config.independent_groups``, ``gateway.estimator.groups``)."""
    if config.independent_groups and name in ("pso-fastslam", "fastslam", "ekf-slam"):
        return GroupedBackend(config, lambda c: _single_backend(name, c))
    return _single_backend(name, config)


def _single_backend(name: str, config: FilterConfig) -> Backend:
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
    lost: int = 0  # the same, outside a gap's watch window
    suspect_until: float = -math.inf  # watched for a kidnapping until then (after a gap)


@dataclass
class _Held:
    """A robot whose pose is being searched: its events since ``t0`` (s), held in time order,
    the commands among them, and the anchors they gave."""

    t0: float
    v0: float = 0.0
    w0: float = 0.0
    t: float = -math.inf  # newest held time
    events: list[tuple[float, str, object]] = field(default_factory=list)
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    anchors: list[Anchor] = field(default_factory=list)
    first_observation: float | None = None
    last_try: float = -math.inf
    tried_with: int = 0  # anchors at the last search
    prior: tuple[np.ndarray, np.ndarray] | None = None  # re-finding: the prediction at t0
    rejoin: bool = False
    reason: str = "waiting for observations of known landmarks or robots"


@dataclass(frozen=True, slots=True)
class JoinRecord:
    """When a robot joined (or was re-found): data times (s) of its first held observation
    and of the join, the search's position sigma (m), and how: ``joined`` / ``kept`` /
    ``relocalized``."""

    robot: int
    first_observation: float
    joined: float
    sigma_m: float
    how: str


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
    joined: int = 0
    rejoins_kept: int = 0
    rejoins_relocalized: int = 0
    lost: int = 0
    join_searches: int = 0
    held_dropped: int = 0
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
        self._releasing_until = -math.inf  # the reorder buffer releases events up to this time
        self._recent: deque[tuple[str, int, float]] = deque(maxlen=DUPLICATE_MEMORY)
        self._recent_set: set[tuple[str, int, float]] = set()
        self.last_update_stats: dict[int, object] = {}
        self.joining: dict[int, _Held] = {}
        self.joins: list[JoinRecord] = []
        self.surveyed: set[int] = set()
        self._rng = np.random.default_rng([self.config.seed, 7919])
        # Delayed commands land in the future: hold events at least that long to keep order.
        self.window = max(self.config.reorder_window_s, self.config.motion.command_delay_s)

    # --- robots ------------------------------------------------------------------------
    def add_robot(
        self,
        robot: int,
        t: float,
        pose: Iterable[float] | None,
        cov: np.ndarray | None = None,
    ) -> None:
        """Start tracking ``robot`` at ``pose`` (x m, y m, yaw rad) at time ``t``.

        ``pose`` None: no start pose. The robot is held and searched (it joins when found), or
        defines the world frame if nothing else does yet. For a robot already tracked it is a
        reboot: the robot is re-found from time ``t`` (in time order with its events)."""
        if pose is None:
            if not math.isfinite(t):
                raise EstimatorError(f"bad time t={t}")
            if robot in self.clocks:
                self._push(t, 0, "reboot", robot, None)
            elif robot not in self.joining and not self._frame_defined():
                self._define_frame(robot, t)
            elif robot not in self.joining:
                self.joining[robot] = _Held(t0=t, t=t)
            return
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
        """Tracked or being searched."""
        return robot in self.clocks or robot in self.joining

    def set_surveyed_map(self, landmarks: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Landmarks surveyed in the world frame (id -> mean (2,) m, covariance (2,2) m^2):
        every pose is in their frame, robots without start poses join against them."""
        seed = getattr(self.backend, "seed_landmarks", None)
        if seed is None:
            raise EstimatorError(f"{self.estimator} cannot take a surveyed map")
        seed({k: (np.asarray(m, float), np.asarray(c, float)) for k, (m, c) in landmarks.items()})
        self.surveyed |= set(landmarks)

    def _frame_defined(self) -> bool:
        return bool(self.clocks) or bool(self.surveyed)

    def _define_frame(self, robot: int, t: float) -> None:
        s = self.config.join.frame_sigma_m
        self.add_robot(robot, t, (0.0, 0.0, 0.0), np.diag([s * s, s * s, s * s]))
        self.joins.append(JoinRecord(robot, t, t, 0.0, "frame"))

    def joining_status(self) -> dict[int, dict[str, object]]:
        """Robots without a pose yet: data time, held anchors, why they are not joined."""
        return {
            r: {
                "t": h.t,
                "since": h.t0,
                "anchors": len(h.anchors),
                "reason": h.reason,
                "rejoin": h.rejoin,
            }
            for r, h in self.joining.items()
        }

    # --- events ------------------------------------------------------------------------
    def push(self, event: EstimatorEvent) -> None:
        """Take one event. An :class:`AddRobot` with a start pose for a robot already tracked or
        searched is a repeated hello and changes nothing."""
        match event:
            case Odometry(t=t, robot=robot, v=v, w=w, after_loss=after_loss):
                self.odometry(robot, t, v, w, after_loss)
            case Observations(t=t, robot=robot, items=items):
                self.observe(robot, t, items)
            case AddRobot(t=t, robot=robot, pose=None):
                self.add_robot(robot, t, None)
            case AddRobot(t=t, robot=robot, pose=pose):
                if not self.has_robot(robot):
                    self.add_robot(robot, t, pose)
            case Ranges():
                raise EstimatorError("range-only readings are not supported by the stream yet")

    def odometry(self, robot: int, t: float, v: float, w: float, after_loss: bool = False) -> None:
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
        self._push(t + self.config.motion.command_delay_s, 0, "odometry", robot, (v, w, after_loss))

    def odometry_run(
        self, robot: int, commands: list[tuple[float, float, float]], after_loss: bool = False
    ) -> None:
        """Consecutive commands (t gateway s, v m/s, w rad/s; in time order) of one robot, as
        one event: the same motion as :meth:`odometry` of each in turn (each holds until the
        next), for the cost of one. ``after_loss`` is the first command's. Used when the
        estimator is behind (``runtime.feed``): the run is released with its first command, so
        a sighting *of* this robot by another, timed inside the run, sees it at the run's end."""
        for t, v, w in commands:
            if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(w)):
                self.counters.invalid += 1
                raise EstimatorError(
                    f"odometry for robot {robot}: non-finite value (t={t}, v={v}, w={w})"
                )
        d = self.config.motion.command_delay_s
        (t0, v0, w0), tail = commands[0], tuple((t + d, v, w) for t, v, w in commands[1:])
        self._push(t0 + d, 0, "odometry_run", robot, ((v0, w0, after_loss), tail))

    def _apply_run(self, robot: int, tail: tuple[tuple[float, float, float], ...]) -> None:
        """The rest of an odometry run, each command as :meth:`_apply` would take it (a
        tracked robot in time order: predict and hold the new command), as far as the reorder
        buffer releases events now; the commands after that go back into it as a run, so an
        event of this robot timed between them is still applied in time order."""
        for k, (t, v, w) in enumerate(tail):
            if t > self._releasing_until:
                (t0, v0, w0), rest = tail[k], tail[k + 1 :]
                self._seq += 1
                payload = ((v0, w0, False), rest)
                heapq.heappush(self._heap, (t0, 0, self._seq, "odometry_run", robot, payload))
                return
            clock = self.clocks.get(robot)
            if clock is None or robot in self.joining or t < clock.t:
                self._apply(t, "odometry", robot, (v, w, False))
                continue
            if t > clock.t:
                self.backend.predict(robot, t - clock.t, clock.v, clock.w)
                clock.t = t
            clock.odom_t, clock.v, clock.w = t, v, w
            self.counters.odometry += 1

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
            self._newest = self._releasing_until = t  # in order, nothing held: not queued
            self._apply(t, kind, robot, payload)
            return
        self._seq += 1
        heapq.heappush(heap, (t, prio, self._seq, kind, robot, payload))
        if t > self._newest:
            self._newest = t
        if heap[0][0] <= self._newest - self.window:
            self._release(self._newest - self.window)

    def oldest_held_time(self) -> float:
        """Data time (s) of the oldest event still in the reorder buffer (inf: none): every
        event pushed with an earlier time has been applied."""
        return self._heap[0][0] if self._heap else math.inf

    def flush(self) -> None:
        """Release every held event (end of a replay, or before a final estimate)."""
        self._release(math.inf)

    def _release(self, until: float) -> None:
        heap = self._heap
        self._releasing_until = until
        while heap and heap[0][0] <= until:
            t, _, _, kind, robot, payload = heapq.heappop(heap)
            self._apply(t, kind, robot, payload)

    def _apply(self, t: float, kind: str, robot: int, payload: object) -> None:
        if kind == "odometry_run":
            assert isinstance(payload, tuple)
            head, tail = payload
            self._apply(t, "odometry", robot, head)
            self._apply_run(robot, tail)
            return
        if robot in self.joining:
            self._hold(robot, t, kind, payload)
            return
        clock = self.clocks.get(robot)
        if clock is None:
            if kind == "reboot":
                return
            if self._frame_defined():
                self.joining[robot] = _Held(t0=t, t=t)
                self._hold(robot, t, kind, payload)
                return
            self._define_frame(robot, t)
            clock = self.clocks[robot]
        if kind == "reboot":
            if t > clock.t:
                self.backend.predict(robot, t - clock.t, clock.v, clock.w)
                clock.t = t
            gap = t - clock.odom_t if clock.odom_t is not None else 0.0
            self._gap(robot, max(gap, self.config.motion.gap_s))
            self._start_rejoin(robot, clock, 0.0, 0.0)
            return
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
            if after_loss and gap > self.config.join.rejoin_gap_s:
                self._start_rejoin(robot, clock, v, w)
        else:
            obs = []
            for o in payload:  # type: ignore[attr-defined]
                if o.is_robot and o.subject in self.joining:
                    continue  # an anchor of the held robot, below
                if o.is_robot and o.subject in self.clocks and o.subject != robot:
                    self._advance(o.subject, t)
                obs.append(o)
            if obs:
                stats = self.backend.update(robot, t, obs)
                self.last_update_stats[robot] = stats
                self.counters.observations += 1
                self._check_lost(robot, clock, stats.nis)
            for o in payload:  # type: ignore[attr-defined]
                if o.is_robot and o.subject in self.joining and o.subject != robot:
                    self._sighted_held(robot, t, o)

    # --- held robots (joining without a start pose, re-finding) ------------------------
    def _hold(self, robot: int, t: float, kind: str, payload: object) -> None:
        h = self.joining[robot]
        if kind == "reboot":
            return
        if not h.events and not h.rejoin and kind == "odometry":
            h.t0 = t
        h.t = max(h.t, t)
        h.events.append((t, kind, payload))
        if kind == "odometry":
            v, w, _ = payload  # type: ignore[misc]
            if t <= h.t0 and not h.commands:
                h.v0, h.w0 = v, w
            else:
                h.commands.append((t, v, w))
            self.counters.odometry += 1
            self._prune(h)
            return
        self.counters.observations += 1
        for o in payload:  # type: ignore[attr-defined]
            target = cov = lid = None
            if o.is_robot:  # a localized robot: its pose at this instant is the target
                if o.subject == robot or o.subject not in self.clocks:
                    continue
                if o.subject in self.joining or not self.config.cooperative:
                    continue
                self._advance(o.subject, t)
                e = self.backend.robot_estimate(o.subject, t)
                target, cov = e.mean[:2].copy(), e.cov[:2, :2].copy()
            else:  # a landmark: looked up in the map when searched
                lid = o.subject
            sensor = self.backend.robot_sensor if o.is_robot else self.config.sensor
            z, r11, r22 = obs_arrays([o], sensor)
            h.anchors.append(
                Anchor(t, SEES, target, cov, lid, (float(z[0, 0]), float(z[0, 1])),
                       float(r11[0]), float(r22[0]))
            )  # fmt: skip
        if h.first_observation is None:
            h.first_observation = t
        self._try_join(robot, h)

    def _sighted_held(self, observer: int, t: float, o: Obs) -> None:
        """``observer`` (tracked, at ``t``) saw held robot ``o.subject``: a fix on its position."""
        if not self.config.cooperative:
            return
        h = self.joining[o.subject]
        e = self.backend.robot_estimate(observer, t)
        z, r11, r22 = obs_arrays([o], self.backend.robot_sensor)
        r, b = float(z[0, 0]), float(z[0, 1])
        phi = float(e.mean[2]) + b
        c, s = math.cos(phi), math.sin(phi)
        fix = e.mean[:2] + r * np.array([c, s])
        Jx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
        Jz = np.array([[c, -r * s], [s, r * c]])
        cov = Jx @ e.cov @ Jx.T + Jz @ np.diag([r11[0], r22[0]]) @ Jz.T
        if t >= h.t0:
            h.anchors.append(Anchor(t, SEEN, fix, cov))
            self._try_join(o.subject, h)

    def _prune(self, h: _Held) -> None:
        """Let go of what is older than ``join.max_hold_s`` (its anchors drift too much)."""
        jc = self.config.join
        if h.t - h.t0 <= jc.max_hold_s:
            return
        cut = h.t - 0.5 * jc.max_hold_s
        for tc, v, w in h.commands:
            if tc > cut:
                break
            h.v0, h.w0 = v, w
        h.commands = [c for c in h.commands if c[0] > cut]
        kept = [e for e in h.events if e[0] >= cut]
        self.counters.held_dropped += len(h.events) - len(kept)
        h.events = kept
        h.anchors = [a for a in h.anchors if a.t >= cut]
        h.tried_with = 0
        h.t0, h.prior = cut, None

    def _try_join(self, robot: int, h: _Held) -> None:
        jc = self.config.join
        spacing = jc.retry_s * max(1.0, len(self.joining) / 4.0)
        if h.t - h.last_try < spacing or len(h.anchors) < jc.min_observations:
            return
        if len(h.anchors) - h.tried_with < 2:
            return  # nothing new to search with
        h.last_try, h.tried_with = h.t, len(h.anchors)
        self._prune(h)
        times_all = np.array([a.t for a in h.anchors])
        rel_all, pv_all, tv_all = relative_path(
            h.t0, h.v0, h.w0, sorted(h.commands), times_all, self.config.motion
        )
        # The search looks at the newest anchors (its cost grows with them); the start pose's
        # posterior below uses all of them (one Gauss-Newton solve).
        k = max(0, len(h.anchors) - jc.max_anchors)
        anchors = h.anchors[k:]
        times, rel, pos_var, th_var = times_all[k:], rel_all[k:], pv_all[k:], tv_all[k:]
        lms = self.backend.landmarks()
        self.counters.join_searches += 1
        ref = int(np.argmax(times))  # solve for the pose at the newest anchor
        rel_r, pv_r, tv_r = rebase(rel, pos_var, th_var, ref)
        prior = None
        if h.prior is not None:
            prior = (
                compose(h.prior[0], rel[ref]),
                h.prior[1] + np.diag([pos_var[ref]] * 2 + [th_var[ref]]),
            )
        res = search(anchors, lms, rel_r, pv_r, tv_r, jc, self._rng, prior)
        h.reason = res.reason
        if res.ok and res.best is not None and prior is not None:
            # Re-found: where the search puts it agrees with the track's prediction (within
            # the search's 3 sigma, at least join.kept_m / kept_rad): the track is kept and
            # the held events continue it; otherwise it is re-localized at the found pose.
            d = res.best.pose - prior[0]
            s_xy = 3.0 * float(np.sqrt(np.linalg.eigvalsh(res.best.cov[:2, :2])[-1]))
            s_th = 3.0 * float(np.sqrt(res.best.cov[2, 2]))
            if math.hypot(d[0], d[1]) <= max(s_xy, jc.kept_m) and abs(float(wrap(d[2]))) <= max(
                s_th, jc.kept_rad
            ):
                self._release_held(robot, h, None, "kept")
                return
        if res.ok and res.best is not None:
            x0, _ = start_from(res.best.pose, res.best.cov, rel[ref], pos_var[ref], th_var[ref])
            # The start's own posterior (drift counted from the start), for the replay's prior:
            # tighter than the newest pose's covariance carried back through the drift
            # (MRCLAM7, PSO-FastSLAM, 5 seeds: worst robot 0.10-0.15 m against 0.12-0.16 m).
            x0, c0 = laplace_at(h.anchors, lms, rel_all, pv_all, tv_all, x0, jc.gate_nis)
            sigma = float(np.sqrt(np.linalg.eigvalsh(res.best.cov[:2, :2])[-1]))
            self._release_held(robot, h, (x0, c0, sigma), "relocalized" if h.rejoin else "joined")

    def _release_held(
        self, robot: int, h: _Held, found: tuple[np.ndarray, np.ndarray, float] | None, how: str
    ) -> None:
        """Join ``robot`` at ``found`` = (start pose at ``h.t0``, its covariance, the search's
        position sigma at the newest anchor) or, None, keep its prediction; replay its held
        events."""
        jc = self.config.join
        del self.joining[robot]
        sigma = 0.0
        if found is not None:
            pose0, cov, sigma = found
            floor = np.diag([0.05**2, 0.05**2, 0.03**2])
            cov0 = jc.prior_inflation * cov + floor
            if h.rejoin:
                self.backend.reset_robot(robot, h.t0, pose0, cov0)
                clock = self.clocks[robot]
                clock.t = h.t0
                self.counters.rejoins_relocalized += 1
            else:
                self.backend.add_robot(robot, h.t0, pose0, cov0)
                self.clocks[robot] = _RobotClock(h.t0)
                self.counters.robots_added += 1
                self.counters.joined += 1
        else:
            self.counters.rejoins_kept += 1
        clock = self.clocks[robot]
        clock.v, clock.w, clock.odom_t = h.v0, h.w0, h.t0
        clock.disagreeing, clock.lost, clock.suspect_until = 0, 0, -math.inf
        first = h.first_observation if h.first_observation is not None else h.t0
        self.joins.append(JoinRecord(robot, first, h.t, sigma, how))
        for t, kind, payload in sorted(h.events, key=lambda e: (e[0], e[1] != "odometry")):
            if kind == "odometry":
                v, w, _ = payload  # type: ignore[misc]
                payload = (v, w, False)
                self.counters.odometry -= 1  # counted when held
            else:
                self.counters.observations -= 1
                payload = [o for o in payload if not o.is_robot]  # type: ignore[attr-defined]
                if not payload:
                    continue
            self._apply(t, kind, robot, payload)

    def _start_rejoin(self, robot: int, clock: _RobotClock, v: float, w: float) -> None:
        """Hold ``robot`` from now (its clock time) and re-find it; its prediction (mean and
        covariance, gap spread included) is the search's prior and the kept-track test."""
        e = self.backend.robot_estimate(robot, clock.t)
        self.joining[robot] = _Held(
            t0=clock.t, v0=v, w0=w, t=clock.t, prior=(e.mean.copy(), e.cov.copy()), rejoin=True
        )

    def _check_lost(self, robot: int, clock: _RobotClock, nis: float) -> None:
        """After a radio gap, observations that disagree with the prediction frame after frame
        (a clear NIS test, not one outlier): the robot was moved while silent, or got lost.
        Its pose spreads by ``relocalize_sigma_*`` so the observations that follow
        re-localize it, instead of being gated away while the map is dragged along."""
        cfg = self.config
        if clock.t > clock.suspect_until:
            # No gap lately. A robot whose observations disagree for ``join.lost_frames``
            # frames in a row is lost all the same (a particle filter whose every sample misses
            # a robust likelihood cannot correct itself, and its robot drifts blind): it is held
            # and re-found by the search, like a robot back from a silence.
            clock.lost = clock.lost + 1 if nis > cfg.relocalize_nis else 0
            if clock.lost >= cfg.join.lost_frames:
                clock.lost = 0
                self.counters.lost += 1
                self._start_rejoin(robot, clock, clock.v, clock.w)
            return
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
        if robot in self.joining:
            return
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
        return self.backend.robot_estimates(
            [r for r in ids if r in self.clocks and r not in self.joining]
        )

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self.backend.landmarks()
