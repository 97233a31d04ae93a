"""zigloc's AT dialect (``firmware_spec/AT.md``): a sans-I/O line codec.

Lines end in CR, LF, CRLF or LFCR (all accepted; empty lines ignored). Replies are ``OK``,
``ERROR:<code>`` (also ``ERROR`` and the vendor forms ``ERR <code>`` / ``ERR,<code>``) and
``+NAME=v1,v2``; unsolicited events are ``+NAME:v1,v2``. A line longer than
:data:`MAX_LINE` is dropped up to its terminator; a line with bytes outside printable ASCII is
binary noise and dropped. Both are counted; nothing raises out of ``feed``.

Every command and event is declared once in :data:`COMMANDS` / :data:`EVENTS` with typed
arguments, from which encoding and decoding come.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

MAX_LINE = 600  # a +RX line with an 80-byte payload is ~190 chars; 600 leaves room for vendors


def _hex16(s: str) -> int:
    v = int(s, 16)
    if not 0 <= v <= 0xFFFF:
        raise ValueError(f"{s} is not a 16-bit hex value")
    return v


def _dec8(s: str) -> int:
    v = int(s, 10)
    if not 0 <= v <= 255:
        raise ValueError(f"{s} is not 0-255")
    return v


def _hexbytes(s: str) -> bytes:
    if len(s) % 2:
        raise ValueError("odd number of hex digits")
    return bytes.fromhex(s)


def _ieee(s: str) -> str:
    raw = bytes.fromhex(s.replace(":", ""))
    if len(raw) != 8:
        raise ValueError(f"{s} is not an EUI64")
    return ":".join(f"{b:02x}" for b in raw)


def _text(s: str) -> str:
    return s


Arg = tuple[str, Callable[[str], Any], Callable[[Any], str]]
HEX16: Callable[[Any], str] = lambda v: f"{int(v):04X}"  # noqa: E731
DEC: Callable[[Any], str] = lambda v: str(int(v))  # noqa: E731
HEXB: Callable[[Any], str] = lambda v: bytes(v).hex().upper()  # noqa: E731
IEEE: Callable[[Any], str] = lambda v: str(v).replace(":", "").upper()  # noqa: E731
TXT: Callable[[Any], str] = str


@dataclass(frozen=True, slots=True)
class AtDef:
    name: str
    args: tuple[Arg, ...]
    doc: str = ""


COMMANDS: dict[str, AtDef] = {
    d.name: d
    for d in (
        AtDef("RESET", (), "soft reset; OK, then +BOOT"),
        AtDef("VER", (), "query: +VER=<firmware>,<spec>"),
        AtDef("NETINFO", (), "query: +NETINFO=<role>,<channel>,<panid>,<short>"),
        AtDef("PJOIN", (("seconds", _dec8, DEC),), "permit joining for N s (0 closes)"),
        AtDef(
            "SEND",
            (
                ("dst_addr", _hex16, HEX16),
                ("endpoint", _dec8, DEC),
                ("cluster_id", _hex16, HEX16),
                ("data", _hexbytes, HEXB),
            ),
            "unicast; OK when queued, then +SENT",
        ),
    )
}
EVENTS: dict[str, AtDef] = {
    d.name: d
    for d in (
        AtDef(
            "RX",
            (
                ("src_addr", _hex16, HEX16),
                ("endpoint", _dec8, DEC),
                ("cluster_id", _hex16, HEX16),
                ("link_quality", _dec8, DEC),
                ("data", _hexbytes, HEXB),
            ),
            "received data",
        ),
        AtDef("JOIN", (("nwk_addr", _hex16, HEX16), ("ieee_addr", _ieee, IEEE)), "device joined"),
        AtDef("LEAVE", (("nwk_addr", _hex16, HEX16), ("ieee_addr", _ieee, IEEE)), "device left"),
        AtDef("SENT", (("trans_id", _dec8, DEC), ("status", _dec8, DEC)), "send confirmation"),
        AtDef("BOOT", (("firmware", _text, TXT),), "module (re)started"),
    )
}
VALUES: dict[str, AtDef] = {
    d.name: d
    for d in (
        AtDef("VER", (("firmware", _text, TXT), ("spec", _dec8, DEC))),
        AtDef(
            "NETINFO",
            (
                ("role", _text, TXT),
                ("channel", _dec8, DEC),
                ("pan_id", _hex16, HEX16),
                ("short_addr", _hex16, HEX16),
            ),
        ),
    )
}


@dataclass(frozen=True, slots=True, kw_only=True)
class AtOk:
    pass


@dataclass(frozen=True, slots=True, kw_only=True)
class AtError:
    code: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class AtValue:
    """``+NAME=...`` reply to a query, decoded by :data:`VALUES` when known."""

    name: str
    fields: dict[str, Any]
    raw: str


@dataclass(frozen=True, slots=True, kw_only=True)
class AtEvent:
    """Unsolicited ``+NAME:...``, decoded by :data:`EVENTS` when known."""

    name: str
    fields: dict[str, Any]
    raw: str


@dataclass(frozen=True, slots=True, kw_only=True)
class AtMalformed:
    """A line that fits no form, or a known event whose arguments do not fit."""

    line: str
    reason: str


AtMessage = AtOk | AtError | AtValue | AtEvent | AtMalformed
_ERROR_RE = re.compile(r"^ERR(?:OR)?(?:[:, ]\s*(\d+))?$")


def _decode_args(d: AtDef | None, body: str) -> dict[str, Any]:
    parts = body.split(",") if body else []
    if d is None:
        return {"args": parts}
    if len(parts) != len(d.args):
        raise ValueError(f"{d.name} takes {len(d.args)} arguments, got {len(parts)}")
    return {name: parse(p.strip()) for (name, parse, _), p in zip(d.args, parts, strict=True)}


def decode_line(line: str) -> AtMessage:
    """Decode one line (terminator removed)."""
    s = line.strip()
    if s == "OK":
        return AtOk()
    m = _ERROR_RE.match(s)
    if m:
        return AtError(code=int(m.group(1)) if m.group(1) else None)
    if s.startswith("+"):
        sep = min((i for i in (s.find(":"), s.find("=")) if i > 0), default=-1)
        if sep < 0:
            return AtMalformed(line=s, reason="no ':' or '=' after the name")
        name, kind, body = s[1:sep].upper(), s[sep], s[sep + 1 :]
        table = EVENTS if kind == ":" else VALUES
        try:
            fields = _decode_args(table.get(name), body)
        except ValueError as exc:
            return AtMalformed(line=s, reason=str(exc))
        cls = AtEvent if kind == ":" else AtValue
        return cls(name=name, fields=fields, raw=s)
    return AtMalformed(line=s, reason="not OK, ERROR or a +NAME line")


def encode_command(name: str, *args: Any, query: bool = False) -> bytes:
    """``AT+NAME=a,b\\r\\n`` (or ``AT+NAME?``) from the command table."""
    d = COMMANDS[name]
    if query:
        return f"AT+{name}?\r\n".encode()
    if len(args) != len(d.args):
        raise ValueError(f"AT+{name} takes {len(d.args)} arguments")
    body = ",".join(fmt(a) for (_, _, fmt), a in zip(d.args, args, strict=True))
    return (f"AT+{name}={body}\r\n" if d.args else f"AT+{name}\r\n").encode()


def encode_event(name: str, **fields: Any) -> bytes:
    d = EVENTS[name]
    return (f"+{name}:" + ",".join(fmt(fields[n]) for n, _, fmt in d.args) + "\r\n").encode()


def encode_value(name: str, **fields: Any) -> bytes:
    d = VALUES[name]
    return (f"+{name}=" + ",".join(fmt(fields[n]) for n, _, fmt in d.args) + "\r\n").encode()


@dataclass
class AtLineParser:
    """Streaming line splitter + decoder. ``feed(bytes) -> list[AtMessage]``."""

    max_line: int = MAX_LINE
    buf: bytearray = field(default_factory=bytearray)
    discarding: bool = False
    counters: dict[str, int] = field(
        default_factory=lambda: {"lines": 0, "overlong": 0, "noise": 0, "malformed": 0}
    )

    def feed(self, data: bytes) -> list[AtMessage]:
        out: list[AtMessage] = []
        for b in data:
            if b in (0x0D, 0x0A):
                if self.discarding:
                    self.discarding = False
                elif self.buf:
                    out.append(self._line(bytes(self.buf)))
                self.buf.clear()
                continue
            if self.discarding:
                continue
            self.buf.append(b)
            if len(self.buf) > self.max_line:
                self.counters["overlong"] += 1
                self.buf.clear()
                self.discarding = True
        return [m for m in out if m is not None]

    def _line(self, raw: bytes) -> AtMessage:
        self.counters["lines"] += 1
        if any(c < 0x20 or c > 0x7E for c in raw):
            self.counters["noise"] += 1
            return AtMalformed(line=raw.decode("latin-1"), reason="binary noise")
        msg = decode_line(raw.decode("ascii"))
        if isinstance(msg, AtMalformed):
            self.counters["malformed"] += 1
        return msg
