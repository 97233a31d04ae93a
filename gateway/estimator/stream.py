"""Streaming event API over any back end: ``odometry``, ``observe``, ``estimate``.

Events carry gateway time (seconds, any epoch). Robots may appear at any time; odometry is a
zero-order hold (a command applies until the next one, across gaps). Events are held for
``reorder_window_s`` (the constructor's; the daemon's ``[estimator] reorder_window_s``) and
released in time order (ties: odometry before observations, then arrival order), so moderately
out-of-order input is sorted; an event older than what was already released for its robot is
*late*: a late observation within ``late_tolerance_s`` (SPEC.md 7: 5 s) is applied at the
robot's current time with the motion since as extra variance (``late_applied``); a late command,
or an older observation, is counted and dropped. An exact duplicate (same robot, kind, time) is
counted and dropped. Bad values raise :class:`EstimatorError` before anything changes.

Frames and joining (``gateway.estimator.joining``): with a surveyed map
(:meth:`StreamingEstimator.set_surveyed_map`) every pose is in the map's frame; without one, the
first robot to report defines the world frame at its start (the origin, heading +x), and the
others join it. A robot added without a start pose is not guessed: its events are held and its
start pose searched against what is known until one pose explains them unambiguously; it is
then added with the search's covariance and its held events are replayed (its robot-robot
sightings, used by the search with the other robot's pose *at that instant*, are not replayed:
the other robot has moved on since). A robot that reboots, or whose odometry resumes after a
radio loss of more than ``tracking.rejoin_gap_s``, is held the same way: if its prediction explains
its new observations it keeps its track (``rejoins_kept``), otherwise it is re-localized by the
search (``rejoins_relocalized``); either way it no longer drags the map with a wrong pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Protocol, cast

import numpy as np

from gateway.estimator.base import (
    Backend,
    EstimatorError,
    Obs,
    RangeObs,
    RobotEstimate,
)
from gateway.estimator.config import ESTIMATORS, FilterConfig, RangeSensor
from gateway.estimator.ekfslam import DeadReckoningBackend, EkfSlamBackend
from gateway.estimator.events import (
    AddRobot,
    EstimatorEvent,
    Observations,
    Odometry,
    OdometryRun,
    RangeReading,
    Ranges,
)
from gateway.estimator.fastslam import ParticleBackend
from gateway.estimator.finding import Finder, JoinRecord
from gateway.estimator.groups import GroupedBackend
from gateway.estimator.held import HeldRobot
from gateway.estimator.models import MIN_BEARING_RANGE_M
from gateway.estimator.reorder import ReorderBuffer
from gateway.estimator.tracks import Track, TrackMonitor, Verdict, advance

CLOCK_EPSILON_S = 1e-9  # times closer than this to a track's clock are not behind it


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


@dataclass(frozen=True, slots=True)
class Reboot:
    """A tracked robot said hello without a start pose at ``t`` s: relocalize it from then."""

    t: float
    robot: int


@dataclass(frozen=True, slots=True)
class CommandRun:
    """Consecutive commands of one robot (``(t s, v m/s, w rad/s)``, in time order, command
    delay included) ``commands[start:stop]`` (``stop`` None: to the end); ``t`` is the first
    one's. The reorder buffer releases as many leading commands at once as time order with the
    other held events allows (``_split``), so the robot's other events keep their order with
    them; ``after_loss`` belongs to the run's first command only."""

    t: float
    robot: int
    commands: tuple[tuple[float, float, float], ...]
    start: int = 0
    after_loss: bool = False
    stop: int | None = None
    times: tuple[float, ...] | None = None  # every command's t (None: taken from them)

    def end(self) -> int:
        return len(self.commands) if self.stop is None else self.stop

    def all_times(self) -> tuple[float, ...]:
        """Every command's time (s), the run's whole ``commands``."""
        return self.times if self.times is not None else tuple(c[0] for c in self.commands)


Released = Odometry | Observations | Ranges | Reboot | CommandRun


def _priority(event: Released) -> int:
    """Equal times: commands (and reboots) before observations and ranges."""
    return 1 if isinstance(event, Observations | Ranges) else 0


def _parts(event: Released) -> tuple[float, ...] | None:
    """The times (s) of a command run's commands still to release; None for other events."""
    if not isinstance(event, CommandRun):
        return None
    return event.all_times()[event.start : event.end()]


def _split(event: Released, n: int) -> tuple[Released, Released | None]:
    """A command run's next ``n`` commands now, the rest (None: none left)."""
    assert isinstance(event, CommandRun)
    i, end, cmds, times = event.start, event.end(), event.commands, event.all_times()
    stop = min(i + n, end)
    now = CommandRun(event.t, event.robot, cmds, i, event.after_loss, stop, times)
    if stop == end:
        return now, None
    return now, CommandRun(times[stop], event.robot, cmds, stop, False, event.stop, times)


Command = tuple[float, float]  # (v m/s, w rad/s)
# When an event arrived (gateway s, the events' time axis; None: at its own time, as the events
# of a recorded data set do). An event stamped after its arrival plus the command delay (a clock
# offset learned from a delayed message) is held the reorder window from then
# (``reorder.ReorderBuffer``'s ``lead_s``: one lead for every kind keeps a robot's events in order).
Arrival = float | None


Commands = Iterable[tuple[float, float, float]]  # (t s, v m/s, w rad/s)


def _apply_commands(
    backend: Backend, counters: StreamCounters, robot: int, track: Track, cmds: Commands
) -> None:
    """Commands ``(t, v, w)`` of tracked ``robot``, none after a loss, in time order: what
    ``StreamingEstimator._take`` does with one :class:`Odometry` each (a command behind the
    track's clock is late; otherwise the track advances to it and it holds from then on)."""
    for t, v, w in cmds:
        if t < track.t - CLOCK_EPSILON_S:
            counters.late += 1  # superseded by the newer command already holding
            continue
        counters.odometry += 1
        advance(backend, robot, track, t)
        track.odom_t, track.v, track.w = t, v, w


def _count(counters: StreamCounters, event: Odometry | Observations | Ranges) -> None:
    if isinstance(event, Odometry):
        counters.odometry += 1
    else:
        counters.observations += 1


def _initial_cov(config: FilterConfig) -> np.ndarray:
    """A start pose's covariance (m^2, rad^2) when the caller gives none."""
    sxy, sth = config.initial_sigma_xy, config.initial_sigma_theta
    return np.diag([sxy**2, sxy**2, sth**2])


def _behind(track: Track, t: float) -> float:
    """How far (s) ``t`` is behind the track's clock; 0 if it is not (to within 1 ns)."""
    return track.t - t if t < track.t - CLOCK_EPSILON_S else 0.0


def _aged(o: Obs | RangeObs, lag: float, v: float, w: float) -> Obs | RangeObs:
    """``o`` taken ``lag`` s ago, applied now: the observer moved up to ``|v| lag`` and turned
    up to ``|w| lag`` since (the command holding), added to its range and bearing variance (a
    range only: to its range variance)."""
    moved, turned = abs(v) * lag, abs(w) * lag
    if isinstance(o, RangeObs):
        return replace(o, extra_range_var=o.extra_range_var + moved**2)
    return replace(
        o,
        extra_range_var=o.extra_range_var + moved**2,
        extra_bearing_var=o.extra_bearing_var
        + turned**2
        + (moved / max(o.range, MIN_BEARING_RANGE_M)) ** 2,
    )


class RangeLike(Protocol):
    """A range reading of any type with these fields (the wire's ``RangeReading``)."""

    subject: int
    is_robot: bool
    range: float
    sigma: float | None
    rssi: float | None


Readings = Iterable[RangeLike]
StartPose = Iterable[float] | None  # (x m, y m, yaw rad); None: none, the robot joins by search
Cov = np.ndarray | None  # a start pose's covariance (3x3, m^2, rad^2); None: the config's


def _range_obs(o: RangeLike) -> RangeObs:
    if isinstance(o, RangeObs):
        return o
    return RangeObs(int(o.subject), bool(o.is_robot), float(o.range), o.sigma, o.rssi)


def _check_ranges(
    robot: int, t: float, items: tuple[RangeObs, ...], rs: RangeSensor, surveyed: set[int]
) -> None:
    if bad := _bad_range(items, rs, surveyed):
        raise EstimatorError(f"range by robot {robot} to {bad}")
    if not math.isfinite(t):
        raise EstimatorError(f"range time {t} is not finite")


def _bad_range(items: tuple[RangeObs, ...], rs: RangeSensor, surveyed: set[int]) -> str:
    """Why a batch of range readings is refused ("" if it is not): a range not finite,
    negative or beyond ``max_range_m``, a bad sigma or RSSI, or (with a surveyed map and
    ``unsurveyed = "error"``) an anchor that is not in the surveyed map."""
    for o in items:
        if not math.isfinite(o.range) or not 0.0 <= o.range <= rs.max_range_m:
            return f"{o.subject}: range {o.range} m is not in 0-{rs.max_range_m:g} m"
        if o.sigma is not None and not (math.isfinite(o.sigma) and o.sigma > 0):
            return f"{o.subject}: sigma {o.sigma} m must be finite and > 0"
        if o.rssi is not None and not (math.isfinite(o.rssi) and -150 <= o.rssi <= 30):
            return f"{o.subject}: RSSI {o.rssi} dBm is not in -150-30 dBm"
        if not o.is_robot and surveyed and rs.unsurveyed == "error" and o.subject not in surveyed:
            return f"{o.subject}: anchor is not in the surveyed map"
    return ""


def _check_command(robot: int, t: float, v: float, w: float) -> None:
    if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(w)):
        raise EstimatorError(f"odometry for robot {robot}: non-finite value (t={t}, v={v}, w={w})")


def _check_commands(robot: int, cmds: tuple[tuple[float, float, float], ...]) -> None:
    for t, v, w in cmds:
        if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(w)):
            _check_command(robot, t, v, w)


def _check_observations(robot: int, t: float, obs: tuple[Obs, ...]) -> None:
    for o in obs:
        if not (math.isfinite(o.range) and math.isfinite(o.bearing)) or o.range < 0:
            raise EstimatorError(
                f"observation by robot {robot} of {o.subject}: range must be finite and "
                f">= 0, bearing finite (got {o.range}, {o.bearing})"
            )
    if not math.isfinite(t):
        raise EstimatorError(f"observation time {t} is not finite")


def _checked(counters: StreamCounters, check: Callable[..., None], *args: object) -> None:
    """Run ``check``; a refused event is counted as ``invalid`` and raised."""
    try:
        check(*args)
    except EstimatorError:
        counters.invalid += 1
        raise


@dataclass
class StreamCounters:
    """Events taken (``odometry``, ``observations``: released in order, for a tracked or held
    robot, counted once), dropped (``late``, ``duplicates``, ``invalid``, ``held_dropped``),
    and what the tracks went through."""

    odometry: int = 0
    observations: int = 0
    late: int = 0
    late_applied: int = 0
    gaps: int = 0
    relocalizations: int = 0  # watched tracks spread after disagreeing
    joined: int = 0
    rejoins_kept: int = 0  # relocalizing robots whose prediction the search confirmed
    rejoins_relocalized: int = 0  # relocalizing robots moved to where the search found them
    lost: int = 0
    join_searches: int = 0
    held_dropped: int = 0
    duplicates: int = 0
    invalid: int = 0
    robots_added: int = 0


class StreamingEstimator:
    """Time-ordered event front end over one back end. Times s; ranges m; angles rad."""

    def __init__(
        self,
        config: FilterConfig | None = None,
        estimator: str = "pso-fastslam",
        reorder_window_s: float = 0.0,
    ):
        """``reorder_window_s``: event time (s) events are held to sort them (0: the input
        arrives in time order, as a recorded data set does)."""
        self.config = config or FilterConfig()
        self.backend = make_backend(estimator, self.config)
        self.estimator = estimator
        self.tracks: dict[int, Track] = {}
        self.counters = StreamCounters()
        self.monitor = TrackMonitor(self.config, self.backend.samples_poses)
        self.finder = Finder(self.config, self.backend, self.tracks, self.counters, self._replay)
        self.held = self.finder.held  # robots being searched: joining or relocalizing
        self.joins = self.finder.joins
        self.last_update_stats: dict[int, object] = {}
        self.surveyed: set[int] = set()
        d = self.config.motion.command_delay_s  # an event may be due up to d after its arrival
        window = max(reorder_window_s, d)  # delayed commands land in the future: hold them
        self.buffer: ReorderBuffer[Released] = ReorderBuffer(window, _priority, _split, _parts, d)

    # --- robots ------------------------------------------------------------------------
    def add_robot(
        self, robot: int, t: float, pose: StartPose, cov: Cov = None, at: Arrival = None
    ) -> None:
        """Start tracking ``robot`` at ``pose`` (x m, y m, yaw rad) at time ``t`` (arrived ``at``).

        ``pose`` None: no start pose. The robot is held and searched (it joins when found), or
        defines the world frame if nothing else does yet. For a robot already tracked it is a
        reboot: the robot is relocalized from time ``t`` (in time order with its events)."""
        if not math.isfinite(t):
            self.counters.invalid += 1
            raise EstimatorError(f"bad time t={t}")
        if pose is None:
            if robot in self.tracks:
                self._take_all(self.buffer.push(Reboot(t, robot), at))
            elif robot not in self.held and not self._frame_defined():
                self._define_frame(robot, t)
            elif robot not in self.held:
                self.held[robot] = HeldRobot(t0=t, t=t)
            return
        p = np.asarray(list(pose), float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            self.counters.invalid += 1
            raise EstimatorError(f"bad initial pose {p!r} at t={t}")
        if robot in self.tracks:
            raise EstimatorError(f"robot {robot} already tracked")
        cov = _initial_cov(self.config) if cov is None else np.asarray(cov, float)
        self.backend.add_robot(robot, t, p, cov)
        self.tracks[robot] = Track(t)
        self.counters.robots_added += 1

    def has_robot(self, robot: int) -> bool:
        """Tracked or being searched."""
        return robot in self.tracks or robot in self.held

    def set_surveyed_map(self, landmarks: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Landmarks surveyed in the world frame (id -> mean (2,) m, covariance (2,2) m^2):
        every pose is in their frame, robots without start poses join against them."""
        seed = getattr(self.backend, "seed_landmarks", None)
        if seed is None:
            raise EstimatorError(f"{self.estimator} cannot take a surveyed map")
        seed({k: (np.asarray(m, float), np.asarray(c, float)) for k, (m, c) in landmarks.items()})
        self.surveyed |= set(landmarks)

    def _define_frame(self, robot: int, t: float) -> None:
        s = self.config.join.frame_sigma_m
        self.add_robot(robot, t, (0.0, 0.0, 0.0), np.diag([s * s, s * s, s * s]))
        self.joins.append(JoinRecord(robot, t, t, 0.0, "frame"))

    def _frame_defined(self) -> bool:
        return bool(self.tracks) or bool(self.surveyed)

    def joining_status(self) -> dict[int, dict[str, object]]:
        """Robots without a pose yet (``Finder.status``)."""
        return self.finder.status()

    # --- events in -----------------------------------------------------------------------
    def push(self, event: EstimatorEvent | OdometryRun, at: Arrival = None) -> None:
        """Take one event, arrived ``at`` (:data:`Arrival`); a hello (:class:`AddRobot`) with a
        start pose for a robot already tracked or searched changes nothing."""
        match event:
            case OdometryRun(robot=robot, commands=commands, after_loss=after_loss):
                self.odometry_run(robot, commands, after_loss, at)
            case Odometry(t=t, robot=robot, v=v, w=w, after_loss=after_loss):
                self.odometry(robot, t, v, w, after_loss, at)
            case Observations(t=t, robot=robot, items=items, after_loss=after_loss):
                self.observe(robot, t, items, after_loss, at)
            case AddRobot(t=t, robot=robot, pose=None):
                self.add_robot(robot, t, None, at=at)
            case AddRobot(t=t, robot=robot, pose=pose) if not self.has_robot(robot):
                self.add_robot(robot, t, pose)
            case Ranges(t=t, robot=robot, items=items, after_loss=after_loss):
                self.ranges(robot, t, items, after_loss, at)

    def odometry(
        self, robot: int, t: float, v: float, w: float, after_loss: bool = False, at: Arrival = None
    ) -> None:
        """Command (v m/s, w rad/s) holding from ``t`` (gateway s, arrived ``at``) until the next
        one. ``after_loss``: the radio lost this robot's messages just before this one. If the
        odometry also went silent for more than ``tracking.gap_s``, what the robot did meanwhile
        is unknown, and its pose uncertainty grows accordingly. A quiet log with no loss
        (MRCLAM's own gaps) is a held command, not a gap."""
        _checked(self.counters, _check_command, robot, t, v, w)
        delay = self.config.motion.command_delay_s
        ev = Odometry(t + delay, robot, v, w, after_loss)
        self._take_all(self.buffer.push(ev, at))

    def odometry_run(
        self, robot: int, commands: Commands, after_loss: bool = False, at: Arrival = None
    ) -> None:
        """Consecutive commands (t gateway s, v m/s, w rad/s; in time order) of one robot as one
        event (an odometry message's samples; a robot's queued runs, merged): the estimates of
        :meth:`odometry` of each in turn. ``after_loss`` is the first command's."""
        cmds = tuple(commands)
        _checked(self.counters, _check_commands, robot, cmds)
        if not cmds:
            return
        d = self.config.motion.command_delay_s
        cmds = tuple((t + d, v, w) for t, v, w in cmds) if d else cmds
        times = tuple(c[0] for c in cmds)
        run = CommandRun(times[0], robot, cmds, 0, after_loss, None, times)
        self._take_all(self.buffer.push(run, at))

    def oldest_held_time(self) -> float:
        """Due time (s) of the oldest event held in the reorder buffer (inf: none; ``reorder``)."""
        return self.buffer.oldest_held_time()

    def observe(
        self, robot: int, t: float, obs: Iterable[Obs], after_loss: bool = False, at: Arrival = None
    ) -> None:
        """One batch of range/bearing observations taken by ``robot`` at ``t``; ``after_loss``
        and ``at`` as for :meth:`odometry` (a frame can be the first message after an outage)."""
        items = tuple(obs)
        _checked(self.counters, _check_observations, robot, t, items)
        if items:
            self._take_all(self.buffer.push(Observations(t, robot, items, after_loss), at))

    def ranges(
        self, robot: int, t: float, readings: Readings, after_loss: bool = False, at: Arrival = None
    ) -> None:
        """Range-only readings taken by ``robot`` at ``t`` (metres as measured; ``base.RangeObs``);
        refused before anything changes when :func:`_bad_range` says why."""
        items = tuple(_range_obs(o) for o in readings)
        rs = self.config.range_sensor
        _checked(self.counters, _check_ranges, robot, t, items, rs, self.surveyed)
        if items:
            batch = Ranges(t, robot, cast(tuple[RangeReading, ...], items), after_loss)
            self._take_all(self.buffer.push(batch, at))

    def flush(self, now: float | None = None) -> None:
        """Release every held event (end of a replay, or before a final estimate); given
        ``now`` (gateway s: every event due before it was pushed), only what the window held
        until then, with no later event needed (``ReorderBuffer.advance``)."""
        self._take_all(self.buffer.flush() if now is None else self.buffer.advance(now))

    def _take_all(self, released: list[Released] | None) -> None:
        if released is None:
            self.counters.duplicates += 1
            return
        for event in released:
            self._take(event)

    def _take(self, event: Released) -> None:
        """One event released in time order: counted here, and only here."""
        robot = event.robot
        if robot not in self.tracks and robot not in self.held:
            if isinstance(event, Reboot):
                return
            if self._frame_defined():
                self.held[robot] = HeldRobot(t0=event.t, t=event.t)
            else:
                self._define_frame(robot, event.t)
        if isinstance(event, CommandRun):
            _take_run(self, event)
            return
        if robot in self.held:
            if not isinstance(event, Reboot):
                _count(self.counters, event)
                self.finder.hold(robot, event)
            return
        track, tolerance = self.tracks[robot], self.config.late_tolerance_s
        match event:
            case Reboot(t=t):
                self._reboot(robot, track, t)
            case Odometry() if _behind(track, event.t):
                self.counters.late += 1  # superseded by the newer command already holding
            case Odometry():
                _count(self.counters, event)
                self._resume(robot, track, event.t, (event.v, event.w), event.after_loss)
            case Observations() | Ranges() if _behind(track, event.t) > tolerance:
                self.counters.late += 1  # would say more about the delay than about the world
            case Observations() | Ranges():
                if _behind(track, event.t):
                    self.counters.late_applied += 1
                _count(self.counters, event)
                if event.after_loss and self._resume(robot, track, event.t, None, True):
                    self.finder.hold(robot, event)
                    return
                self._batch(robot, track, event)

    # --- tracked robots ------------------------------------------------------------------
    def _reboot(self, robot: int, track: Track, t: float) -> None:
        advance(self.backend, robot, track, t)
        self._gap(robot, track, max(track.since_command(t), self.config.tracking.gap_s))
        self.finder.relocalize(robot, track, 0.0, 0.0)

    def _resume(self, robot: int, track: Track, t: float, cmd: Command | None, loss: bool) -> bool:
        """Advance ``robot`` to ``t`` for a new command ``cmd`` (v, w), or for a frame (None: the
        holding command counts from ``t`` on, so the next command does not apply the gap
        again). After a radio ``loss`` the gap it ends spreads the pose first; True: the gap
        was long enough to re-find the robot, which is now held."""
        advance(self.backend, robot, track, t)
        gap = track.since_command(t)
        if loss and gap > self.config.tracking.gap_s:
            self._gap(robot, track, gap)
        if cmd is not None:
            track.odom_t, (track.v, track.w) = t, cmd
        elif track.odom_t is not None:
            track.odom_t = max(track.odom_t, t)
        if loss and gap > self.config.tracking.rejoin_gap_s:
            self.finder.relocalize(robot, track, track.v, track.w)
            return True
        return False

    def _batch(self, robot: int, track: Track, event: Observations | Ranges) -> None:
        """A batch of observations (or ranges) taken by tracked ``robot``: applied at its time
        (a late one within the tolerance at the track's time, aged); sightings (ranges) of held
        robots become their anchors; the monitor judges the frame's NIS."""
        ranges = isinstance(event, Ranges)
        t, items = event.t, cast(tuple[Obs | RangeObs, ...], event.items)
        if lag := _behind(track, t):  # late, within the tolerance: applied now, aged
            t, items = track.t, tuple(_aged(o, lag, track.v, track.w) for o in items)
        advance(self.backend, robot, track, t)
        used = [o for o in items if not (o.is_robot and o.subject in self.held)]
        for o in used:
            if o.is_robot and o.subject in self.tracks and o.subject != robot:
                advance(self.backend, o.subject, self.tracks[o.subject], t)
        if used:
            if ranges:
                stats = self.backend.update_ranges(robot, t, cast(list[RangeObs], used))
            else:
                stats = self.backend.update(robot, t, cast(list[Obs], used))
            self.last_update_stats[robot] = stats
            match self.monitor.observed(track, stats.nis, ranges):
                case Verdict.SPREAD:
                    self.backend.diffuse(robot, self.monitor.spread(ranges))
                    self.counters.relocalizations += 1
                case Verdict.LOST:
                    self.counters.lost += 1
                    self.finder.relocalize(robot, track, track.v, track.w)
        for o in items:
            if o.is_robot and o.subject in self.held and o.subject != robot:
                self.finder.sighted(robot, t, o)

    def _gap(self, robot: int, track: Track, gap: float) -> None:
        self.backend.diffuse(robot, self.monitor.gap(track, gap))
        self.counters.gaps += 1

    def _replay(self, robot: int, event: Odometry | Observations | Ranges) -> None:
        """A held event applied to the robot's new track (counted when it was held)."""
        track = self.tracks.get(robot)
        if track is None or robot in self.held:  # relocalizing again during the replay
            if robot in self.held:
                self.finder.hold(robot, event)
            return
        tolerance = self.config.late_tolerance_s
        match event:
            case Odometry() if not _behind(track, event.t):
                self._resume(robot, track, event.t, (event.v, event.w), False)
            case Observations() | Ranges() if _behind(track, event.t) <= tolerance:
                landmarks = tuple(o for o in event.items if not o.is_robot)
                if landmarks:
                    self._batch(robot, track, replace(event, items=landmarks, after_loss=False))

    # --- outputs -----------------------------------------------------------------------
    def estimate(
        self, robot: int | None = None, robots: Iterable[int] | None = None
    ) -> dict[int, RobotEstimate]:
        """Current estimate of ``robot``, of ``robots``, or of every robot (at each robot's
        latest released time)."""
        if robot is not None:
            ids = [robot]
        else:
            ids = sorted(self.tracks) if robots is None else list(robots)
        return self.backend.robot_estimates(
            [r for r in ids if r in self.tracks and r not in self.held]
        )

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self.backend.landmarks()


def _take_run(est: StreamingEstimator, run: CommandRun) -> None:
    """Released commands of one robot, applied as ``est._take`` applies one :class:`Odometry`
    each (the first, after a loss, exactly so; the rest, of a tracked robot, by the same steps
    without the per-event dispatch: :func:`_apply_commands`)."""
    robot, cmds, i, end = run.robot, run.commands, run.start, run.end()
    if run.after_loss:
        t, v, w = cmds[i]
        est._take(Odometry(t, robot, v, w, True))
        i += 1
    track = est.tracks.get(robot)
    if track is None or robot in est.held:
        for t, v, w in cmds[i:end]:
            est._take(Odometry(t, robot, v, w))
    else:
        _apply_commands(est.backend, est.counters, robot, track, cmds[i:end])
