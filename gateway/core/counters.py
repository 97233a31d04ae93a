"""Counters in one form: a ``collections.Counter`` of event names, every declared name present
(so a counter that never fired is reported as 0, not missing), nested groups by name.

Every component of the daemon counts into one of these; ``STATUS`` reports them as JSON objects
and the metrics exporter walks the same objects, so a counter that is counted is also shown.
"""

from __future__ import annotations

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
        self.groups.setdefault(group, Counters())[key] += n

    def group(self, group: str) -> Counters:
        return self.groups.setdefault(group, Counters())

    def to_json(self) -> dict[str, int | dict[str, int]]:
        out: dict[str, int | dict[str, int]] = dict(self)
        for g, c in self.groups.items():
            out[g] = dict(c)
        return out
