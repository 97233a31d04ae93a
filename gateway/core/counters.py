"""Counters in one form: a ``collections.Counter`` of event names, every declared name present
(so a counter that never fired is reported as 0, not missing), nested groups by name.

Every component of the daemon counts into one of these; ``STATUS`` reports them as JSON objects
and the metrics exporter walks the same objects, so a counter that is counted is also shown.
"""

from __future__ import annotations

import bisect
from collections import Counter
from collections.abc import Iterable


class Counters(Counter[str]):
    """Named event counts (non-negative integers). ``c["x"] += 1``; ``c.by("field", "x")`` for
    a counter with one label (a nested ``Counters`` under ``field``)."""

    def __init__(self, names: Iterable[str] = ()) -> None:
        super().__init__({n: 0 for n in names})
        self.groups: dict[str, Counters] = {}

    def by(self, group: str, key: str, n: int = 1) -> None:
        """Count ``n`` under the labelled group ``group`` (e.g. errors by field)."""
        g = self.groups.get(group)
        if g is None:  # built once, not on every count (this runs once per radio frame)
            g = self.groups[group] = Counters()
        g[key] += n

    def group(self, group: str) -> Counters:
        return self.groups.setdefault(group, Counters())

    def to_json(self) -> dict[str, int | dict[str, int]]:
        out: dict[str, int | dict[str, int]] = dict(self)
        for g, c in self.groups.items():
            out[g] = dict(c)
        return out


LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


class Histogram:
    """Cumulative bucket counts of observations (Prometheus semantics), thread-safe enough for
    one writer: ``observe`` from the worker thread, ``snapshot`` from a scrape."""

    def __init__(self, buckets: tuple[float, ...] = LATENCY_BUCKETS_S) -> None:
        self.bounds = buckets
        self.counts = [0] * (len(buckets) + 1)  # the last is +Inf
        self.sum = 0.0

    def observe(self, value: float) -> None:
        i = bisect.bisect_left(self.bounds, value)  # the first bucket with value <= bound
        self.counts[i] += 1
        self.sum += value

    def snapshot(self) -> tuple[list[tuple[str, int]], float]:
        out, run = [], 0
        for b, n in zip((*map(str, self.bounds), "+Inf"), self.counts, strict=True):
            run += n
            out.append((b, run))
        return out, self.sum
