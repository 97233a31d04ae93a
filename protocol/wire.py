"""Wire types for ZNP payloads: little-endian integers, EUI64, length-prefixed bytes and lists.

Each type knows its width from its name (``U8``, ``U16``...) and offers ``encode(value) -> bytes``
and ``decode(data, offset) -> (value, new_offset)``. Decoding a short buffer raises
:class:`PayloadError`; callers (the command table) turn that into a raw-frame reason, never an
exception out of the parser.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any, Protocol


class PayloadError(ValueError):
    """A payload does not fit the layout it claims (remote error: count it, keep running)."""


class WireType(Protocol):
    name: str

    def encode(self, value: Any) -> bytes: ...

    def decode(self, data: bytes, offset: int) -> tuple[Any, int]: ...

    def example(self, rng: random.Random) -> Any: ...


@dataclass(frozen=True, slots=True)
class UInt:
    """Unsigned little-endian integer of ``size`` bytes."""

    size: int
    name: str

    def encode(self, value: Any) -> bytes:
        v = int(value)
        if not 0 <= v < 1 << (8 * self.size):
            raise ValueError(f"{self.name} out of range: {v}")
        return v.to_bytes(self.size, "little")

    def decode(self, data: bytes, offset: int) -> tuple[int, int]:
        end = offset + self.size
        if end > len(data):
            raise PayloadError(f"{self.name} needs {self.size} bytes at offset {offset}")
        return int.from_bytes(data[offset:end], "little"), end

    def example(self, rng: random.Random) -> int:
        return rng.randrange(1 << (8 * self.size))


@dataclass(frozen=True, slots=True)
class Choice:
    """A u8 with a closed set of meanings (an address mode, a boolean, option bits): decoded
    leniently like any u8, ``values`` documents them and draws the examples."""

    values: tuple[int, ...]
    name: str

    def encode(self, value: Any) -> bytes:
        return U8.encode(value)

    def decode(self, data: bytes, offset: int) -> tuple[int, int]:
        return U8.decode(data, offset)

    def example(self, rng: random.Random) -> int:
        return rng.choice(self.values)


U8 = UInt(1, "uint8")
U16 = UInt(2, "uint16")
U32 = UInt(4, "uint32")


@dataclass(frozen=True, slots=True)
class Eui64:
    """IEEE address, 8 bytes LSB first on the wire, ``"00:12:4b:..."`` (MSB first) in Python."""

    name: str = "eui64"

    def encode(self, value: Any) -> bytes:
        raw = bytes.fromhex(str(value).replace(":", ""))
        if len(raw) != 8:
            raise ValueError(f"EUI64 needs 8 bytes: {value!r}")
        return raw[::-1]

    def decode(self, data: bytes, offset: int) -> tuple[str, int]:
        end = offset + 8
        if end > len(data):
            raise PayloadError(f"eui64 needs 8 bytes at offset {offset}")
        return ":".join(f"{b:02x}" for b in data[offset:end][::-1]), end

    def example(self, rng: random.Random) -> str:
        return ":".join(f"{rng.randrange(256):02x}" for _ in range(8))


EUI64 = Eui64()


@dataclass(frozen=True, slots=True)
class LenBytes:
    """Bytes preceded by a length of ``len_size`` bytes (u8 for most MT payloads)."""

    len_size: int = 1
    name: str = "bytes"
    max_len: int = 240

    def encode(self, value: Any) -> bytes:
        raw = bytes(value)
        return len(raw).to_bytes(self.len_size, "little") + raw

    def decode(self, data: bytes, offset: int) -> tuple[bytes, int]:
        if offset + self.len_size > len(data):
            raise PayloadError(f"{self.name} length missing at offset {offset}")
        n = int.from_bytes(data[offset : offset + self.len_size], "little")
        start = offset + self.len_size
        if start + n > len(data):
            raise PayloadError(f"{self.name} claims {n} bytes, {len(data) - start} present")
        return bytes(data[start : start + n]), start + n

    def example(self, rng: random.Random) -> bytes:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))


@dataclass(frozen=True, slots=True)
class CountedList:
    """A u8 count followed by that many items of ``item``."""

    item: Any
    name: str = "list"
    max_items: int = 16

    def encode(self, value: Any) -> bytes:
        items = list(value)
        return bytes([len(items)]) + b"".join(self.item.encode(v) for v in items)

    def decode(self, data: bytes, offset: int) -> tuple[list[Any], int]:
        if offset >= len(data):
            raise PayloadError(f"{self.name} count missing at offset {offset}")
        n = data[offset]
        offset += 1
        out = []
        for _ in range(n):
            v, offset = self.item.decode(data, offset)
            out.append(v)
        return out, offset

    def example(self, rng: random.Random) -> list[Any]:
        return [self.item.example(rng) for _ in range(rng.randrange(0, 4))]


@dataclass(frozen=True, slots=True)
class Struct:
    """A fixed sequence of named fields, decoded to a dict (e.g. an LQI neighbour record)."""

    fields: tuple[tuple[str, Any], ...]
    name: str = "struct"

    def encode(self, value: Any) -> bytes:
        return b"".join(t.encode(value[k]) for k, t in self.fields)

    def decode(self, data: bytes, offset: int) -> tuple[dict[str, Any], int]:
        out: dict[str, Any] = {}
        for k, t in self.fields:
            out[k], offset = t.decode(data, offset)
        return out, offset

    def example(self, rng: random.Random) -> dict[str, Any]:
        return {k: t.example(rng) for k, t in self.fields}


@dataclass(frozen=True, slots=True)
class RestBytes:
    """All remaining payload bytes (e.g. a raw C struct the firmware writes with sizeof)."""

    name: str = "rest"

    def encode(self, value: Any) -> bytes:
        return bytes(value)

    def decode(self, data: bytes, offset: int) -> tuple[bytes, int]:
        return bytes(data[offset:]), len(data)

    def example(self, rng: random.Random) -> bytes:
        return bytes(rng.randrange(256) for _ in range(rng.choice((28, 36))))
