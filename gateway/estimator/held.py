"""The held-robot machine: a robot whose pose is searched, *joining* (added without a start
pose) or *relocalizing* (a tracked robot back from a reboot, a long radio gap, or lost).

Its events are held in time order; its commands give its path since ``t0`` (a
``HeldPath``) and its observations (and other robots' sightings of it) are anchors
(``gateway.estimator.joining``). :meth:`HeldRobot.locate` searches its pose
(``joining.locate``) and says ``Found``, ``Kept`` or ``Waiting`` (why not yet). The stream
owns the back end and the counters; this class owns no estimator state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.estimator.config import FilterConfig
from gateway.estimator.events import Observations, Odometry, Ranges
from gateway.estimator.joining import (
    WAITING_FOR_ANCHORS,
    Anchor,
    Found,
    HeldPath,
    JoinResult,
    Waiting,
    confirms,
    locate,
)

HELD_PER_RETRY_STEP = 4.0  # the retry spacing grows by one step per this many held robots
NEW_ANCHORS_TO_RETRY = 2  # anchors that must arrive since the last search to search again


@dataclass
class HeldRobot:
    """A robot whose pose is being searched: its events since ``t0`` (s), held in time order,
    the commands among them (the one holding at ``t0``: ``v0``, ``w0``), and the anchors.
    ``prior``: when relocalizing, the track's prediction at ``t0`` (mean, covariance)."""

    t0: float
    v0: float = 0.0
    w0: float = 0.0
    t: float = -math.inf  # newest held time
    events: list[Odometry | Observations] = field(default_factory=list)
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    anchors: list[Anchor] = field(default_factory=list)
    first_observation: float | None = None
    last_try: float = -math.inf
    tried_with: int = 0  # anchors at the last search
    prior: tuple[np.ndarray, np.ndarray] | None = None
    relocalizing: bool = False
    reason: str = WAITING_FOR_ANCHORS
    unconfirmed: Found | None = None  # the last pose found from ranges, for a later search

    @property
    def state(self) -> str:
        """The socket's ``status`` of a robot without a fix: ``joining`` or ``relocalizing``."""
        return "relocalizing" if self.relocalizing else "joining"

    def hold(self, event: Odometry | Observations | Ranges) -> None:
        if not self.events and not self.relocalizing and isinstance(event, Odometry):
            self.t0 = event.t
        self.t = max(self.t, event.t)
        self.events.append(event)
        match event:
            case Odometry(t=t, v=v, w=w):
                if t <= self.t0 and not self.commands:
                    self.v0, self.w0 = v, w
                else:
                    self.commands.append((t, v, w))
            case Observations(t=t) | Ranges(t=t):
                if self.first_observation is None:
                    self.first_observation = t

    def prune(self, max_hold_s: float) -> int:
        """Let go of what is older than half ``max_hold_s`` once more than ``max_hold_s`` is
        held (its anchors drift too much); returns the number of events let go."""
        if self.t - self.t0 <= max_hold_s:
            return 0
        cut = self.t - 0.5 * max_hold_s
        for tc, v, w in self.commands:
            if tc > cut:
                break
            self.v0, self.w0 = v, w
        self.commands = [c for c in self.commands if c[0] > cut]
        kept = [e for e in self.events if e.t >= cut]
        dropped = len(self.events) - len(kept)
        self.events = kept
        self.anchors = [a for a in self.anchors if a.t >= cut]
        self.tried_with = 0
        self.t0, self.prior, self.unconfirmed = cut, None, None
        return dropped

    def due(self, config: FilterConfig, held_robots: int) -> bool:
        """Whether to search now: spaced by ``join.retry_s`` (longer with many robots held),
        enough anchors, and new ones since the last search. Marks the attempt."""
        jc = config.join
        spacing = jc.retry_s * max(1.0, held_robots / HELD_PER_RETRY_STEP)
        if self.t - self.last_try < spacing or len(self.anchors) < jc.min_observations:
            return False
        if len(self.anchors) - self.tried_with < NEW_ANCHORS_TO_RETRY:
            return False
        self.last_try, self.tried_with = self.t, len(self.anchors)
        return True

    def locate(
        self,
        landmarks: dict[int, tuple[np.ndarray, np.ndarray]],
        config: FilterConfig,
        rng: np.random.Generator,
    ) -> JoinResult:
        """Search the pose against ``landmarks`` (id -> mean, covariance, world frame). A pose
        found from ranges is taken once a later search's best pose is that pose again (that
        search need not be sure on its own: a rival may fit too, or it is still uncertain;
        ``join.confirm_ranges``, ``joining.confirms``)."""
        path = HeldPath(self.t0, self.v0, self.w0, tuple(sorted(self.commands)))
        found = locate(path, self.anchors, landmarks, config, rng, self.prior)
        jc, motion = config.join, config.motion
        if isinstance(found, Found) and found.from_ranges and jc.confirm_ranges:
            earlier, self.unconfirmed = self.unconfirmed, found
            later = (found.t_ref, found.pose_ref, found.cov_ref)
            if earlier is None or not confirms(earlier, later, path, motion, jc):
                found = Waiting("found once from ranges: waiting for a later search to agree")
        elif (
            isinstance(found, Waiting)
            and self.unconfirmed is not None
            and found.best is not None
            and confirms(self.unconfirmed, found.best, path, motion, jc)
        ):  # not sure on its own, but its best pose is the one found before: that one joins
            found, self.unconfirmed = self.unconfirmed, None
        if isinstance(found, Waiting):
            self.reason = found.reason
        return found
