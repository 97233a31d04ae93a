"""Where the radio is and how to open it: serial device paths, ``socket://host:port``
(serial-over-TCP, ser2net-style coordinators and the fake coordinator's TCP mode), ``host:port``
addresses (``gateway.core.addresses``), and the reconnect backoff.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import serial_asyncio_fast

from gateway.core.addresses import SOCKET_SCHEME, parse_host_port
from gateway.core.backoff import Backoff

TRANSPORT_UP_TIMEOUT_S = 5.0  # a transport that has not called connection_made by then is dead

P = TypeVar("P", bound=asyncio.Protocol)
__all__ = ["Backoff", "PortSpec", "open_port", "parse_device", "socket_url"]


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
        transport, proto = await serial_asyncio_fast.create_serial_connection(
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
