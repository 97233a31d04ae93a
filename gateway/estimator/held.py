"""The held-robot machine: a robot whose pose is searched, *joining* (added without a start
pose) or *relocalizing* (a tracked robot back from a reboot, a long radio gap, or lost).

Its events are held in time order; its commands give its path since ``t0`` and its
observations (and other robots' sightings of it) are anchors (``gateway.estimator.joining``).
:meth:`HeldRobot.locate` searches its pose and says :class:`Joined` (how: ``joined``, ``kept``
or ``relocalized``) or :class:`Waiting` (why not yet). The stream owns the back end and the
counters; this class owns no estimator state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.estimator.config import FilterConfig
from gateway.estimator.events import Observations, Odometry
from gateway.estimator.joining import (
    Anchor,
    compose,
    laplace_at,
    rebase,
    relative_path,
    search,
    start_from,
)
from gateway.estimator.models import wrap

WAITING_FOR_ANCHORS = "waiting for observations of known landmarks or robots"
HELD_PER_RETRY_STEP = 4.0  # the retry spacing grows by one step per this many held robots
NEW_ANCHORS_TO_RETRY = 2  # anchors that must arrive since the last search to search again
KEPT_SIGMAS = 3.0  # a relocalized pose within this many search sigmas of the prediction: kept


@dataclass(frozen=True, slots=True)
class Joined:
    """The search found the robot: ``start`` = (pose at ``t0`` (x m, y m, yaw rad), its 3x3
    covariance, the search's position sigma m at the newest anchor), or None: its track's
    prediction was confirmed (``how == "kept"``)."""

    how: str  # "joined" | "kept" | "relocalized"
    start: tuple[np.ndarray, np.ndarray, float] | None


@dataclass(frozen=True, slots=True)
class Waiting:
    reason: str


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

    @property
    def state(self) -> str:
        """The socket's ``status`` of a robot without a fix: ``joining`` or ``relocalizing``."""
        return "relocalizing" if self.relocalizing else "joining"

    def hold(self, event: Odometry | Observations) -> None:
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
            case Observations(t=t):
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
        self.t0, self.prior = cut, None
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
    ) -> Joined | Waiting:
        """Search the pose against ``landmarks`` (id -> mean, covariance, world frame)."""
        jc = config.join
        times_all = np.array([a.t for a in self.anchors])
        rel_all, pv_all, tv_all = relative_path(
            self.t0, self.v0, self.w0, sorted(self.commands), times_all, config.motion
        )
        # The search looks at the newest anchors (its cost grows with them); the start pose's
        # posterior below uses all of them (one Gauss-Newton solve).
        k = max(0, len(self.anchors) - jc.max_anchors)
        anchors = self.anchors[k:]
        times, rel, pos_var, th_var = times_all[k:], rel_all[k:], pv_all[k:], tv_all[k:]
        ref = int(np.argmax(times))  # solve for the pose at the newest anchor
        rel_r, pv_r, tv_r = rebase(rel, pos_var, th_var, ref)
        prior = None
        if self.prior is not None:
            prior = (
                compose(self.prior[0], rel[ref]),
                self.prior[1] + np.diag([pos_var[ref]] * 2 + [th_var[ref]]),
            )
        res = search(anchors, landmarks, rel_r, pv_r, tv_r, jc, rng, prior)
        self.reason = res.reason
        if not res.ok or res.best is None:
            return Waiting(res.reason)
        if prior is not None and self._agrees(res.best.pose, res.best.cov, prior[0], config):
            return Joined("kept", None)
        x0, _ = start_from(res.best.pose, res.best.cov, rel[ref], pos_var[ref], th_var[ref])
        # The start's own posterior (drift counted from the start), for the replay's prior:
        # tighter than the newest pose's covariance carried back through the drift.
        x0, c0 = laplace_at(self.anchors, landmarks, rel_all, pv_all, tv_all, x0, jc.gate_nis)
        sigma = float(np.sqrt(np.linalg.eigvalsh(res.best.cov[:2, :2])[-1]))
        return Joined("relocalized" if self.relocalizing else "joined", (x0, c0, sigma))

    @staticmethod
    def _agrees(pose: np.ndarray, cov: np.ndarray, predicted: np.ndarray, config: FilterConfig):
        """Where the search puts the robot agrees with its track's prediction: within the
        search's :data:`KEPT_SIGMAS` sigma, at least ``join.kept_m`` / ``join.kept_rad``."""
        jc = config.join
        d = pose - predicted
        s_xy = KEPT_SIGMAS * float(np.sqrt(np.linalg.eigvalsh(cov[:2, :2])[-1]))
        s_th = KEPT_SIGMAS * float(np.sqrt(cov[2, 2]))
        return math.hypot(d[0], d[1]) <= max(s_xy, jc.kept_m) and abs(float(wrap(d[2]))) <= max(
            s_th, jc.kept_rad
        )
