"""Limits for the HTTP listeners (the web map, ``/metrics``): a cap on open connections and a
deadline for a request's headers, in front of an aiohttp ``AppRunner``.

A connection past the cap is answered ``503`` and closed. A connection whose request headers are
not complete (no empty line yet) ``header_timeout_s`` after it opened (a slow or silent
client) is closed. Plain
HTTP responses close their connection, so every request gets its own header deadline; a
WebSocket, once upgraded, is the output's to keep. Everything is counted (``counters``).
"""

from __future__ import annotations

import asyncio
from typing import Any

import structlog
from aiohttp import web

from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.http")

LISTENER_COUNTERS = ("accepted", "rejected", "header_timeouts")
HEADERS_END = b"\r\n\r\n"
BUSY_REPLY = b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"


class _Guarded(asyncio.Protocol):
    """Forwards every callback to aiohttp's protocol; counts and times the connection."""

    def __init__(self, limits: ListenerLimits, inner: Any) -> None:
        self.limits = limits
        self.inner = inner
        self.transport: asyncio.Transport | None = None  # None: rejected, or not yet made
        self.timer: asyncio.TimerHandle | None = None
        self.tail = b""  # the last bytes seen, for an end of headers split across reads

    def connection_made(self, transport: Any) -> None:
        lim = self.limits
        if len(lim.open) >= lim.max_connections:
            # Answer, half-close, and discard what the client sends until it closes (closing
            # with its request unread would reset the connection and lose the answer).
            lim.counters["rejected"] += 1
            transport.write(BUSY_REPLY)
            transport.write_eof()
            asyncio.get_running_loop().call_later(lim.header_timeout_s, transport.abort)
            return
        lim.counters["accepted"] += 1
        self.transport = transport
        lim.open[transport] = self
        self.timer = asyncio.get_running_loop().call_later(lim.header_timeout_s, self._too_slow)
        self.inner.connection_made(transport)

    def _too_slow(self) -> None:
        self.limits.counters["header_timeouts"] += 1
        if self.transport is not None:
            self.transport.abort()

    def headers_done(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None

    def data_received(self, data: bytes) -> None:
        if self.transport is None:
            return
        if self.timer is not None:  # the headers end at the first empty line
            seen = self.tail + data
            if HEADERS_END in seen:
                self.headers_done()
            else:
                self.tail = seen[-(len(HEADERS_END) - 1) :]
        self.inner.data_received(data)

    def eof_received(self) -> bool | None:
        return self.inner.eof_received() if self.transport is not None else False

    def pause_writing(self) -> None:
        if self.transport is not None:
            self.inner.pause_writing()

    def resume_writing(self) -> None:
        if self.transport is not None:
            self.inner.resume_writing()

    def connection_lost(self, exc: Exception | None) -> None:
        if self.transport is None:
            return  # rejected: aiohttp never saw it
        self.headers_done()
        self.limits.open.pop(self.transport, None)
        self.inner.connection_lost(exc)


class ListenerLimits:
    """The cap and the header deadline of one listener, and its counters."""

    def __init__(self, max_connections: int, header_timeout_s: float) -> None:
        self.max_connections = max_connections
        self.header_timeout_s = header_timeout_s
        self.counters = Counters(LISTENER_COUNTERS)
        self.open: dict[Any, _Guarded] = {}

    @web.middleware
    async def middleware(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """A plain response closes its connection (the next request gets a new deadline)."""
        resp = await handler(request)
        if not isinstance(resp, web.WebSocketResponse):
            resp.force_close()
        return resp

    def report(self) -> dict[str, int]:
        return {**self.counters, "open": len(self.open)}


async def serve(
    runner: web.AppRunner, host: str, port: int, limits: ListenerLimits
) -> asyncio.Server:
    """Listen on ``host:port`` (0: any free port) with ``limits``; ``runner`` is set up and
    its application has ``limits.middleware``."""
    assert runner.server is not None
    factory = runner.server
    loop = asyncio.get_running_loop()
    return await loop.create_server(lambda: _Guarded(limits, factory()), host, port)
