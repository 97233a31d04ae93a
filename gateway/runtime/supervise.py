"""Output tasks that restart themselves: a task that ends with an exception is logged (with its
traceback in the JSON log), counted and started again after a capped backoff. Cancellation
(the daemon stopping) or a clean return ends it."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import structlog

from gateway.core.backoff import Backoff
from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.daemon")

RESTART_MIN_S = 0.5
RESTART_MAX_S = 30.0


class Supervisor:
    """``restarts[name]`` counts the failures of each supervised task."""

    def __init__(self, min_s: float = RESTART_MIN_S, max_s: float = RESTART_MAX_S) -> None:
        self.restarts = Counters()
        self.min_s, self.max_s = min_s, max_s

    async def run(self, name: str, start: Callable[[], Awaitable[None]]) -> None:
        """Run ``start()`` until it returns or is cancelled; an exception restarts it."""
        backoff = Backoff(self.min_s, self.max_s, jitter=0.1)
        while True:
            began = time.monotonic()
            try:
                await start()
                return  # a clean end (the output stopped itself)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("output_task_failed", task=name, restarting=True, unlimited=True)
            self.restarts[name] += 1
            if time.monotonic() - began > self.max_s:
                backoff.reset()  # it ran well for a while: restart quickly
            await asyncio.sleep(backoff.next())
