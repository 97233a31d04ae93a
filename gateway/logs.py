"""structlog set-up: a human console on a TTY, JSON lines otherwise; per-component levels
(loggers are named ``zigloc.<component>``); repeats of one event rate-limited so a vanished
device cannot flood the journal ("suppressed N similar" is reported when it speaks again).
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import structlog

REPEAT_WINDOW_S = 10.0  # the same (logger, event) logs at most REPEAT_BURST times per window
REPEAT_BURST = 3


class RateLimiter:
    def __init__(self, window_s: float = REPEAT_WINDOW_S, burst: int = REPEAT_BURST) -> None:
        self.window_s, self.burst = window_s, burst
        self.state: dict[tuple[str, str], list[float]] = {}

    def __call__(self, logger: Any, method: str, event: dict[str, Any]) -> dict[str, Any]:
        if method in ("error", "critical", "exception") and event.get("unlimited"):
            return event
        key = (str(event.get("logger", "")), str(event.get("event", "")))
        now = time.monotonic()
        st = self.state.setdefault(key, [now, 0, 0])  # window start, count, suppressed
        if now - st[0] > self.window_s:
            if st[2]:
                event["suppressed_similar"] = int(st[2])
            self.state[key] = st = [now, 0, 0]
        st[1] += 1
        if st[1] > self.burst:
            st[2] += 1
            raise structlog.DropEvent
        return event


def setup_logging(
    level: str = "info", fmt: str = "auto", levels: dict[str, str] | None = None, stream: Any = None
) -> None:
    stream = stream or sys.stderr
    use_console = fmt == "console" or (fmt == "auto" and stream.isatty())
    renderer: Any = (
        structlog.dev.ConsoleRenderer(colors=stream.isatty())
        if use_console
        else structlog.processors.JSONRenderer()
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger("zigloc")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
    for comp, lvl in (levels or {}).items():
        logging.getLogger(f"zigloc.{comp}").setLevel(lvl.upper())
    structlog.configure(
        processors=[
            structlog.stdlib.filter_by_level,
            structlog.stdlib.add_logger_name,
            structlog.stdlib.add_log_level,
            RateLimiter(),
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
