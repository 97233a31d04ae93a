"""The asyncio protocol plumbing both radio clients (ZNP, AT) share: the transport, the
connected/closed events, the raw-byte tap (journal), port loss, and the time of the last
complete frame or line. Subclasses parse in ``_received`` and fail their waiters in
``_lost``.
"""

from __future__ import annotations

import abc
import array
import asyncio
import fcntl
import termios
import time
from collections.abc import Callable
from typing import Any

from gateway.core.counters import Counters


class RadioClient(asyncio.Protocol, abc.ABC):
    parser: Any  # the sans-I/O parser (protocol.frame.FrameParser, protocol.at.AtLineParser)

    def __init__(
        self,
        on_lost: Callable[[Exception | None], None] | None = None,
        on_bytes: Callable[[bytes], None] | None = None,
        counter_names: tuple[str, ...] = (),
    ) -> None:
        self.on_lost = on_lost
        self.on_bytes = on_bytes
        # after a read's frames are dispatched, with when the port was last seen empty by that
        # read itself (monotonic s; None: it cannot say, ask ``unread``)
        self.on_read: Callable[[float | None], None] | None = None
        self.transport: asyncio.BaseTransport | None = None
        self.connected = asyncio.Event()
        self.closed = asyncio.Event()
        self.last_frame_at = 0.0  # gateway monotonic s of the last complete frame/line
        self.counters = Counters(counter_names)
        self._fd: int | None = None  # the port's file descriptor, for ``unread``
        self._unread = array.array("i", [0])  # FIONREAD's answer, reused at every read

    # --- asyncio.Protocol ----------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport
        self._fd = _port_fd(transport)
        self.connected.set()
        self._made()

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None
        self._lost()
        self.closed.set()
        if self.on_lost:
            self.on_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.on_bytes:
            self.on_bytes(data)
        self._received(data)
        if self.on_read:
            self.on_read(getattr(self.transport, "drained_at", None))

    # --- for subclasses ------------------------------------------------------------------
    def _made(self) -> None:
        """The transport is up."""

    def _lost(self) -> None:
        """The transport is gone: fail whatever waits for an answer."""

    @abc.abstractmethod
    def _received(self, data: bytes) -> None:
        """Parse ``data`` and dispatch what is complete."""

    def _heard(self) -> None:
        self.last_frame_at = time.monotonic()

    def unread(self) -> int | None:
        """Bytes the port has received that were not read yet (FIONREAD on the serial device
        or the socket); 0 with no port (nothing can arrive), None when it cannot be told.
        Called after every read: the descriptor is found once, when the port opens."""
        t = self.transport
        if t is None or t.is_closing():
            return 0
        if self._fd is None:
            return None
        try:
            fcntl.ioctl(self._fd, termios.FIONREAD, self._unread)
        except OSError:
            return None
        return self._unread[0]

    def read_soon(self) -> None:
        """What waits on the port is read at the loop's next turn (a resting reader,
        ``ports.PortTransport``, wakes); other transports always read at once."""
        wake = getattr(self.transport, "read_soon", None)
        if wake is not None:
            wake()

    def write_raw(self, data: bytes) -> None:
        if self.transport is None:
            raise ConnectionError("serial port is not open")
        self.transport.write(data)  # type: ignore[attr-defined]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


def _port_fd(transport: asyncio.BaseTransport) -> int | None:
    """The file descriptor under ``transport`` (a serial port's or a socket's), None if it
    has none."""
    serial = getattr(transport, "serial", None)  # serial_asyncio_fast's transport
    fd = serial.fileno() if serial is not None else None
    sock = transport.get_extra_info("socket") if fd is None else None
    fd = sock.fileno() if sock is not None else fd
    return fd if fd is not None and fd >= 0 else None
