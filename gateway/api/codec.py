"""The socket API's wire format, sans-I/O: bytes in, requests out; objects in, bytes out.

A connection is JSON lines (newline-delimited, at most ``max_line_bytes`` a line with its
newline) unless its first byte opens a msgpack map (fixmap 0x80-0x8f, map16 0xde, map32 0xdf):
then both directions are msgpack. A JSON line that starts with ``{`` is an object; anything
else is a bare class word (``status``), for typing into socat. Over-long lines are dropped
whole and answered once; malformed msgpack is answered and the buffer dropped; nothing here
raises on bad input, and nothing closes the connection.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import msgpack

from gateway.api.schema import REQUEST_CLASSES

MSGPACK_MAP_FIRST_BYTES = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
MSGPACK_BUFFER_LINES = 4  # a msgpack request may use 4 lines' worth of buffer


@dataclass(frozen=True, slots=True)
class Request:
    """A well-formed request: ``cls`` upper-case, one of ``REQUEST_CLASSES``."""

    cls: str
    fields: dict[str, Any]


@dataclass(frozen=True, slots=True)
class BadRequest:
    """Input that is not a request; ``counter`` names what to count (``bad_requests``,
    ``overlong``); ``message`` is the ERROR text for the client."""

    counter: str
    message: str


Input = Request | BadRequest


# ``json.dumps(obj, separators=(",", ":"))`` builds an encoder at every call; one is kept.
_JSON = json.JSONEncoder(separators=(",", ":"))


def encode(obj: dict[str, Any], use_msgpack: bool) -> bytes:
    if use_msgpack:
        return msgpack.packb(obj, use_bin_type=True)
    return (_JSON.encode(obj) + "\n").encode()


def classify(obj: Any) -> Request | BadRequest:
    """A decoded JSON/msgpack value -> a request, or why it is not one."""
    if not isinstance(obj, dict) or not isinstance(obj.get("class"), str):
        return BadRequest("bad_requests", 'a request is a JSON object with a "class"')
    cls = obj["class"].strip().lstrip("?").upper()
    if cls not in REQUEST_CLASSES:
        return BadRequest(
            "bad_requests",
            f"Unrecognized request '{obj['class']}'; one of " + ", ".join(REQUEST_CLASSES),
        )
    return Request(cls, {**obj, "class": cls})


class RequestDecoder:
    """Feed it what the client sent; it returns what that was, in order."""

    def __init__(self, max_line_bytes: int = 4096) -> None:
        self.max_line_bytes = max_line_bytes
        self.msgpack: bool | None = None  # undecided until the first byte
        self._buf = bytearray()
        self._discarding = False  # inside an over-long line, up to its newline
        self._unpacker: msgpack.Unpacker | None = None

    def _new_unpacker(self) -> msgpack.Unpacker:
        # strict_map_key=False: a map with integer keys is a bad request (answered), not a
        # corrupt stream (closed).
        return msgpack.Unpacker(
            raw=False,
            strict_map_key=False,
            max_buffer_size=self.max_line_bytes * MSGPACK_BUFFER_LINES,
        )

    def _overlong(self) -> BadRequest:
        return BadRequest("overlong", f"request longer than {self.max_line_bytes} bytes")

    def feed(self, data: bytes) -> list[Input]:
        if not data:
            return []
        if self.msgpack is None:
            self.msgpack = data[0] in MSGPACK_MAP_FIRST_BYTES
            if self.msgpack:
                self._unpacker = self._new_unpacker()
        return self._feed_msgpack(data) if self.msgpack else self._feed_lines(data)

    def _feed_msgpack(self, data: bytes) -> list[Input]:
        assert self._unpacker is not None
        out: list[Input] = []
        try:
            self._unpacker.feed(data)
        except msgpack.BufferFull:
            self._unpacker = self._new_unpacker()
            return [self._overlong()]
        try:
            for obj in self._unpacker:
                out.append(classify(obj if isinstance(obj, dict) else {"class": obj}))
        except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
            # Garbage (or a map past the limits): answer it, forget what is buffered, go on
            # with the next bytes. The connection stays; a flood costs one reply per chunk.
            self._unpacker = self._new_unpacker()
            out.append(BadRequest("bad_requests", f"malformed msgpack: {exc}"))
        return out

    def _feed_lines(self, data: bytes) -> list[Input]:
        out: list[Input] = []
        self._buf += data
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if not self._discarding and len(self._buf) > self.max_line_bytes:
                    self._discarding = True
                    out.append(self._overlong())
                if self._discarding:
                    self._buf.clear()
                return out
            line = bytes(self._buf[: i + 1])
            del self._buf[: i + 1]
            if self._discarding:
                self._discarding = False
                continue
            if len(line) > self.max_line_bytes:
                out.append(self._overlong())
                continue
            item = self._line(line)
            if item is not None:
                out.append(item)

    def finish(self) -> list[Input]:
        """End of input: a last line without its newline still counts."""
        if self.msgpack or self._discarding or not self._buf.strip():
            return []
        line, self._buf = bytes(self._buf), bytearray()
        item = self._line(line)
        return [item] if item is not None else []

    @staticmethod
    def _line(line: bytes) -> Input | None:
        text = line.decode("utf-8", errors="replace").strip()
        if not text:
            return None
        if not text.startswith("{"):
            return classify({"class": text})
        try:
            return classify(json.loads(text))
        except json.JSONDecodeError as exc:
            return BadRequest("bad_requests", f"malformed JSON: {exc.msg} at column {exc.colno}")
        except RecursionError:
            return BadRequest("bad_requests", "malformed JSON: nested too deeply")
