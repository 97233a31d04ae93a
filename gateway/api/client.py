"""A small blocking client of the daemon's socket (used by the CLI and tests)."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from typing import Any

from gateway.core.addresses import parse_host_port


class DaemonNotRunning(ConnectionError):
    pass


class DaemonRefused(ConnectionError):
    """The daemon answered the connection with an ERROR (e.g. too many clients)."""


class DaemonClient:
    def __init__(self, address: str, timeout: float = 5.0) -> None:
        self.address = address
        try:
            if ":" in address and not address.startswith("/"):
                self.sock = socket.create_connection(parse_host_port(address), timeout)
            else:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                self.sock.settimeout(timeout)
                self.sock.connect(address)
        except (FileNotFoundError, ConnectionRefusedError, PermissionError) as exc:
            raise DaemonNotRunning(f"cannot connect to {address}: {exc.strerror or exc}") from None
        self._buf = bytearray()
        try:
            self.version = self.read()
        except ConnectionError:
            self.sock.close()
            raise
        if self.version.get("class") == "ERROR":
            self.sock.close()
            raise DaemonRefused(f"the daemon refused the connection: {self.version['message']}")

    def read(self) -> dict[str, Any]:
        """The next JSON object; a socket timeout raises TimeoutError and loses nothing."""
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[: i + 1])
                del self._buf[: i + 1]
                return json.loads(line)
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("daemon closed the connection")
            self._buf += chunk

    def send(self, obj: dict[str, Any] | str) -> None:
        data = obj if isinstance(obj, str) else json.dumps(obj)
        self.sock.sendall(data.encode() + b"\n")

    def request(self, cls: str, **kw: Any) -> dict[str, Any]:
        self.send({"class": cls, **kw})
        while True:
            obj = self.read()
            if obj.get("class") in (cls.upper(), "ERROR"):
                return obj

    def stream(self) -> Iterator[dict[str, Any]]:
        while True:
            yield self.read()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
