"""structlog set-up: a human console on a TTY, JSON lines otherwise; per-component levels
(loggers are named ``zigloc.<component>``); repeats of one event rate-limited so a vanished
device cannot flood the journal ("suppressed N similar" is reported when it speaks again).

Records of other libraries' loggers (aiohttp, asyncio, aiomqtt) go through the same renderer:
one JSON line each, a traceback as one ``exception`` field; an HTTP request the parser refused
is one ``http_bad_request`` line with the parser's reason, not a traceback.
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


def _http_parse_errors(logger: Any, method: str, event: dict[str, Any]) -> dict[str, Any]:
    """aiohttp's "Error handling request" for a request its parser refused: the reason only."""
    exc_info = event.get("exc_info")
    exc = exc_info[1] if isinstance(exc_info, tuple) else exc_info
    if isinstance(exc, BaseException) and type(exc).__module__ == "aiohttp.http_exceptions":
        del event["exc_info"]
        _, _, peer = str(event["event"]).rpartition(" from ")
        event.update(
            event="http_bad_request",
            level="warning",  # the client's fault, answered 400
            error=" ".join(str(exc).split())[:200],
            peer=peer or None,
        )
    return event


class ForeignRateLimit(logging.Filter):
    """The same repeat limit for other libraries' records (a filter: a dropped record must not
    raise into the library that logged it)."""

    def __init__(self) -> None:
        super().__init__()
        self.limiter = RateLimiter()

    def filter(self, record: logging.LogRecord) -> bool:
        event = {"logger": record.name, "event": str(record.msg)}
        try:
            self.limiter(None, record.levelname.lower(), event)
        except structlog.DropEvent:
            return False
        if "suppressed_similar" in event:
            record.suppressed_similar = event["suppressed_similar"]
        return True


def _foreign_level(logger: Any, method: str, event: dict[str, Any]) -> dict[str, Any]:
    record = event.get("_record")
    if record is not None:
        event["logger"] = record.name
        event["level"] = record.levelname.lower()
        if hasattr(record, "suppressed_similar"):
            event["suppressed_similar"] = record.suppressed_similar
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
    foreign = logging.StreamHandler(stream)
    foreign.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[
                _foreign_level,
                _http_parse_errors,
                structlog.processors.TimeStamper(fmt="iso", utc=True),
            ],
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.format_exc_info,
                renderer,
            ],
        )
    )
    foreign.addFilter(ForeignRateLimit())
    logging.root.handlers[:] = [foreign]
    logging.root.setLevel(logging.WARNING)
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
