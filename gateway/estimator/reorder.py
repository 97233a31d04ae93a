"""The reorder and duplicate buffer in front of the estimator (pure: events in, events out).

Events are held for ``window_s`` seconds of event time and released in time order (ties: the
lower ``priority``, then arrival order). An exact duplicate (same event class, robot and
bit-identical time ``t``) among the last :data:`DUPLICATE_MEMORY` events is dropped. An event
that ``split`` cuts in two (a run of commands) is released one part at a time, its rest held
again at the rest's time, so events timed between its parts are released between them.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

DUPLICATE_MEMORY = 4096  # recent event keys remembered for duplicate detection


class Timed(Protocol):
    @property
    def t(self) -> float: ...
    @property
    def robot(self) -> int: ...


E = TypeVar("E", bound=Timed)


class ReorderBuffer(Generic[E]):
    """``push(event) -> released events`` (None: a duplicate, dropped); ``flush()`` releases
    everything held. ``priority(event)`` orders events of equal time; ``split(event)`` returns
    the part to release now and the rest (None: nothing left)."""

    def __init__(
        self,
        window_s: float,
        priority: Callable[[E], int],
        split: Callable[[E], tuple[E, E | None]] | None = None,
    ) -> None:
        self.window = window_s
        self.priority = priority
        self.split = split
        self.releasing_until = -math.inf  # s: events up to this time have been released
        self._heap: list[tuple[float, int, int, E]] = []
        self._seq = 0
        self._newest = -math.inf
        self._recent: deque[tuple[type, int, float]] = deque(maxlen=DUPLICATE_MEMORY)
        self._recent_set: set[tuple[type, int, float]] = set()

    def push(self, event: E) -> list[E] | None:
        t = event.t
        key = (type(event), event.robot, t)
        if key in self._recent_set:
            return None
        if len(self._recent) == DUPLICATE_MEMORY:
            self._recent_set.discard(self._recent[0])
        self._recent.append(key)
        self._recent_set.add(key)
        heap = self._heap
        if not heap and self.window == 0 and t >= self._newest:
            self._newest = self.releasing_until = t  # in order and nothing held: released now
            return [self._split(event)]
        self._queue(event)
        if t > self._newest:
            self._newest = t
        if heap[0][0] <= self._newest - self.window:
            return self._release(self._newest - self.window)
        return []

    def flush(self) -> list[E]:
        return self._release(math.inf)

    def oldest_held_time(self) -> float:
        """Time (s) of the oldest event still held (inf: none): every event pushed with an
        earlier time has been released."""
        return self._heap[0][0] if self._heap else math.inf

    def _queue(self, event: E) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (event.t, self.priority(event), self._seq, event))

    def _split(self, event: E) -> E:
        """The part of ``event`` to release now; its rest, if any, is held again."""
        if self.split is None:
            return event
        now, rest = self.split(event)
        if rest is not None:
            self._queue(rest)
        return now

    def _release(self, until: float) -> list[E]:
        heap, out = self._heap, []
        self.releasing_until = until
        while heap and heap[0][0] <= until:
            out.append(self._split(heapq.heappop(heap)[3]))
        return out
