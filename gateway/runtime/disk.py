"""Write health of the state directory (the journal, the snapshot): each writer is ``ok`` or
``failing``. A change of state is logged once (``state_write_failed`` with the error, then
``state_write_resumed`` with how long and how much was lost), every failure is counted, and
``report()`` is what STATUS and metrics show. No I/O here; the writers report to it.
"""

from __future__ import annotations

import time
from typing import Any

import structlog

from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.state")

WRITERS = ("journal", "snapshot")


class StateHealth:
    def __init__(self, clock: Any = time.monotonic) -> None:
        self.clock = clock
        self.failing_since: dict[str, float] = {}
        self.last_error: dict[str, str] = {}
        self.counters = {w: Counters(("write_errors", "dropped_bytes", "outages")) for w in WRITERS}

    def failed(self, writer: str, exc: OSError, path: str, dropped_bytes: int = 0) -> None:
        """A write of ``writer`` failed; ``dropped_bytes`` of data were lost with it."""
        c = self.counters[writer]
        c["write_errors"] += 1
        c["dropped_bytes"] += dropped_bytes
        if writer not in self.failing_since:
            self.failing_since[writer] = self.clock()
            c["outages"] += 1
            log.warning("state_write_failed", file=writer, path=path, error=str(exc))
        self.last_error[writer] = str(exc)

    def dropped(self, writer: str, n_bytes: int) -> None:
        """Data not written because ``writer`` is suspended."""
        self.counters[writer]["dropped_bytes"] += n_bytes

    def ok(self, writer: str, path: str) -> None:
        """A write of ``writer`` succeeded."""
        since = self.failing_since.pop(writer, None)
        if since is not None:
            log.info(
                "state_write_resumed",
                file=writer,
                path=path,
                failed_for_s=round(self.clock() - since, 1),
                dropped_bytes=self.counters[writer]["dropped_bytes"],
            )

    def failing(self, writer: str) -> bool:
        return writer in self.failing_since

    def report(self) -> dict[str, Any]:
        return {
            w: {
                "state": "failing" if w in self.failing_since else "ok",
                **self.counters[w],
                **({"error": self.last_error[w]} if w in self.failing_since else {}),
            }
            for w in WRITERS
        }
