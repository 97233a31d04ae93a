"""The raw-traffic journal: every byte read from the radio, with monotonic timestamps.

File format: ``b"ZLJ1"`` then records ``<u64 ns> <u32 length> <bytes>`` (little-endian). Files
rotate at ``max_bytes`` to ``raw.journal.1`` ... ``.N``; the oldest is deleted. ``zigloc replay``
feeds a journal back through the same pipeline as the live daemon.

A ``kill -9`` can leave a torn last record. The writer cuts the file back to its last complete
record before it appends (so a restart never writes after a torn one), and writes each record
in one call. The reader replays every complete record; where a record is implausible (a length
over ``MAX_RECORD_BYTES``, time running backwards) it skips forward to the next plausible one
and reports what it skipped.

A write that fails (a full disk: ``ENOSPC``) suspends the journal: the file is closed (a torn
record it left is cut off when it is opened again), records are dropped and counted, and every
``retry_s``, once the disk has ``RESUME_FREE_BYTES`` free, one is tried again; the first that
succeeds resumes it. Failures and the resume
are reported to a ``StateHealth`` (logged once per change of state). ``close`` never raises.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from gateway.runtime.disk import StateHealth

MAGIC = b"ZLJ1"
RECORD = struct.Struct("<QI")
MAX_RECORD_BYTES = 1 << 16  # one serial read is at most a few KiB
MAX_GAP_NS = 7 * 86400 * 10**9  # a record more than a week after the previous one is not one
RETRY_S = 5.0  # a suspended journal tries to write again this often
RESUME_FREE_BYTES = 16 * 1024  # ... once the disk has this much room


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
    def __init__(
        self,
        path: Path,
        max_bytes: int,
        files: int,
        health: StateHealth | None = None,
        retry_s: float = RETRY_S,
    ) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.files = files
        self.health = health or StateHealth()
        self.retry_s = retry_s
        self.f: BinaryIO | None = None
        self.size = 0
        self.rotations = 0
        self.errors = 0
        self.truncated = 0  # bytes of torn records cut off at open
        self.suspended_until: float | None = None  # monotonic s; None: writing

    def _open(self) -> BinaryIO:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size:
            data = self.path.read_bytes()
            keep = complete_length(data) if data.startswith(MAGIC) else 0
            if keep < len(data):  # a torn record (kill -9, a full disk), or not a journal
                self.truncated += len(data) - keep
                with self.path.open("r+b") as f:
                    f.truncate(keep)
        f = self.path.open("ab")
        if f.tell() == 0:
            f.write(MAGIC)
        self.size = f.tell()
        return f

    def write(self, t_ns: int, data: bytes) -> None:
        record = RECORD.pack(t_ns, len(data)) + data  # one write: no torn header
        if self.suspended_until is not None and not self._may_resume():
            self.health.dropped("journal", len(record))
            return
        try:
            if self.f is None:
                self.f = self._open()
            if self.size + len(record) > self.max_bytes:
                self._rotate()
            assert self.f is not None
            self.f.write(record)
            self.size += len(record)
            if self.suspended_until is not None:
                self.f.flush()  # resumed only once the disk took it
                self.suspended_until = None
                self.health.ok("journal", str(self.path))
        except OSError as exc:
            self._suspend(exc, len(record))

    def _may_resume(self) -> bool:
        """Whether to try writing again: the retry time has come and the disk has room for
        more than a few records (so a nearly full disk does not flap between the states)."""
        now = time.monotonic()
        assert self.suspended_until is not None
        if now < self.suspended_until:
            return False
        try:
            st = os.statvfs(self.path.parent)
            room = st.f_bavail * st.f_frsize >= RESUME_FREE_BYTES
        except OSError:
            room = False
        if not room:
            self.suspended_until = now + self.retry_s
        return room

    def _suspend(self, exc: OSError, dropped: int) -> None:
        self.errors += 1
        self._discard()
        self.suspended_until = time.monotonic() + self.retry_s
        self.health.failed("journal", exc, str(self.path), dropped)

    def _discard(self) -> None:
        """Close the file; buffered bytes that cannot be written are lost (and cut off as a
        torn record when the file is opened again)."""
        f, self.f = self.f, None
        if f is not None:
            with contextlib.suppress(OSError):  # close() closes even when its flush fails
                f.close()

    def flush(self) -> None:
        if self.f:
            try:
                self.f.flush()
            except OSError as exc:
                self._suspend(exc, 0)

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
        """Flush and close; a failure is reported like a failed write, never raised."""
        self.flush()
        self._discard()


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
