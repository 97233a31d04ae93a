"""The estimator's queued events when it is behind: merged odometry, newest observations first.

Pure functions over the feed's queue (``(event, arrival gateway monotonic s)`` pairs, in the
order they were put); no I/O, no estimator state.

- :func:`merge_odometry`: each robot's consecutive queued odometry (no other event of that
  robot between) as one :class:`OdometryRun`: under the zero-order hold the same motion,
  command by command, for the per-event work of one (exact).
- :func:`newest_first`: a queue that merging leaves full (before an observation is dropped).
  A robot's odometry is merged across its own observations too: its queued observations are
  cut into *spans* that each reach back at most ``tolerance`` (the feed gives 0.8 x
  ``late_tolerance_s``) from their newest one; per span, the run of the robot's commands up to
  that newest observation goes first, then the span's observations, newest first. The
  estimator's reorder buffer releases the run ahead of them, so the older ones arrive late by
  at most the span (never more than the tolerance: none is dropped as too late) and are
  applied at the robot's time with the motion since as extra noise (the stream's
  ``late_applied``); the motion itself is the same, command by command. What has to keep its
  place in time is not moved: hellos, events after a radio loss (they start a new span), and
  observations of other robots (their pose at that instant is the measurement's target).
  Measured, it costs accuracy and, with the joint particle set, CPU (an observation after
  seconds of prediction makes the set resample): the last step before a drop, not the first.
"""

from __future__ import annotations

import math
from typing import TypeAlias

from gateway.estimator.events import (
    EstimatorEvent,
    Observations,
    Odometry,
    OdometryRun,
    Ranges,
)

Queued: TypeAlias = tuple[EstimatorEvent | OdometryRun, float]  # (event, arrival s)
Command = tuple[float, float, float]  # (t s, v m/s, w rad/s)


def merge_odometry(events: list[Queued]) -> tuple[list[Queued], int]:
    """Each robot's consecutive odometry (no other event of that robot between, none after a
    radio loss) as one :class:`OdometryRun` at the place of its first, with the newest
    arrival; returns the events and how many odometry events were merged into an earlier
    one."""
    out: list[Queued] = []
    runs: dict[int, list[Command]] = {}  # index in out -> its commands
    last: dict[int, int] = {}  # robot -> index in out of its newest event
    newest: dict[int, float] = {}
    merged = 0
    for ev, arrival in events:
        cmds = commands_of(ev)
        i = last.get(ev.robot)
        after_loss = isinstance(ev, Odometry | OdometryRun) and ev.after_loss
        if cmds and not after_loss and i is not None and commands_of(out[i][0]):
            runs.setdefault(i, list(commands_of(out[i][0]))).extend(cmds)
            newest[i] = arrival
            merged += 1
            continue
        last[ev.robot] = len(out)
        out.append((ev, arrival))
    for i, commands in runs.items():
        first = out[i][0]
        assert isinstance(first, Odometry | OdometryRun)
        out[i] = (OdometryRun(first.robot, tuple(commands), first.after_loss), newest[i])
    return out, merged


def commands_of(ev: EstimatorEvent | OdometryRun) -> tuple[Command, ...]:
    """The commands an event carries (none for what is not odometry)."""
    if isinstance(ev, OdometryRun):
        return ev.commands
    return ((ev.t, ev.v, ev.w),) if isinstance(ev, Odometry) else ()


def _movable(ev: EstimatorEvent | OdometryRun) -> bool:
    """An observation that may be applied late: not the first after a radio loss, no robot
    among its subjects."""
    return isinstance(ev, Observations | Ranges) and not (
        ev.after_loss or any(o.is_robot for o in ev.items)
    )


def _starts_run(ev: EstimatorEvent | OdometryRun) -> bool:
    return isinstance(ev, Odometry | OdometryRun)


class _Segment:
    """One robot's queued odometry and movable observations with no other event of it between
    (a command after a radio loss may be the first), put in the place of its first command."""

    __slots__ = ("after_loss", "arrivals", "commands", "observations", "odometry", "robot")

    def __init__(self, robot: int, after_loss: bool) -> None:
        self.robot = robot
        self.commands: list[Command] = []
        self.observations: list[Queued] = []
        self.odometry = 0  # odometry events taken
        self.arrivals: list[float] = []  # each command's arrival (s)
        self.after_loss = after_loss  # the first command's


def _spans(observations: list[Queued], tolerance: float) -> list[list[Queued]]:
    """``observations`` (time order) cut, from the newest back, into spans each within
    ``tolerance`` (s) of its newest; oldest span first, each newest first."""
    spans: list[list[Queued]] = []
    i = len(observations) - 1
    while i >= 0:
        newest_t, span = observations[i][0].t, []
        while i >= 0 and newest_t - observations[i][0].t <= tolerance:
            span.append(observations[i])
            i -= 1
        spans.append(span)
    return spans[::-1]


def _expand(seg: _Segment, tolerance: float, delay: float) -> tuple[list[Queued], int]:
    """A segment as events: per span its run up to the span's newest observation (a command
    at ``t`` applies from ``t + delay``), the span newest first, then the rest of the
    commands, each run with its newest command's arrival; with how many odometry events were
    merged into an earlier one (none when a run had to be cut at a sighting taken during it)."""
    out: list[Queued] = []
    robot, cmds, arr, after_loss = seg.robot, seg.commands, seg.arrivals, seg.after_loss
    k = 0
    obs = sorted(seg.observations, key=lambda q: q[0].t)
    for span in _spans(obs, tolerance):
        j = k
        while j < len(cmds) and cmds[j][0] + delay <= span[0][0].t:
            j += 1
        if j > k:
            out.append((OdometryRun(robot, tuple(cmds[k:j]), after_loss), max(arr[k:j])))
            after_loss, k = False, j
        out.extend(span)
    if k < len(cmds):
        out.append((OdometryRun(robot, tuple(cmds[k:]), after_loss), max(arr[k:])))
    runs = sum(1 for ev, _ in out if isinstance(ev, OdometryRun))
    return out, max(seg.odometry - runs, 0)  # (a message's run cut at a sighting: one more)


def newest_first(
    events: list[Queued], tolerance: float, delay: float = 0.0
) -> tuple[list[Queued], int]:
    """Each robot's odometry merged across its own observations (module docstring), at the
    place of the robot's first such event; ``tolerance`` the late tolerance (s), ``delay``
    the command delay (s). Returns the events and how many odometry events were merged into
    an earlier one."""
    slots: list[Queued | _Segment] = []
    open_: dict[int, _Segment] = {}  # robot -> its segment being gathered
    for ev, arrival in events:
        rid = ev.robot
        seg = open_.get(rid)
        after_loss = isinstance(ev, Odometry | OdometryRun) and ev.after_loss
        if _starts_run(ev) and (seg is None or after_loss):
            seg = open_[rid] = _Segment(rid, after_loss)
            slots.append(seg)
        elif seg is None or not (_starts_run(ev) or _movable(ev)):
            if not _movable(ev):  # a hello, a sighting of a robot, a frame after a loss
                open_.pop(rid, None)
            slots.append((ev, arrival))  # (a movable one before any command stays too)
            continue
        if _starts_run(ev):
            cmds = commands_of(ev)
            seg.commands.extend(cmds)
            seg.arrivals.extend([arrival] * len(cmds))
            seg.odometry += 1
        else:
            seg.observations.append((ev, arrival))
    out: list[Queued] = []
    merged = 0
    for slot in slots:
        if not isinstance(slot, _Segment):
            out.append(slot)
            continue
        evs, m = _expand(slot, tolerance, delay)
        out.extend(evs)
        merged += m
    return out, merged


def placed_late(events: list[Queued], delay: float) -> set[int]:
    """The observations (``id``) after a command of their robot later than themselves (in
    queue order; ``delay`` the command delay, s)."""
    newest: dict[int, float] = {}  # robot -> its newest command so far (s, delay included)
    late = set()
    for ev, _ in events:
        if isinstance(ev, Odometry | OdometryRun):
            newest[ev.robot] = max(newest.get(ev.robot, -math.inf), ev.t + delay)
        elif isinstance(ev, Observations | Ranges) and ev.t < newest.get(ev.robot, -math.inf):
            late.add(id(ev))
    return late
