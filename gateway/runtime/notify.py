"""sd_notify(3) over ``$NOTIFY_SOCKET`` with the standard library; errors are ignored."""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET")
        self.address = addr
        self.sent = 0  # datagrams delivered (a count: the daemon lives for months)

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, **kv: object) -> None:
        if not self.address:
            return
        msg = "\n".join(f"{k.upper()}={v}" for k, v in kv.items())
        target = self.address
        if target.startswith("@"):
            target = "\0" + target[1:]
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(target)
                s.sendall(msg.encode())
            self.sent += 1
        except OSError:
            pass

    @staticmethod
    def watchdog_interval_s() -> float | None:
        """Half of ``$WATCHDOG_USEC`` (when set for this process), in seconds."""
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and int(pid) != os.getpid()):
            return None
        return int(usec) / 2e6
