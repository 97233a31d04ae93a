"""Watch policy and pacing, written once for every streaming output (socket clients, the web
map's WebSockets, the MQTT bridge).

A ``WatchPolicy`` says what a subscriber wants (robots, event kinds, a pose rate in Hz per
robot). An ``OutboundQueue`` holds what is waiting for one slow subscriber, bounded: the latest
``POSE`` per robot replaces an unsent older one (latest wins), a pose is held back until its
robot's ``1/rate`` gap has passed, and other objects drop oldest-first past ``limit``. Drops are
counted. Times are monotonic seconds supplied by the caller; no I/O.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

from gateway.api.schema import watch_object

EVENT_KINDS = ("pose", "link")  # the default stream
OPTIONAL_EVENT_KINDS = ("zone",)  # asked for by name: "events": ["pose", "link", "zone"]
MAX_RATE_HZ = 1000.0


@dataclass
class WatchPolicy:
    enable: bool = False
    robots: set[int] | None = None  # None: every robot
    rate_hz: float = 10.0
    events: list[str] = field(default_factory=lambda: list(EVENT_KINDS))

    @classmethod
    def from_request(cls, req: dict[str, Any], default_rate_hz: float) -> WatchPolicy:
        """Parse a ``WATCH`` request; ``ValueError`` says what is wrong."""
        enable = bool(req.get("enable", True))
        robots = req.get("robots")
        if robots is not None and not isinstance(robots, list):
            raise ValueError("robots must be a list of robot ids")
        try:
            ids = {int(r) for r in robots} if robots else None
        except (TypeError, ValueError, OverflowError):
            raise ValueError("robots must be a list of robot ids") from None
        rate = float(req.get("rate", default_rate_hz))
        if not 0 < rate <= MAX_RATE_HZ:
            raise ValueError("rate must be in (0, 1000] Hz")
        events = req.get("events", list(EVENT_KINDS))
        if not isinstance(events, list):
            raise ValueError('events must be a list, e.g. ["pose", "link"]')
        return cls(enable, ids, rate, list(events))

    @property
    def min_gap_s(self) -> float:
        return 1.0 / self.rate_hz

    def echo(self) -> dict[str, Any]:
        return watch_object(self.enable, self.rate_hz, self.events, self.robots)

    def wants(self, obj: dict[str, Any]) -> bool:
        """Whether a streamed object (POSE, LINK, DEVICE) is for this subscriber."""
        if not self.enable:
            return False
        rid = obj.get("robot")
        if self.robots is not None and rid is not None and rid not in self.robots:
            return False
        if obj.get("class") == "POSE":
            return "pose" in self.events
        if obj.get("class") == "ZONE":
            return "zone" in self.events
        return "link" in self.events


class OutboundQueue:
    def __init__(self, limit: int, min_gap_s: float = 0.1) -> None:
        self.limit = limit
        self.min_gap_s = min_gap_s
        self.poses: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.other: deque[dict[str, Any]] = deque()
        self.last_sent: dict[int, float] = {}
        self.dropped = 0

    def _due(self, rid: int, now: float) -> bool:
        return now - self.last_sent.get(rid, -math.inf) >= self.min_gap_s

    def put(self, obj: dict[str, Any], now: float | None = None) -> None:
        """Queue ``obj``. A ``POSE`` offered at ``now`` before its robot is due replaces the
        held one silently (pacing); one that is due replaces an unsent one as a drop."""
        if obj.get("class") == "POSE":
            rid = obj["robot"]
            if now is not None and not self._due(rid, now):
                self.poses[rid] = obj  # keep the newest; sent when due
                return
            if rid in self.poses:
                self.dropped += 1  # superseded by a newer pose: latest wins
            self.poses[rid] = obj
            self.poses.move_to_end(rid)
            return
        if len(self.other) >= self.limit:
            self.other.popleft()
            self.dropped += 1
        self.other.append(obj)

    def take(self, now: float) -> tuple[list[dict[str, Any]], float | None]:
        """What to send now (other objects first, then the due poses), and in how many seconds
        the first held pose becomes due (None: nothing held)."""
        out = list(self.other)
        self.other.clear()
        for rid in [r for r in self.poses if self._due(r, now)]:
            out.append(self.poses.pop(rid))
            self.last_sent[rid] = now
        wake = None
        if self.poses:
            nxt = min(self.last_sent.get(r, now) + self.min_gap_s for r in self.poses)
            wake = max(0.0, nxt - now)
        return out, wake

    def __len__(self) -> int:
        return len(self.other) + len(self.poses)


class Subscription:
    """One streaming subscriber: its policy and its outbound queue."""

    def __init__(self, limit: int, default_rate_hz: float) -> None:
        self.policy = WatchPolicy(rate_hz=default_rate_hz)
        self.queue = OutboundQueue(limit, self.policy.min_gap_s)

    def set_policy(self, policy: WatchPolicy) -> None:
        self.policy = policy
        self.queue.min_gap_s = policy.min_gap_s

    def offer(self, objs: list[dict[str, Any]], now: float) -> bool:
        """Queue what this subscriber wants of a broadcast; True when anything was queued."""
        queued = False
        for o in objs:
            if self.policy.wants(o):
                self.queue.put(o, now)
                queued = True
        return queued
