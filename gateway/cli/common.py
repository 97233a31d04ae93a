"""What every command group shares: exit codes, the default socket, JSON for bytes and enums.

Exit codes for the client commands: 0 ok, 1 ok but nothing to show (no robots, empty map),
2 usage or configuration error, 3 the daemon is not running (cannot connect), 4 daemon error.
"""

from __future__ import annotations

import math
import os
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
