"""Turn a world's event stream into the radio messages robot firmware would send (SPEC.md).

Odometry is batched (up to :data:`ODOM_BATCH` samples or :data:`ODOM_BATCH_SPAN_S` of time) and a
robot's pending odometry is always sent before its next observation message, as firmware does.
Robot clocks count milliseconds from ``epoch`` (the world's start).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from gateway.estimator import events as ev
from gateway.worlds.ranges import range_batches
from protocol.robot import (
    MAX_OBSERVATIONS,
    Hello,
    Observation,
    Observations,
    Odometry,
    OdomSample,
    Ranges,
    RobotMessage,
    Status,
    SubjectKind,
    encode_message,
)

ODOM_BATCH = 10
ODOM_BATCH_SPAN_S = 0.15
STATUS_PERIOD_S = 10.0
FIRMWARE_VERSION = 0x0100


@dataclass(frozen=True, slots=True)
class Packet:
    """A robot message leaving robot ``robot`` at world time ``t`` (s)."""

    t: float
    robot: int
    payload: bytes
    message: RobotMessage


def robot_packets(
    events: Iterable[ev.Odometry | ev.Observations | ev.Ranges],
    initial: dict[int, tuple[float, np.ndarray]],
    robots: set[int],
    epoch: float,
    max_range_m: float = 30.0,
    odom_rate_hz: int = 67,
    start_poses: bool = True,
    batch_span_s: float = ODOM_BATCH_SPAN_S,
) -> Iterator[Packet]:
    """Packets for ``robots``; ``start_poses`` False: hellos carry none (no motion capture);
    ``batch_span_s``: the firmware's batch timer (s), the longest a sample waits for its
    message."""
    seq = {r: 0 for r in robots}
    pending: dict[int, list[ev.Odometry]] = {r: [] for r in robots}
    next_status = {r: epoch for r in robots}

    def next_seq(r: int) -> int:
        s = seq[r]
        seq[r] = (s + 1) & 0xFFFF
        return s

    def packet(t: float, r: int, msg: RobotMessage) -> Packet:
        return Packet(t, r, encode_message(msg), msg)

    def flush(r: int, at: float | None = None) -> Iterator[Packet]:
        batch = pending[r]
        if not batch:
            return
        t0 = batch[0].t
        samples = [OdomSample(dt=round(e.t - t0, 3), v=e.v, w=e.w) for e in batch]
        msg = Odometry(robot_id=r, seq=next_seq(r), t=round(t0 - epoch, 3), samples=samples)
        pending[r] = []
        yield packet(batch[-1].t if at is None else at, r, msg)

    hellos = []
    for r in sorted(robots):
        t0, pose = initial[r]
        t_send = max(t0, epoch)  # firmware stamps a message with its send time
        yaw = float((pose[2] + np.pi) % (2 * np.pi) - np.pi)
        hellos.append(
            packet(
                t_send,
                r,
                Hello(
                    robot_id=r,
                    seq=next_seq(r),
                    t=round(t_send - epoch, 3),
                    fw_version=FIRMWARE_VERSION,
                    max_range_m=max_range_m,
                    fov_rad=6.283,
                    odom_rate_hz=odom_rate_hz,
                    start_pose=(float(pose[0]), float(pose[1]), yaw) if start_poses else None,
                ),
            )
        )
    hellos.sort(key=lambda p: p.t)
    timers: list[tuple[float, int]] = []
    events = list(events)
    pending_hellos = list(hellos)
    for e in events:
        while pending_hellos and pending_hellos[0].t <= e.t:
            yield pending_hellos.pop(0)
        # The firmware's batch timer: never hold samples past the span (the robots with
        # pending samples, oldest first, in a heap of (first sample time, robot)).
        while timers and e.t - timers[0][0] > batch_span_s:
            t_first, r = heapq.heappop(timers)
            if pending[r] and pending[r][0].t == t_first:
                yield from flush(r, at=t_first + batch_span_s)
        r = e.robot
        if r not in robots:
            continue
        if e.t >= next_status[r]:
            next_status[r] = e.t + STATUS_PERIOD_S
            yield packet(
                e.t,
                r,
                Status(
                    robot_id=r,
                    seq=next_seq(r),
                    t=round(e.t - epoch, 3),
                    battery_mv=14400,
                    error_flags=0,
                    odom_dropped=0,
                    tx_retries=0,
                ),
            )
        match e:
            case ev.Odometry():
                batch = pending[r]
                if batch and (
                    len(batch) >= ODOM_BATCH
                    or e.t - batch[0].t > batch_span_s
                    or e.t - batch[0].t > 65.0
                ):
                    yield from flush(r)
                if not pending[r]:
                    heapq.heappush(timers, (e.t, r))
                pending[r].append(e)
            case ev.Observations():
                yield from flush(r)
                items = [
                    Observation(
                        subject=o.subject,
                        kind=SubjectKind.ROBOT if o.is_robot else SubjectKind.LANDMARK,
                        range=min(o.range, 65.0),
                        bearing=float(np.clip(o.bearing, -3.142, 3.142)),
                    )
                    for o in e.items
                    if 0 <= o.subject <= 255
                ]
                for c in range(0, len(items), MAX_OBSERVATIONS):
                    yield packet(
                        e.t,
                        r,
                        Observations(
                            robot_id=r,
                            seq=next_seq(r),
                            t=round(e.t - epoch, 3),
                            items=items[c : c + MAX_OBSERVATIONS],
                        ),
                    )
            case ev.Ranges():  # a range-only sensor frame (UWB, RSSI)
                yield from flush(r)
                for batch in range_batches(e.items):
                    msg = Ranges(robot_id=r, seq=next_seq(r), t=round(e.t - epoch, 3), items=batch)
                    yield packet(e.t, r, msg)
    yield from pending_hellos
    for r in sorted(robots):
        yield from flush(r)
