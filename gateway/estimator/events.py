"""The estimator's input vocabulary: one frozen event class per kind of input.

Every producer (the radio pipeline, the MRCLAM loader, the simulated worlds, the benches) builds
these, and every consumer ``match``es on :data:`EstimatorEvent`. Times ``t`` are gateway seconds
(any epoch, the same for every robot); robots are the fleet's robot ids (1-254); poses are in
the world frame (x m, y m, yaw rad).
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.estimator.base import Obs


@dataclass(frozen=True, slots=True)
class AddRobot:
    """``robot`` starts (or restarts) at ``t`` s.

    ``pose`` (x m, y m, yaw rad, world frame): its start pose. None: no start pose; the robot
    joins by search, or defines the world frame if nothing else does yet; for a robot already
    tracked it is a reboot and the robot is re-found."""

    t: float
    robot: int
    pose: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class Odometry:
    """A command (``v`` m/s forward, ``w`` rad/s counter-clockwise) holding from ``t`` s until
    the robot's next one.

    ``after_loss``: the radio lost this robot's messages just before this one."""

    t: float
    robot: int
    v: float
    w: float
    after_loss: bool = False


@dataclass(frozen=True, slots=True)
class Observations:
    """One batch of range/bearing observations taken by ``robot`` at ``t`` s (ranges m,
    bearings rad in the observer's body frame; see :class:`~gateway.estimator.base.Obs`).

    ``after_loss``: the radio lost this robot's messages just before this one (the first
    message after an outage may be a frame, not a command)."""

    t: float
    robot: int
    items: tuple[Obs, ...]
    after_loss: bool = False


@dataclass(frozen=True, slots=True)
class RangeReading:
    """One range-only reading (no bearing)."""

    subject: int  # landmark/anchor id, or a robot id when is_robot
    is_robot: bool
    range: float  # metres, as measured (bias not removed)
    sigma: float | None  # the node's 1-sigma range noise in metres; None: the sensor model's
    rssi: float | None  # dBm, for RSSI-derived ranges; None otherwise


@dataclass(frozen=True, slots=True)
class Ranges:
    """One batch of range-only readings taken by ``robot`` at ``t`` s; ``after_loss`` as for
    :class:`Observations`."""

    t: float
    robot: int
    items: tuple[RangeReading, ...]
    after_loss: bool = False


@dataclass(frozen=True, slots=True)
class OdometryRun:
    """Consecutive commands of one robot, ``(t s, v m/s, w rad/s)`` in time order, each holding
    until the next: the samples of one odometry message, or a robot's queued commands merged
    when the estimator is behind. The same motion as one :class:`Odometry` per command, for
    the per-event work of one. ``t`` is the newest command's; ``after_loss`` the first one's."""

    robot: int
    commands: tuple[tuple[float, float, float], ...]
    after_loss: bool = False

    @property
    def t(self) -> float:
        return self.commands[-1][0]


EstimatorEvent = AddRobot | Odometry | Observations | Ranges


def time_order(event: EstimatorEvent) -> tuple[float, int, int]:
    """Sort key of a merged stream: time, then commands before the rest, then robot id."""
    return (event.t, 0 if isinstance(event, Odometry) else 1, event.robot)
