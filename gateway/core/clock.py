"""Mapping a robot's clock to fleet time (the estimator's time axis, seconds).

Robot clocks count milliseconds (u32, wrapping after 49.7 days) from the robot's boot. Fleet
time is gateway monotonic time multiplied by ``scale`` (1 live; the replay speed when a capture
is replayed faster than real time). For each robot, ``offset = min(arrival - t_robot)`` over
its messages: the message that travelled fastest bounds the offset best (radio latency is
positive and mostly small). A message's newest content counts, not only its header time: an
odometry message is sent after its last sample was taken, so ``arrival - (t_robot + span)``
bounds the offset too (``span_s``, taken only up to :data:`MAX_SPAN_S`). Without that, the fleet's
first messages queued on a saturated UART leave offsets too large for seconds, and the
robots' samples are stamped after they arrived. The AF TimeStamp (320 us ticks) is the
radio's clock, not the robot's, and is not used for this. A robot clock that jumps back by more than
``CLOCK_STEP_S`` was stepped (or, past ``REBOOT_JUMP_S``, the robot rebooted): its offset is
learned again, so its events are not all 'late' by the size of the step. A clock going back
is a wrap only when the arrival times say so; a reboot restarts the unwrapping from 0.
"""

from __future__ import annotations

from dataclasses import dataclass

WRAP_S = 2**32 / 1000.0
REBOOT_JUMP_S = 5.0
# Radio reordering moves a robot's messages by well under a second; a robot clock going back
# by more than this was stepped, and its offset is learnt again (kept, it would make every
# event late by the step).
CLOCK_STEP_S = 1.5
# A clock going back is a wrap of the counter only if going forward across the wrap matches the
# arrival times this closely (s); otherwise it restarted (a reboot after > 24.8 days up looks
# like a wrap by its values alone).
WRAP_MATCH_S = 30.0
# The most a message's content (its newest sample) may bound the offset beyond its header time
# (the firmware's batch span); a sample offset beyond it (SPEC allows 65.535 s) is not counted,
# so a robot claiming one does not shift its clock.
MAX_SPAN_S = 1.0


@dataclass
class ClockMap:
    offset: float | None = None
    last_raw: float = 0.0
    last_arrival: float = 0.0
    wraps: int = 0
    reboots: int = 0
    steps: int = 0

    def _wrapped(self, t_robot: float, arrival: float) -> bool:
        """Whether a clock that went back is the counter wrapping: the way forward across
        the wrap matches the time that passed between the two arrivals."""
        forward = WRAP_S - self.last_raw + t_robot
        return abs(forward - (arrival - self.last_arrival)) <= WRAP_MATCH_S

    def to_fleet(self, t_robot: float, arrival: float, span_s: float = 0.0) -> float:
        """Fleet time of robot time ``t_robot`` (s), given the fleet time of arrival and how far
        after ``t_robot`` the message's newest content was taken (``span_s``: an odometry
        message's last sample offset). A clock that restarted (a reboot) or was stepped is
        learned again; after a reboot the robot's clock counts from its new boot (``wraps``
        from 0, ``reboots`` counts them)."""
        if self.offset is not None and t_robot < self.last_raw - CLOCK_STEP_S:
            if self._wrapped(t_robot, arrival):
                self.wraps += 1
            else:
                if t_robot < self.last_raw - REBOOT_JUMP_S:
                    self.reboots += 1
                    self.wraps = 0
                else:
                    self.steps += 1
                self.offset = None
        self.last_raw, self.last_arrival = t_robot, arrival
        t = t_robot + self.wraps * WRAP_S
        candidate = arrival - t - (span_s if 0.0 < span_s <= MAX_SPAN_S else 0.0)
        if self.offset is None or candidate < self.offset:
            self.offset = candidate
        return t + self.offset
