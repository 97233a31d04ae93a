"""Network addresses as users write them, parsed once: ``host:port``, ``[::1]:port``,
``:port``, ``tcp://host:port`` and the radio's ``socket://host:port``. No I/O."""

from __future__ import annotations

import ipaddress

SOCKET_SCHEME = "socket://"


def parse_host_port(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``host:port``, ``[::1]:port``, ``:port`` or ``tcp://host:port`` -> (host, port)."""
    rest = text.removeprefix("tcp://").removeprefix(SOCKET_SCHEME)
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r} is not host:port")
    return host.strip("[]") or default_host, int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
