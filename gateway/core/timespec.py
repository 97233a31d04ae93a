"""Times as people type them, for history queries: one parser for the CLI and the socket.

Accepted (``now`` is Unix seconds, supplied by the caller; local time is the machine's):

- Unix seconds: ``1765980000`` or ``1765980000.25``;
- ISO 8601: ``2026-12-17T14:02:00``, ``2026-12-17 14:02``, with ``Z`` or ``+01:00`` (no offset:
  local time), or a bare date ``2026-12-17`` (local midnight);
- a clock time today: ``14:02`` or ``14:02:30`` (local);
- ``now``, or an offset back from now: ``-90s``, ``-10m``, ``-2h``, ``-1d``.
"""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime, timedelta

RELATIVE = re.compile(r"^-(\d+(?:\.\d+)?)\s*([smhd])$")
CLOCK = re.compile(r"^(\d{1,2}):(\d{2})(?::(\d{2}(?:\.\d+)?))?$")
UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
FORMATS_HELP = (
    "use Unix seconds, ISO 8601 (2026-12-17T14:02:00[Z]), HH:MM[:SS] today, 'now', "
    "or -90s / -10m / -2h / -1d"
)


class TimeFormatError(ValueError):
    """The text is not a time this parser knows; the message lists the formats."""


def parse_time(text: str | float | int, now: float) -> float:
    """``text`` -> Unix seconds; ``TimeFormatError`` for anything else."""
    if isinstance(text, bool):
        raise TimeFormatError(f"unknown time format {text!r}: {FORMATS_HELP}")
    if isinstance(text, int | float):
        if not math.isfinite(text):
            raise TimeFormatError(f"unknown time format {text!r}: {FORMATS_HELP}")
        return float(text)
    s = str(text).strip()
    if s.lower() == "now":
        return now
    m = RELATIVE.match(s)
    if m:
        return now - float(m.group(1)) * UNIT_S[m.group(2)]
    try:
        v = float(s)
        if math.isfinite(v):
            return v
    except ValueError:
        pass
    m = CLOCK.match(s)
    if m:
        h, mi, sec = int(m.group(1)), int(m.group(2)), float(m.group(3) or 0)
        if h < 24 and mi < 60 and sec < 60:
            day = datetime.fromtimestamp(now).replace(hour=0, minute=0, second=0, microsecond=0)
            return (day + timedelta(hours=h, minutes=mi, seconds=sec)).timestamp()
    try:
        dt = datetime.fromisoformat(s.replace("Z", "+00:00") if s.endswith("Z") else s)
    except ValueError:
        raise TimeFormatError(f"unknown time format {s!r}: {FORMATS_HELP}") from None
    return dt.timestamp()  # naive: local time


def iso(t: float) -> str:
    """Unix seconds -> ISO 8601 UTC with milliseconds (``...Z``)."""
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
