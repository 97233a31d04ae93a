"""Helpers the benchmark scripts share (they run as scripts: ``bench/`` is on their path)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait(cond: Callable[[], object], timeout: float, what: str = "condition") -> None:
    """Poll ``cond`` every 0.05 s until it is true; a socket not there yet (OSError) or a
    reply not whole yet (ValueError) counts as false. TimeoutError after ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if cond():
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise TimeoutError(what)
