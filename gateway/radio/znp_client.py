"""Async ZNP client over an asyncio transport: one SREQ in flight, waiters registered first.

The protocol layer (``protocol/``) parses; this module owns the transport, the clock and the
timers. Every wait has a timeout whose error says what it waited for.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from gateway.radio.base import RadioClient
from protocol.commands import RPC_ERROR, CommandType
from protocol.frame import Decoded, Frame, FrameParser
from protocol.znp import SREQ_TIMEOUT_S, command, request

log = structlog.get_logger("zigloc.radio")

# A callback (STATE_CHANGE_IND, RESET_IND, BDB notification) can take tens of seconds.
CALLBACK_TIMEOUT_S = 30.0
PARTIAL_EXPIRE_TICK_S = 0.05


class ZnpTimeout(TimeoutError):
    """No answer in time; the message names the command waited for."""


class ZnpRpcError(RuntimeError):
    """The device answered an SREQ with the RPC error SRSP (60 00)."""


@dataclass
class _Waiter:
    match: Callable[[Frame, Decoded], bool]
    future: asyncio.Future[tuple[Frame, Decoded]]
    what: str


CLIENT_COUNTERS = ("frames_in", "frames_out", "timeouts", "unexpected", "undecodable", "rpc_errors")


class ZnpClient(RadioClient):
    """asyncio Protocol speaking ZNP. ``on_areq(frame, decoded)`` gets every unsolicited frame.

    Counters: frames in/out, timeouts, unexpected SRSPs, undecodable frames, RPC errors, and
    ``by_command`` (frames in) and ``rpc_errors_by_command`` (SREQs the radio rejected).
    """

    def __init__(
        self,
        on_areq: Callable[[Frame, Decoded], None],
        on_lost: Callable[[Exception | None], None] | None = None,
        on_bytes: Callable[[bytes], None] | None = None,
    ) -> None:
        super().__init__(on_lost, on_bytes, CLIENT_COUNTERS)
        self.parser = FrameParser()
        self.on_areq = on_areq
        self._waiters: list[_Waiter] = []
        self._sreq_lock = asyncio.Lock()
        self._ticker: asyncio.Task[None] | None = None

    @property
    def awaiting_answer(self) -> bool:
        """A request or callback is awaited: its frame is read as soon as it comes."""
        return bool(self._waiters)

    def _made(self) -> None:
        self._ticker = asyncio.get_running_loop().create_task(self._tick())

    def _lost(self) -> None:
        if self._ticker:
            self._ticker.cancel()
        for w in self._waiters:
            if not w.future.done():
                w.future.set_exception(ConnectionError(f"port lost while waiting for {w.what}"))
        self._waiters.clear()

    def _received(self, data: bytes) -> None:
        for frame in self.parser.feed(data, now=time.monotonic()):
            self._dispatch(frame)

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(PARTIAL_EXPIRE_TICK_S)
            for frame in self.parser.expire(time.monotonic()):
                self._dispatch(frame)

    def _dispatch(self, frame: Frame) -> None:
        self.counters["frames_in"] += 1
        self._heard()
        dec = frame.decode()
        name = frame.name
        self.counters.by("by_command", name)
        if dec.error:
            self.counters["undecodable"] += 1
            log.warning(
                "frame_undecodable", command=name, reason=dec.error, payload=frame.payload.hex()
            )
        for w in self._waiters:
            if not w.future.done() and w.match(frame, dec):
                w.future.set_result((frame, dec))
                self._waiters.remove(w)
                return
        if frame.type == CommandType.SRSP:
            self.counters["unexpected"] += 1
            log.warning("srsp_unexpected", command=name)
            return
        self.on_areq(frame, dec)

    # --- requests ------------------------------------------------------------------------
    def write(self, frame: Frame) -> None:
        if self.transport is None:
            raise ConnectionError("serial port is not open")
        self.transport.write(frame.to_bytes())  # type: ignore[attr-defined]
        self.counters["frames_out"] += 1

    def expect(
        self,
        name: str,
        match: Callable[[dict[str, Any]], bool] | None = None,
    ) -> _Waiter:
        """Register a waiter for an AREQ ``name`` (before writing what triggers it)."""
        c = command(name)
        fut: asyncio.Future[tuple[Frame, Decoded]] = asyncio.get_running_loop().create_future()

        def m(f: Frame, d: Decoded) -> bool:
            return (f.cmd0, f.cmd1) == (c.cmd0, c.cmd_id) and (
                match is None or (d.fields is not None and match(d.fields))
            )

        w = _Waiter(m, fut, name)
        self._waiters.append(w)
        return w

    async def wait(self, waiter: _Waiter, timeout: float = CALLBACK_TIMEOUT_S) -> dict[str, Any]:
        try:
            _, dec = await asyncio.wait_for(waiter.future, timeout)
        except TimeoutError:
            self.counters["timeouts"] += 1
            if waiter in self._waiters:
                self._waiters.remove(waiter)
            raise ZnpTimeout(f"no {waiter.what} within {timeout:g} s") from None
        return dec.fields or {}

    async def request(
        self, name: str, timeout: float = SREQ_TIMEOUT_S, **fields: Any
    ) -> dict[str, Any]:
        """Send SREQ ``name`` and return its SRSP fields; RPC error -> ZnpRpcError."""
        c = command(name)
        if c.type != CommandType.SREQ:
            raise ValueError(f"{name} is not an SREQ; use send()")
        async with self._sreq_lock:
            fut: asyncio.Future[tuple[Frame, Decoded]] = asyncio.get_running_loop().create_future()

            def m(f: Frame, d: Decoded) -> bool:
                if (f.cmd0, f.cmd1) == (c.srsp_cmd0, c.cmd_id):
                    return True
                return (f.cmd0, f.cmd1) == (RPC_ERROR.cmd0, RPC_ERROR.cmd_id) and bool(
                    d.fields and (d.fields["req_cmd0"], d.fields["req_cmd1"]) == (c.cmd0, c.cmd_id)
                )

            w = _Waiter(m, fut, f"SRSP to {name}")
            self._waiters.append(w)
            self.write(request(name, **fields))
            try:
                f, dec = await asyncio.wait_for(fut, timeout)
            except TimeoutError:
                self.counters["timeouts"] += 1
                if w in self._waiters:
                    self._waiters.remove(w)
                raise ZnpTimeout(f"no SRSP to {name} within {timeout:g} s") from None
            if f.cmd0 == RPC_ERROR.cmd0 and f.cmd1 == RPC_ERROR.cmd_id:
                self.counters["rpc_errors"] += 1
                self.counters.by("rpc_errors_by_command", name)
                raise ZnpRpcError(f"{name} rejected by the radio (RPC error {dec.fields})")
            if dec.error:
                raise ZnpRpcError(f"SRSP to {name} undecodable: {dec.error}")
            return dec.fields or {}

    def send(self, name: str, **fields: Any) -> None:
        """Send an AREQ (e.g. SYS_RESET_REQ)."""
        self.write(request(name, **fields))
