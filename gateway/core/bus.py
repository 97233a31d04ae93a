"""The state bus: every change a client can see is published here once, as a typed event, and
every output (the socket server, the MQTT bridge, the web map, metrics) subscribes to it.

No I/O and no threads: ``publish`` calls the subscribers in order on the caller's thread (the
daemon's event loop; the estimator worker hands its events over with
``loop.call_soon_threadsafe``). A subscriber that raises is logged and counted, and the others
still get the event: one broken output cannot stop the rest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.bus")


@dataclass(frozen=True, slots=True, kw_only=True)
class PosesEstimated:
    """New pose estimates: ``POSE`` objects (``gateway.api.schema.pose_object``)."""

    poses: tuple[dict[str, Any], ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotJoined:
    """A robot id was heard for the first time since the daemon started."""

    robot: int


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotLeft:
    """ZDO_LEAVE_IND / +LEAVE: the radio ``nwk`` left the network (robot id if known)."""

    nwk: int
    robot: int | None
    rejoin: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class InvalidMessage:
    """A robot message failed validation (SPEC.md): the first field that failed."""

    nwk: int
    robot: int | None
    field: str
    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotSighted:
    """Robot ``robot`` saw the robots ``seen`` in one sensor frame (range/bearing)."""

    robot: int
    seen: tuple[int, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class CoordinatorReset:
    """The coordinator reported a reset (SYS_RESET_IND, +BOOT)."""

    reason: Any


@dataclass(frozen=True, slots=True, kw_only=True)
class DeviceChanged:
    """The radio went up (start-up finished) or down; ``device`` is its ``DEVICE`` object."""

    up: bool
    device: dict[str, Any]


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeJoined:
    """A node joined or rejoined the network (ZDO_TC_DEV_IND / END_DEVICE_ANNCE)."""

    nwk: int
    ieee: str


@dataclass(frozen=True, slots=True, kw_only=True)
class MessageRejected:
    """A message for ``robot`` came from a node that is not the one bound to it."""

    robot: int
    nwk: int
    ieee: str | None
    bound_to: str | None


@dataclass(frozen=True, slots=True, kw_only=True)
class ZoneCrossed:
    """A robot ``entered`` or ``left`` a zone (``gateway.site.tracker.ZoneEvent``): ``time``
    the crossing (fleet s), ``decided`` when the dwell passed, ``probability`` of inside;
    ``reason`` None for a crossing, else why the robot was forgotten (offline, ...)."""

    robot: int
    zone: str
    kind: str
    time: float
    decided: float
    probability: float
    robot_time: float | None = None
    reason: str | None = None


Event = (
    PosesEstimated
    | RobotJoined
    | RobotLeft
    | InvalidMessage
    | RobotSighted
    | CoordinatorReset
    | DeviceChanged
    | NodeJoined
    | MessageRejected
    | ZoneCrossed
)
Subscriber = Callable[[Any], None]


class StateBus:
    def __init__(self) -> None:
        self._subs: list[tuple[str, Subscriber, tuple[type, ...]]] = []
        self.counters = Counters(["published", "subscriber_errors"])

    def subscribe(self, name: str, fn: Subscriber, *kinds: type) -> Callable[[], None]:
        """Call ``fn(event)`` for every event of ``kinds`` (all when none); returns unsubscribe."""
        entry = (name, fn, kinds)
        self._subs.append(entry)

        def unsubscribe() -> None:
            if entry in self._subs:
                self._subs.remove(entry)

        return unsubscribe

    def publish(self, event: Event) -> None:
        self.counters["published"] += 1
        for name, fn, kinds in list(self._subs):
            if kinds and not isinstance(event, kinds):
                continue
            try:
                fn(event)
            except Exception as exc:  # one broken output must not stop the others
                self.counters["subscriber_errors"] += 1
                self.counters.by("errors_by_subscriber", name)
                log.error(
                    "bus_subscriber_failed",
                    subscriber=name,
                    event=type(event).__name__,
                    error=repr(exc),
                )

    @property
    def subscribers(self) -> list[str]:
        return [n for n, _, _ in self._subs]
