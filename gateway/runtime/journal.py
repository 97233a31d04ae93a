"""The raw-traffic journal: every byte read from the radio, with monotonic timestamps.

File format: ``b"ZLJ1"`` then records ``<u64 ns> <u32 length> <bytes>`` (little-endian). Files
rotate at ``max_bytes`` to ``raw.journal.1`` ... ``.N``; the oldest is deleted. ``zigloc replay``
feeds a journal back through the same pipeline as the live daemon.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

MAGIC = b"ZLJ1"
RECORD = struct.Struct("<QI")


class Journal:
    def __init__(self, path: Path, max_bytes: int, files: int) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.files = files
        self.f: BinaryIO | None = None
        self.size = 0
        self.rotations = 0
        self.errors = 0

    def _open(self) -> BinaryIO:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = self.path.open("ab")
        if f.tell() == 0:
            f.write(MAGIC)
        self.size = f.tell()
        return f

    def write(self, t_ns: int, data: bytes) -> None:
        try:
            if self.f is None:
                self.f = self._open()
            if self.size + RECORD.size + len(data) > self.max_bytes:
                self._rotate()
            assert self.f is not None
            self.f.write(RECORD.pack(t_ns, len(data)))
            self.f.write(data)
            self.size += RECORD.size + len(data)
        except OSError:
            self.errors += 1

    def flush(self) -> None:
        if self.f:
            self.f.flush()

    def _rotate(self) -> None:
        assert self.f is not None
        self.f.close()
        for i in range(self.files - 1, 0, -1):
            src = self.path.with_name(f"{self.path.name}.{i}")
            if src.exists():
                if i + 1 >= self.files:
                    src.unlink()
                else:
                    src.rename(self.path.with_name(f"{self.path.name}.{i + 1}"))
        if self.files > 1:
            self.path.rename(self.path.with_name(f"{self.path.name}.1"))
        else:
            self.path.unlink()
        self.rotations += 1
        self.f = self._open()

    def close(self) -> None:
        if self.f:
            self.f.close()
            self.f = None


def read_journal(path: Path) -> Iterator[tuple[int, bytes]]:
    with path.open("rb") as f:
        if f.read(4) != MAGIC:
            raise ValueError(f"{path} is not a zigloc journal (bad magic)")
        while True:
            head = f.read(RECORD.size)
            if len(head) < RECORD.size:
                return
            t, n = RECORD.unpack(head)
            data = f.read(n)
            if len(data) < n:
                return
            yield t, data
