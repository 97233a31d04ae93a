"""Capped exponential backoff for reconnect loops (the radio's port, the MQTT broker). No I/O."""

from __future__ import annotations

import random


class Backoff:
    """Capped exponential backoff (s): ``min_s``, doubling to ``max_s``; ``reset()`` after a
    success. ``jitter`` spreads many gateways' retries (0 = none)."""

    def __init__(self, min_s: float, max_s: float, jitter: float = 0.0) -> None:
        self.min_s, self.max_s, self.jitter = min_s, max_s, jitter
        self.current = min_s

    def next(self) -> float:
        """The delay to wait now; the one after it doubles."""
        delay = self.current
        self.current = min(self.current * 2, self.max_s)
        return delay * (1 + random.uniform(-self.jitter, self.jitter)) if self.jitter else delay

    def peek(self) -> float:
        return self.current

    def reset(self) -> None:
        self.current = self.min_s
