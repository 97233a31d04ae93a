"""Mapping a robot's clock to fleet time (the estimator's time axis, seconds).

Robot clocks count milliseconds (u32, wrapping after 49.7 days) from the robot's boot. Fleet
time is gateway monotonic time multiplied by ``scale`` (1 live; the replay speed when a capture
is replayed faster than real time). For each robot, ``offset = min(arrival - t_robot)`` over
its messages: the message that travelled fastest bounds the offset best (radio latency is
positive and mostly small). The AF TimeStamp (320 us ticks) is the radio's clock, not the
robot's, and is not used for this. A robot clock that jumps back by more than
``CLOCK_STEP_S`` was stepped (or, past ``REBOOT_JUMP_S``, the robot rebooted): its offset is
learned again, so its events are not all 'late' by the size of the step.
"""

from __future__ import annotations

from dataclasses import dataclass

WRAP_S = 2**32 / 1000.0
REBOOT_JUMP_S = 5.0
# Radio reordering moves a robot's messages by well under a second; a robot clock going back
# by more than this was stepped. (Keeping the old offset made every event late by the step.)
CLOCK_STEP_S = 1.5


@dataclass
class ClockMap:
    offset: float | None = None
    last_raw: float = 0.0
    wraps: int = 0
    reboots: int = 0
    steps: int = 0

    def unwrap(self, t_robot: float) -> float:
        if self.offset is not None and t_robot < self.last_raw - WRAP_S / 2:
            self.wraps += 1
        self.last_raw = t_robot
        return t_robot + self.wraps * WRAP_S

    def to_fleet(self, t_robot: float, arrival: float) -> float:
        """Fleet time of robot time ``t_robot`` (s), given the fleet time of arrival."""
        prev_raw = self.last_raw
        t = self.unwrap(t_robot)
        if self.offset is not None and t_robot < prev_raw - CLOCK_STEP_S and self.wraps == 0:
            self.offset = None
            if t_robot < prev_raw - REBOOT_JUMP_S:
                self.reboots += 1
            else:
                self.steps += 1
        candidate = arrival - t
        if self.offset is None or candidate < self.offset:
            self.offset = candidate
        return t + self.offset
