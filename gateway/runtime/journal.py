"""The raw-traffic journal: every byte read from the radio, with monotonic timestamps.

File format: ``b"ZLJ1"`` then records ``<u64 ns> <u32 length> <bytes>`` (little-endian). Files
rotate at ``max_bytes`` to ``raw.journal.1`` ... ``.N``; the oldest is deleted. ``zigloc replay``
feeds a journal back through the same pipeline as the live daemon.

A ``kill -9`` can leave a torn last record. The writer cuts the file back to its last complete
record before it appends (so a restart never writes after a torn one), and writes each record
in one call. The reader replays every complete record; where a record is implausible (a length
over ``MAX_RECORD_BYTES``, time running backwards) it skips forward to the next plausible one
and reports what it skipped.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

MAGIC = b"ZLJ1"
RECORD = struct.Struct("<QI")
MAX_RECORD_BYTES = 1 << 16  # one serial read is at most a few KiB
MAX_GAP_NS = 7 * 86400 * 10**9  # a record more than a week after the previous one is not one


def complete_length(data: bytes) -> int:
    """The length of ``data`` up to the end of its last complete record (magic included)."""
    pos, n = len(MAGIC), len(data)
    while pos + RECORD.size <= n:
        _, size = RECORD.unpack_from(data, pos)
        if size > MAX_RECORD_BYTES or pos + RECORD.size + size > n:
            break
        pos += RECORD.size + size
    return pos


class Journal:
    def __init__(self, path: Path, max_bytes: int, files: int) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.files = files
        self.f: BinaryIO | None = None
        self.size = 0
        self.rotations = 0
        self.errors = 0
        self.truncated = 0  # bytes of torn records cut off at open

    def _open(self) -> BinaryIO:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size:
            data = self.path.read_bytes()
            keep = complete_length(data) if data.startswith(MAGIC) else 0
            if keep < len(data):  # a torn record (kill -9), or not a journal: cut it off
                self.truncated += len(data) - keep
                with self.path.open("r+b") as f:
                    f.truncate(keep)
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
            self.f.write(RECORD.pack(t_ns, len(data)) + data)  # one write: no torn header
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


class JournalReader:
    """Iterate a journal's complete records; ``skipped`` counts bytes that were not one
    (torn or misaligned records), ``records`` what was read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records = 0
        self.skipped = 0  # bytes that were not part of a complete record
        self.gaps = 0  # places where reading had to skip to find the next record

    def __iter__(self) -> Iterator[tuple[int, bytes]]:
        data = self.path.read_bytes()
        if not data:
            return
        if not data.startswith(MAGIC):
            raise ValueError(f"{self.path} is not a zigloc journal (bad magic)")
        pos, n, last_t, in_gap = len(MAGIC), len(data), None, False
        while pos + RECORD.size <= n:
            t, size = RECORD.unpack_from(data, pos)
            plausible = size <= MAX_RECORD_BYTES and pos + RECORD.size + size <= n
            if plausible and last_t is not None:
                plausible = last_t - 10**9 <= t <= last_t + MAX_GAP_NS
            if not plausible:
                pos += 1  # resynchronise on the next plausible record header
                self.skipped += 1
                self.gaps += not in_gap
                in_gap = True
                continue
            in_gap = False
            start = pos + RECORD.size
            yield t, data[start : start + size]
            self.records += 1
            last_t = t
            pos = start + size
        if n > pos:
            self.skipped += n - pos
            self.gaps += not in_gap


def read_journal(path: Path) -> Iterator[tuple[int, bytes]]:
    yield from JournalReader(path)
