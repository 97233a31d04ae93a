"""Turn a world's event stream into the radio messages robot firmware would send (SPEC.md).

Odometry is batched (up to :data:`ODOM_BATCH` samples or :data:`ODOM_BATCH_SPAN_S` of time; a full
batch goes with the sample that filled it, as ``firmware_spec/c/example_node.c`` sends it) and a
robot's pending odometry is always sent before its next observation message, as firmware does.
Robot clocks count milliseconds from ``epoch`` (the world's start).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from gateway.estimator import events as ev
from gateway.estimator.models import wrap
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
MAX_BATCH_AGE_S = 65.0  # a sample's dt on the wire fits 65 s
MAX_WIRE_RANGE_M = 65.0  # an observation's range on the wire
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
    fw = _Firmware(robots, epoch, batch_span_s)
    hellos = sorted(
        (fw.hello(r, initial[r], max_range_m, odom_rate_hz, start_poses) for r in sorted(robots)),
        key=lambda p: p.t,
    )
    for e in list(events):
        while hellos and hellos[0].t <= e.t:
            yield hellos.pop(0)
        yield from fw.timers_due(e.t)
        r = e.robot
        if r not in robots:
            continue
        if e.t >= fw.next_status[r]:
            yield fw.status(r, e.t)
        match e:
            case ev.Odometry():
                yield from fw.odometry(e)
            case ev.Observations():
                yield from fw.flush(r)
                yield from fw.observations(e)
            case ev.Ranges():  # a range-only sensor frame (UWB, RSSI)
                yield from fw.flush(r)
                for batch in range_batches(e.items):
                    msg = Ranges(robot_id=r, seq=fw.next_seq(r), t=fw.stamp(e.t), items=batch)
                    yield _packet(e.t, r, msg)
    yield from hellos
    for r in sorted(robots):
        yield from fw.flush(r)


def _packet(t: float, r: int, msg: RobotMessage) -> Packet:
    return Packet(t, r, encode_message(msg), msg)


class _Firmware:
    """Each robot's firmware message state: sequence numbers, pending odometry samples and
    its batch timer, the status period."""

    def __init__(self, robots: set[int], epoch: float, batch_span_s: float) -> None:
        self.epoch, self.batch_span_s = epoch, batch_span_s
        self.seq = {r: 0 for r in robots}
        self.pending: dict[int, list[ev.Odometry]] = {r: [] for r in robots}
        self.next_status = {r: epoch for r in robots}
        # The robots with pending samples, oldest first: (first sample time, robot).
        self.timers: list[tuple[float, int]] = []

    def next_seq(self, r: int) -> int:
        s = self.seq[r]
        self.seq[r] = (s + 1) & 0xFFFF
        return s

    def stamp(self, t: float) -> float:
        """A message's time on the robot's clock (s since the epoch, ms resolution)."""
        return round(t - self.epoch, 3)

    def hello(
        self,
        r: int,
        start: tuple[float, np.ndarray],
        max_range_m: float,
        odom_rate_hz: int,
        start_poses: bool,
    ) -> Packet:
        t0, pose = start
        t_send = max(t0, self.epoch)  # firmware stamps a message with its send time
        yaw = float(wrap(pose[2]))
        return _packet(
            t_send,
            r,
            Hello(
                robot_id=r,
                seq=self.next_seq(r),
                t=self.stamp(t_send),
                fw_version=FIRMWARE_VERSION,
                max_range_m=max_range_m,
                fov_rad=6.283,
                odom_rate_hz=odom_rate_hz,
                start_pose=(float(pose[0]), float(pose[1]), yaw) if start_poses else None,
            ),
        )

    def status(self, r: int, t: float) -> Packet:
        self.next_status[r] = t + STATUS_PERIOD_S
        msg = Status(
            robot_id=r,
            seq=self.next_seq(r),
            t=self.stamp(t),
            battery_mv=14400,
            error_flags=0,
            odom_dropped=0,
            tx_retries=0,
        )
        return _packet(t, r, msg)

    def timers_due(self, t: float) -> Iterator[Packet]:
        """The batch timer: never hold samples past the span."""
        while self.timers and t - self.timers[0][0] > self.batch_span_s:
            t_first, r = heapq.heappop(self.timers)
            if self.pending[r] and self.pending[r][0].t == t_first:
                yield from self.flush(r, at=t_first + self.batch_span_s)

    def flush(self, r: int, at: float | None = None) -> Iterator[Packet]:
        """Robot ``r``'s pending samples as one odometry message (sent at ``at``, else at the
        newest sample's time)."""
        batch = self.pending[r]
        if not batch:
            return
        t0 = batch[0].t
        samples = [OdomSample(dt=round(e.t - t0, 3), v=e.v, w=e.w) for e in batch]
        msg = Odometry(robot_id=r, seq=self.next_seq(r), t=self.stamp(t0), samples=samples)
        self.pending[r] = []
        yield _packet(batch[-1].t if at is None else at, r, msg)

    def odometry(self, e: ev.Odometry) -> Iterator[Packet]:
        r, batch = e.robot, self.pending[e.robot]
        if batch and (e.t - batch[0].t > self.batch_span_s or e.t - batch[0].t > MAX_BATCH_AGE_S):
            yield from self.flush(r)  # this sample would stretch the batch past its span
        if not self.pending[r]:
            heapq.heappush(self.timers, (e.t, r))
        self.pending[r].append(e)
        if len(self.pending[r]) >= ODOM_BATCH:  # full: sent with the sample that filled it
            yield from self.flush(r)

    def observations(self, e: ev.Observations) -> Iterator[Packet]:
        r = e.robot
        items = [
            Observation(
                subject=o.subject,
                kind=SubjectKind.ROBOT if o.is_robot else SubjectKind.LANDMARK,
                range=min(o.range, MAX_WIRE_RANGE_M),
                bearing=float(np.clip(o.bearing, -3.142, 3.142)),
            )
            for o in e.items
            if 0 <= o.subject <= 255
        ]
        for c in range(0, len(items), MAX_OBSERVATIONS):
            msg = Observations(
                robot_id=r,
                seq=self.next_seq(r),
                t=self.stamp(e.t),
                items=items[c : c + MAX_OBSERVATIONS],
            )
            yield _packet(e.t, r, msg)
