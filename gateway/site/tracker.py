"""Zone membership from a pose and its covariance, with hysteresis and a minimum dwell.

``membership`` gives the probability that a robot whose position is N(mean, cov) (map frame,
m, m^2) is inside a zone: the share of a fixed set of Gaussian samples (``SAMPLES`` of them,
drawn once, symmetric) that fall inside the polygon, vectorized over the samples.

``ZoneTracker.update(robot, t, mean, cov)`` turns a stream of poses into ``ZoneEvent``
values. A robot outside a zone *enters* when its probability has stayed >= ``enter`` for
``dwell_s`` seconds; one inside *leaves* when it has stayed <= ``leave`` for ``dwell_s``. Between
the two thresholds nothing changes (hysteresis), and a robot never gets two events for one
zone less than ``dwell_s`` apart, so a robot parked on a boundary does not flap. An event's
``time`` is when the probability last crossed 0.5 towards the new side (when the estimate
crossed the boundary): interpolated linearly in the probability between the last pose below
0.5 and the first at or above it, when they are at most ``INTERPOLATE_MAX_S`` apart (poses come
sparser than the estimator's events when the daemon is busy, so the first pose past the edge
can be well after the crossing), else that first pose's time. ``decided`` is the pose time when
the dwell had passed. Times are the caller's (seconds, any clock); no I/O and no clock of its
own.

``forget(robot, t, reason)`` is for a robot whose position is no longer known (offline, gone
from the network, or held without a fix): it leaves every zone it was in at once (no dwell),
each event with that ``reason``, ``probability`` 0, ``time`` its last pose's time (when it was
last known inside) and ``decided`` ``t``; the robot is then untracked until its next pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from gateway.site.zones import Zone

SAMPLES = 256
SIGMA_SPAN = 4.0  # samples beyond this many sigma are ignored by the bounding-box test
INTERPOLATE_MAX_S = 2.0  # a crossing between poses further apart is dated at the later one
_Z = np.random.default_rng(20250611).standard_normal((SAMPLES // 2, 2))
STANDARD_SAMPLES = np.concatenate([_Z, -_Z])  # (SAMPLES, 2), mean exactly 0


@dataclass(frozen=True, slots=True)
class ZoneEvent:
    """``robot`` ``kind`` (entered/left) ``zone`` at pose time ``time`` (s); ``probability``
    of being inside when it was decided, at ``decided`` (s); ``robot_time`` (s on the robot's
    clock) of the crossing, where the pose carried one. ``reason`` is None for a crossing,
    else why the robot's position was forgotten (``FORGET_REASONS``)."""

    robot: int
    zone: str
    kind: Literal["entered", "left"]
    time: float
    decided: float
    probability: float
    robot_time: float | None = None
    reason: str | None = None


FORGET_REASONS = ("offline", "left_network", "no_fix")


def membership(zone: Zone, mean: np.ndarray, cov: np.ndarray) -> float:
    """P(position inside ``zone``) for a position N(mean, cov), mean (2,) m, cov (2, 2) m^2."""
    mean = np.asarray(mean, float)[:2]
    cov = np.asarray(cov, float)[:2, :2]
    sx, sy = np.sqrt(max(cov[0, 0], 0.0)), np.sqrt(max(cov[1, 1], 0.0))
    x0, y0, x1, y1 = zone.bbox
    span_x, span_y = SIGMA_SPAN * sx, SIGMA_SPAN * sy
    if (
        mean[0] + span_x < x0
        or mean[0] - span_x > x1
        or mean[1] + span_y < y0
        or mean[1] - span_y > y1
    ):
        return 0.0
    try:
        chol = np.linalg.cholesky(cov + 1e-12 * np.eye(2))
    except np.linalg.LinAlgError:
        chol = np.diag([sx, sy])
    pts = mean + STANDARD_SAMPLES @ chol.T
    return float(np.count_nonzero(zone.contains(pts[:, 0], pts[:, 1]))) / len(pts)


@dataclass
class _Membership:
    inside: bool = False
    probability: float = 0.0
    since: float | None = None  # pose time the pending change's condition started
    since_robot_time: float | None = None
    half: tuple[float, float | None] | None = None  # (t, robot_time) P last crossed 0.5
    last_event: float = -np.inf
    previous: tuple[float, float | None, float] | None = None  # the last pose's t, robot_time, P


def _half_time(
    before: tuple[float, float | None, float] | None, t: float, robot_time: float | None, p: float
) -> tuple[float, float | None]:
    """When P crossed 0.5 between the pose ``before`` (t, robot_time, P) and this one (``t``,
    ``robot_time``, ``p``), by linear interpolation in P; this pose's times when there is no
    pose before, or it is more than ``INTERPOLATE_MAX_S`` older."""
    if before is None or not 0.0 < t - before[0] <= INTERPOLATE_MAX_S or p == before[2]:
        return t, robot_time
    f = min(max((0.5 - before[2]) / (p - before[2]), 0.0), 1.0)  # 0: at before, 1: now
    at = before[0] + f * (t - before[0])
    at_robot = robot_time
    if robot_time is not None and before[1] is not None:
        at_robot = before[1] + f * (robot_time - before[1])
    return at, at_robot


@dataclass
class ZoneTracker:
    """Per robot and zone, the hysteresis state machine described in the module docstring."""

    zones: list[Zone]
    enter: float = 0.7
    leave: float = 0.3
    dwell_s: float = 0.5
    _state: dict[tuple[int, str], _Membership] = field(default_factory=dict)
    _last_pose: dict[int, tuple[float, float | None]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0.0 <= self.leave < self.enter <= 1.0:
            raise ValueError(
                f"need 0 <= leave < enter <= 1 (got leave {self.leave}, enter {self.enter})"
            )
        if self.dwell_s < 0:
            raise ValueError("dwell_s must be >= 0")

    def update(
        self,
        robot: int,
        t: float,
        mean: np.ndarray,
        cov: np.ndarray,
        robot_time: float | None = None,
    ) -> list[ZoneEvent]:
        """One pose of ``robot`` at time ``t`` (s): the events it completes, in zone order."""
        out = []
        self._last_pose[robot] = (t, robot_time)
        for z in self.zones:
            m = self._state.setdefault((robot, z.name), _Membership())
            p = membership(z, mean, cov)
            m.probability = p
            before, m.previous = m.previous, (t, robot_time, p)
            over_half = p < 0.5 if m.inside else p >= 0.5
            if not over_half:
                m.half = None
            elif m.half is None:
                m.half = _half_time(before, t, robot_time, p)
            crossing = p <= self.leave if m.inside else p >= self.enter
            if not crossing:
                m.since = m.since_robot_time = None
                continue
            if m.since is None:
                m.since, m.since_robot_time = t, robot_time
            if t - m.since >= self.dwell_s and t - m.last_event >= self.dwell_s:
                m.inside = not m.inside
                m.last_event = t
                at, at_robot = m.half or (m.since, m.since_robot_time)
                kind: Literal["entered", "left"] = "entered" if m.inside else "left"
                out.append(ZoneEvent(robot, z.name, kind, at, t, round(p, 3), at_robot))
                m.since = m.since_robot_time = m.half = None
        return out

    def forget(self, robot: int, t: float | None, reason: str = "offline") -> list[ZoneEvent]:
        """``robot``'s position is unknown from ``t`` (s; None: its last pose's time) on, for
        ``reason`` (one of ``FORGET_REASONS``): a ``left`` for every zone it was in, in zone
        order, and it is untracked until its next pose."""
        if reason not in FORGET_REASONS:
            raise ValueError(f"reason must be one of {', '.join(FORGET_REASONS)}")
        last_t, last_robot_t = self._last_pose.pop(robot, (t or 0.0, None))
        t = last_t if t is None else t
        out = []
        for z in self.zones:
            m = self._state.pop((robot, z.name), None)
            if m is not None and m.inside:
                out.append(ZoneEvent(robot, z.name, "left", last_t, t, 0.0, last_robot_t, reason))
        return out

    def zones_of(self, robot: int) -> list[str]:
        """The zones ``robot`` is in now, in configuration order."""
        return [z.name for z in self.zones if self._get(robot, z.name).inside]

    def probabilities(self, robot: int) -> dict[str, float]:
        return {z.name: round(self._get(robot, z.name).probability, 3) for z in self.zones}

    def tracks(self, robot: int) -> bool:
        """Whether ``robot`` has had a pose since it was last forgotten."""
        return robot in self._last_pose

    def robots(self) -> list[int]:
        return sorted({r for r, _ in self._state})

    def occupancy(self) -> dict[str, list[int]]:
        """Zone name -> the robots in it now (sorted)."""
        occ: dict[str, list[int]] = {z.name: [] for z in self.zones}
        for (rid, name), m in sorted(self._state.items()):
            if m.inside:
                occ[name].append(rid)
        return occ

    def _get(self, robot: int, name: str) -> _Membership:
        return self._state.get((robot, name)) or _Membership()
