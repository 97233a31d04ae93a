"""Async client for zigloc's AT dialect (``firmware_spec/AT.md``): one command in flight, each
with a timeout; replies (``+NAME=`` values, then ``OK``/``ERROR``) matched to it; unsolicited
``+EVENT:`` lines dispatched."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import structlog

from gateway.radio.base import RadioClient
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


AT_COUNTERS = ("lines_in", "commands", "errors", "timeouts", "malformed")


class AtClient(RadioClient):
    def __init__(
        self,
        on_event: Callable[[AtEvent], None],
        on_lost: Callable[[Exception | None], None] | None = None,
        on_bytes: Callable[[bytes], None] | None = None,
    ) -> None:
        super().__init__(on_lost, on_bytes, AT_COUNTERS)
        self.parser = AtLineParser()
        self.on_event = on_event
        self._lock = asyncio.Lock()
        self._pending: asyncio.Future[list[AtValue]] | None = None
        self._values: list[AtValue] = []

    @property
    def awaiting_answer(self) -> bool:
        """A command's answer is awaited: its lines are read as soon as they come."""
        return self._pending is not None and not self._pending.done()

    def _lost(self) -> None:
        if self._pending and not self._pending.done():
            self._pending.set_exception(ConnectionError("port lost"))

    def _received(self, data: bytes) -> None:
        for msg in self.parser.feed(data):
            self._dispatch(msg)

    def _dispatch(self, msg: AtMessage) -> None:
        self.counters["lines_in"] += 1
        self._heard()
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
