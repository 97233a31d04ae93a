"""Where the radio is and how to open it: serial device paths, ``socket://host:port``
(serial-over-TCP, ser2net-style coordinators and the fake coordinator's TCP mode), ``host:port``
addresses (``gateway.core.addresses``), and the reconnect backoff.
"""

from __future__ import annotations

import asyncio
import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import serial
import serial_asyncio_fast

from gateway.core.addresses import SOCKET_SCHEME, parse_host_port
from gateway.core.backoff import Backoff

TRANSPORT_UP_TIMEOUT_S = 5.0  # a transport that has not called connection_made by then is dead
READ_BYTES = 4096  # one read's most; a read that returns fewer emptied the port's buffer
# After a read that emptied the port, the next read may wait this long (s) so a wake-up of the
# loop takes the frames of that span at once; never while the client awaits an answer, and
# ended at once by a write or the clock's tick. Off (0): at 254 robots a 10 ms rest saved no
# CPU measured side by side (0.195-0.242 against 0.210-0.245 core) and added 7 ms beyond
# the reorder hold (README "The event loop's side").
READ_GATHER_S = 0.0

P = TypeVar("P", bound=asyncio.Protocol)
__all__ = ["Backoff", "PortSpec", "PortTransport", "open_port", "parse_device", "socket_url"]


@dataclass(frozen=True, slots=True)
class PortSpec:
    """A radio's address: a serial device path, or a TCP endpoint (``socket://``)."""

    device: str
    tcp: tuple[str, int] | None = None

    @property
    def is_serial(self) -> bool:
        return self.tcp is None


def parse_device(device: str) -> PortSpec:
    if device.startswith(SOCKET_SCHEME):
        return PortSpec(device, parse_host_port(device))
    return PortSpec(device)


def socket_url(host: str, port: int) -> str:
    return f"{SOCKET_SCHEME}{host}:{port}"


class PortTransport(serial_asyncio_fast.SerialTransport):
    """serial_asyncio_fast's transport for a port pyserial opened and configured, read from its
    (non-blocking) descriptor directly: one ``os.read`` when the loop says it is readable, where
    pyserial's ``read`` adds a ``select`` and a ``FIONREAD`` ioctl, each a system call that
    hands the GIL over. A read that returned fewer bytes than it asked for emptied the port's
    buffer: ``drained_at`` (monotonic s, taken before that read; None after a full read) says
    every byte that reached the port before then was read, so its reader need not ask the
    port (``RadioClient.unread``) again. After such a read the reader rests ``gather_s``
    (``READ_GATHER_S``) unless its protocol awaits an answer (``awaiting_answer``); a
    ``write`` (an answer will follow) or ``read_soon`` (the reorder clock's tick) ends the
    rest. Writes, closing and errors are the base class's."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        protocol: asyncio.Protocol,
        serial_instance: serial.Serial,
    ) -> None:
        super().__init__(loop, protocol, serial_instance)
        self._fd = serial_instance.fileno()
        self.drained_at: float | None = None
        self.gather_s = READ_GATHER_S
        self._rest: asyncio.TimerHandle | None = None  # the reader's rest, while it rests

    def _read_ready(self) -> None:
        at = time.monotonic()
        try:
            data = os.read(self._fd, READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return  # woken for nothing (another reader, a signal): the loop asks again
        except OSError as exc:  # what pyserial's read raises, so the link sees the same loss
            self._close(serial.SerialException(f"read failed: {exc}"))
            return
        if not data:
            self._close(
                serial.SerialException(
                    "device reports readiness to read but returned no data "
                    "(device disconnected or multiple access on port?)"
                )
            )
            return
        self.drained_at = at if len(data) < READ_BYTES else None
        self._protocol.data_received(data)
        if (
            self.drained_at is not None
            and self.gather_s > 0
            and self._has_reader
            and not self._closing
            and not getattr(self._protocol, "awaiting_answer", False)
        ):
            self._remove_reader()
            self._rest = self._loop.call_later(self.gather_s, self.read_soon)

    def read_soon(self) -> None:
        """End the reader's rest: what waits on the port is read at the loop's next turn."""
        if self._rest is not None:
            self._cancel_rest()
            self._ensure_reader()

    def pause_reading(self) -> None:
        self._cancel_rest()
        super().pause_reading()

    def _cancel_rest(self) -> None:
        if self._rest is not None:
            self._rest.cancel()
            self._rest = None

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self.read_soon()  # a request's answer is read as soon as it comes
        super().write(data)

    def _close(self, exc: Exception | None = None) -> None:
        self._cancel_rest()
        super()._close(exc)

    def _abort(self, exc: BaseException | None) -> None:
        self._cancel_rest()
        super()._abort(exc)


async def _open_serial(
    loop: asyncio.AbstractEventLoop, factory: Callable[[], P], device: str, **kwargs: object
) -> tuple[asyncio.BaseTransport, P]:
    """pyserial opens and configures the port (in the executor: opening can block); a port
    with a descriptor is read by ``PortTransport``, any other (a pyserial URL handler) by
    serial_asyncio_fast's transport."""
    ser = await loop.run_in_executor(
        None, functools.partial(serial.serial_for_url, device, **kwargs)
    )
    proto = factory()
    try:
        ser.fileno()
    except (AttributeError, serial.SerialException, OSError):
        return serial_asyncio_fast.SerialTransport(loop, proto, ser), proto
    return PortTransport(loop, proto, ser), proto


async def open_port(
    spec: PortSpec,
    factory: Callable[[], P],
    *,
    baudrate: int = 115200,
    rtscts: bool = False,
    exclusive: bool = True,
) -> tuple[asyncio.BaseTransport, P]:
    """Open the radio's port and wait until the protocol is connected.

    Raises ``OSError``/``serial.SerialException``/``ValueError`` when it cannot be opened.
    """
    loop = asyncio.get_running_loop()
    if spec.tcp is not None:
        transport, proto = await loop.create_connection(factory, *spec.tcp)
    else:
        transport, proto = await _open_serial(
            loop, factory, spec.device, baudrate=baudrate, rtscts=rtscts, exclusive=exclusive
        )
    connected: asyncio.Event | None = getattr(proto, "connected", None)
    if connected is not None:
        try:
            await asyncio.wait_for(connected.wait(), TRANSPORT_UP_TIMEOUT_S)
        except TimeoutError:
            transport.close()
            raise OSError(
                f"serial transport did not come up within {TRANSPORT_UP_TIMEOUT_S:g} s"
            ) from None
    return transport, proto
