"""The reorder and duplicate buffer in front of the estimator (pure: events in, events out).

Events are held for ``window_s`` seconds and released in time order (ties: the lower
``priority``, then arrival order). An exact duplicate (same event class, robot and
bit-identical time ``t``) among the last :data:`DUPLICATE_MEMORY` events is dropped.

An event's *due* time is its time ``t``, or its arrival (the gateway's clock, the same time
axis, when the caller gives it) plus ``lead_s`` if that is earlier: an event stamped later (a
robot's clock offset learned from a delayed first message puts its events in the future) is
held the window from then, not from the time it claims, and does not move the horizon past
what has arrived. ``lead_s`` is how far ahead of its arrival an event is rightly timed (a
command delay); one lead for every kind of event keeps each robot's events in time order.
Events are ordered by due time, then time; the horizon is the newest due time pushed minus the
window.

An event that ``parts`` splits (a run of commands) is released in as few pieces as order
allows: the leading parts that are due and come before every other held event in one piece
(``split``), the rest held again, so events timed between its parts are released between them.
Its newest part moves the horizon, as if its parts were pushed one by one.

The horizon also moves with a clock (``advance``): a caller that knows every event due before
some time has been pushed (the gateway's clock, once the radio's input is read up to it)
releases what is due a window before then, so the newest event is released at its due time
plus the window even when no later event arrives to push the horizon past it.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Callable, Sequence
from typing import Generic, Protocol, TypeVar

DUPLICATE_MEMORY = 4096  # recent event keys remembered for duplicate detection


class Timed(Protocol):
    @property
    def t(self) -> float: ...
    @property
    def robot(self) -> int: ...


E = TypeVar("E", bound=Timed)
# (due s, t s, priority, arrival order, arrival s (inf: none given), event)
Entry = tuple[float, float, int, int, float, E]


def _due(t: float, latest: float) -> float:
    """An event's due time: its time ``t``, or ``latest`` (its arrival plus the lead) if
    earlier."""
    return t if t <= latest else latest


class ReorderBuffer(Generic[E]):
    """``push(event, arrival) -> released events`` (None: a duplicate, dropped); ``flush()``
    releases everything held. ``priority(event)`` orders events of equal time; ``parts(event)``
    gives the times of a splittable event's parts still to release (None: not splittable) and
    ``split(event, n)`` its first ``n`` of them and the rest (None: nothing left)."""

    def __init__(
        self,
        window_s: float,
        priority: Callable[[E], int],
        split: Callable[[E, int], tuple[E, E | None]] | None = None,
        parts: Callable[[E], Sequence[float] | None] | None = None,
        lead_s: float = 0.0,
    ) -> None:
        self.window = window_s
        self.priority = priority
        self.split = split
        self.parts = parts if split is not None else None
        self.lead = lead_s
        self.releasing_until = -math.inf  # s: events due up to this time have been released
        self._heap: list[Entry[E]] = []
        self._seq = 0
        self._newest = -math.inf
        self._recent: deque[tuple[type, int, float]] = deque(maxlen=DUPLICATE_MEMORY)
        self._recent_set: set[tuple[type, int, float]] = set()

    def push(self, event: E, arrival: float | None = None) -> list[E] | None:
        """Take ``event``, which arrived at ``arrival`` (s, the events' time axis; None: at its
        own time, as a recorded data set's events do); return what is released now."""
        t = event.t
        key = (type(event), event.robot, t)
        if key in self._recent_set:
            return None
        if len(self._recent) == DUPLICATE_MEMORY:
            self._recent_set.discard(self._recent[0])
        self._recent.append(key)
        self._recent_set.add(key)
        arr = math.inf if arrival is None else arrival + self.lead
        due = _due(t, arr)
        heap = self._heap
        times = self.parts(event) if self.parts is not None else None
        if not heap and self.window == 0 and due >= self._newest and self._whole(times):
            self._newest = self.releasing_until = due  # in order and nothing held: released now
            return [event]
        self._queue(event, arr)
        if times:  # the horizon counts a splittable event's newest part, as if pushed one by one
            due = _due(times[-1], arr)
        return self.advance(due)

    def advance(self, now: float) -> list[E]:
        """Move the horizon to ``now`` (s, the events' time axis; never back) and return what
        is due by ``now - window``: ``push`` does so with each event's due time, a clock with
        a time before which every event due has been pushed."""
        if now > self._newest:
            self._newest = now
        if self._heap and self._heap[0][0] <= self._newest - self.window:
            return self._release(self._newest - self.window)
        return []

    def next_release(self) -> float:
        """The clock time (s, the events' time axis) at which ``advance`` releases the oldest
        held event (inf: none held)."""
        return self._heap[0][0] + self.window if self._heap else math.inf

    def flush(self) -> list[E]:
        return self._release(math.inf)

    def oldest_held_time(self) -> float:
        """Due time (s) of the oldest event still held (inf: none): every event pushed with an
        earlier due time has been released."""
        return self._heap[0][0] if self._heap else math.inf

    @staticmethod
    def _whole(times: Sequence[float] | None) -> bool:
        """Whether an event whose parts are at ``times`` (None: not splittable) goes whole."""
        return times is None or len(times) <= 1

    def _queue(self, event: E, arrival: float) -> None:
        """Hold ``event``; ``arrival`` (s) the latest it may be due (inf: its own time)."""
        self._seq += 1
        t = event.t
        entry = (_due(t, arrival), t, self.priority(event), self._seq, arrival, event)
        heapq.heappush(self._heap, entry)

    def _release(self, until: float) -> list[E]:
        heap, out = self._heap, []
        self.releasing_until = until
        while heap and heap[0][0] <= until:
            entry = heapq.heappop(heap)
            event = entry[5]
            times = self.parts(event) if self.parts is not None else None
            if self._whole(times):
                out.append(event)
                continue
            n = self._releasable(times, entry, until)
            assert self.split is not None
            now, rest = self.split(event, n)
            out.append(now)
            if rest is not None:
                self._queue(rest, entry[4])
        return out

    def _releasable(self, times: Sequence[float], entry: Entry[E], until: float) -> int:
        """How many leading parts (at ``times``) of the popped ``entry`` go now: those due by
        ``until`` that come before the next held event (at least the first, which is due)."""
        arrival, prio = entry[4], entry[2]
        nxt = self._heap[0][:3] if self._heap else None
        n = 1
        for t in times[1:]:
            due = _due(t, arrival)
            if due > until or (nxt is not None and (due, t, prio) >= nxt):
                break
            n += 1
        return n
