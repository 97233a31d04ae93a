"""Async client for zigloc's AT dialect (``firmware_spec/AT.md``): one command in flight, each
with a timeout; replies (``+NAME=`` values, then ``OK``/``ERROR``) matched to it; unsolicited
``+EVENT:`` lines dispatched."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import structlog

from protocol.at import (
    AtError,
    AtEvent,
    AtLineParser,
    AtMalformed,
    AtMessage,
    AtOk,
    AtValue,
    encode_command,
)

log = structlog.get_logger("zigloc.radio")
AT_TIMEOUT_S = 2.0


class AtTimeout(TimeoutError):
    pass


class AtCommandError(RuntimeError):
    pass


class AtClient(asyncio.Protocol):
    def __init__(
        self,
        on_event: Callable[[AtEvent], None],
        on_lost: Callable[[Exception | None], None] | None = None,
        on_bytes: Callable[[bytes], None] | None = None,
    ) -> None:
        self.parser = AtLineParser()
        self.on_event = on_event
        self.on_lost = on_lost
        self.on_bytes = on_bytes
        self.transport: asyncio.BaseTransport | None = None
        self.connected = asyncio.Event()
        self.closed = asyncio.Event()
        self._lock = asyncio.Lock()
        self._pending: asyncio.Future[list[AtValue]] | None = None
        self._values: list[AtValue] = []
        self.last_frame_at = 0.0
        self.counters = {"lines_in": 0, "commands": 0, "errors": 0, "timeouts": 0, "malformed": 0}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport
        self.connected.set()

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None
        if self._pending and not self._pending.done():
            self._pending.set_exception(ConnectionError("port lost"))
        self.closed.set()
        if self.on_lost:
            self.on_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.on_bytes:
            self.on_bytes(data)
        for msg in self.parser.feed(data):
            self._dispatch(msg)

    def _dispatch(self, msg: AtMessage) -> None:
        self.counters["lines_in"] += 1
        self.last_frame_at = time.monotonic()
        if isinstance(msg, AtEvent):
            self.on_event(msg)
        elif isinstance(msg, AtValue):
            self._values.append(msg)
        elif isinstance(msg, AtOk | AtError):
            fut, self._pending = self._pending, None
            values, self._values = self._values, []
            if fut is None or fut.done():
                return
            if isinstance(msg, AtError):
                self.counters["errors"] += 1
                fut.set_exception(AtCommandError(f"ERROR:{msg.code}"))
            else:
                fut.set_result(values)
        elif isinstance(msg, AtMalformed):
            self.counters["malformed"] += 1
            log.warning("at_line_malformed", line=msg.line[:80], reason=msg.reason)

    def write_raw(self, data: bytes) -> None:
        if self.transport is None:
            raise ConnectionError("serial port is not open")
        self.transport.write(data)  # type: ignore[attr-defined]

    async def command(
        self, name: str, *args: Any, query: bool = False, timeout: float = AT_TIMEOUT_S
    ) -> list[AtValue]:
        async with self._lock:
            fut: asyncio.Future[list[AtValue]] = asyncio.get_running_loop().create_future()
            self._pending, self._values = fut, []
            self.write_raw(encode_command(name, *args, query=query) if name else b"AT\r\n")
            self.counters["commands"] += 1
            try:
                return await asyncio.wait_for(fut, timeout)
            except TimeoutError:
                self.counters["timeouts"] += 1
                self._pending = None
                raise AtTimeout(f"no reply to AT+{name or ''} within {timeout:g} s") from None
