"""What every command group shares: exit codes, the default socket, JSON for bytes and enums.

Exit codes for the client commands: 0 ok, 1 ok but nothing to show (no robots, empty map),
2 usage or configuration error, 3 the daemon is not running (cannot connect), 4 daemon error.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Any

EXIT_OK, EXIT_EMPTY, EXIT_USAGE, EXIT_NO_DAEMON, EXIT_DAEMON_ERROR = 0, 1, 2, 3, 4


def default_socket() -> str:
    from gateway.config import DEFAULT_SOCKET

    return os.environ.get("ZIGLOC_SOCKET", DEFAULT_SOCKET)


def jsonable(v: Any) -> Any:
    if isinstance(v, bytes | bytearray):
        return bytes(v).hex()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if hasattr(v, "value") and hasattr(v, "name"):
        return v.name.lower()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def ask_daemon(
    args: argparse.Namespace, cls: str, *, timeout: float = 5.0, **fields: Any
) -> tuple[int, dict[str, Any] | None]:
    """One request to the daemon at ``args.socket`` (or the default socket): the exit code and
    the reply, or the exit code and None after saying on stderr what went wrong (not running,
    I/O, or the daemon's ERROR)."""
    from gateway.api.client import DaemonClient, DaemonNotRunning

    try:
        with DaemonClient(args.socket or default_socket(), timeout=timeout) as c:
            reply = c.request(cls, **fields)
    except DaemonNotRunning as exc:
        print(f"zigloc: daemon not running: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON, None
    except (OSError, ValueError) as exc:
        print(f"zigloc: {exc}", file=sys.stderr)
        return EXIT_DAEMON_ERROR, None
    if reply.get("class") == "ERROR":
        print(f"zigloc: daemon error: {reply.get('message')}", file=sys.stderr)
        return EXIT_DAEMON_ERROR, None
    return EXIT_OK, reply
