"""The gateway's range limits (SPEC.md section 5): what a decoded ranges message must satisfy
before its readings reach the estimator. Sans-I/O: a message and what the gateway knows in, an
error naming the item's field (or None) out.

The codec already refuses what cannot be encoded (a negative range, a missing value, an
unknown quality kind); these rules need gateway state: the robot's announced sensor range (its
hello), the surveyed map, and the robot's own id.
"""

from __future__ import annotations

from dataclasses import dataclass

from gateway.estimator.events import RangeReading
from protocol.robot import Ranges, RobotMessageError, SubjectKind


@dataclass(frozen=True, slots=True)
class RangeLimits:
    """``max_range_m``: a cap for every robot (m; None: only the announced ranges apply; the
    daemon's is ``[estimator.filter.range_sensor] max_range_m``). ``anchors``: the surveyed
    map's landmark ids; None (no map, range-only SLAM, or ``range_sensor.unsurveyed = "map"``)
    accepts any anchor id, an anchor heard first being a new landmark."""

    max_range_m: float | None = None
    anchors: frozenset[int] | None = None

    def check(self, msg: Ranges, announced_max_m: float | None) -> RobotMessageError | None:
        """The first item that cannot be a measurement, in item order; ``announced_max_m`` is
        the robot's hello ``max_range`` (m; None or 0: not announced)."""
        for i, item in enumerate(msg.items):
            if announced_max_m and item.range > announced_max_m:
                return RobotMessageError(
                    f"items[{i}].range_mm",
                    f"beyond the sensor's max range: {item.range} m > {announced_max_m} m "
                    "announced in the robot's hello",
                )
            if self.max_range_m is not None and item.range > self.max_range_m:
                return RobotMessageError(
                    f"items[{i}].range_mm",
                    f"absurd range: {item.range} m > the range sensor's max_range_m "
                    f"{self.max_range_m} m",
                )
            if item.kind == SubjectKind.LANDMARK:
                if self.anchors is not None and item.subject not in self.anchors:
                    return RobotMessageError(
                        f"items[{i}].subject_id",
                        f"unknown anchor {item.subject}: not in the surveyed map",
                    )
            elif item.subject == msg.robot_id:
                return RobotMessageError(
                    f"items[{i}].subject_id", f"range to itself (robot {item.subject})"
                )
        return None


def readings(msg: Ranges) -> tuple[RangeReading, ...]:
    """A ranges message's items as the estimator's readings (m, dBm; None: not reported)."""
    return tuple(
        RangeReading(o.subject, o.kind == SubjectKind.ROBOT, o.range, o.sigma, o.rssi)
        for o in msg.items
    )
