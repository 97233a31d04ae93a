"""MCAP files of the Foxglove channels (the ``mcap`` package's writer): one file
(``McapFile``, used by ``zigloc export`` and ``zigloc record``) and the daemon's rotating
recorder (``RotatingRecorder``, ``[record] mcap = "DIR"``).

Files are chunked (zstd) and flushed after every batch, so a ``kill -9`` leaves a file that
the ``mcap`` package's stream reader reads up to its last complete chunk (no summary, no
footer); a clean close writes the summary. The recorder writes on its own thread behind a
bounded queue (drops counted): the event loop never waits for the disk. A write that fails
(a full disk) is logged once, recording stops and the daemon goes on.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, BinaryIO

import structlog
from mcap.writer import CompressionType, Writer

from gateway.api.schema import RELEASE
from gateway.core.counters import Counters
from gateway.outputs.foxglove.schemas import ChannelSchema

log = structlog.get_logger("zigloc.record")

FILE_PREFIX = "zigloc-"
RECORDER_COUNTERS = ("written", "dropped", "files", "rotations", "write_errors", "bytes")


def name_thread(name: str) -> None:
    """Give the calling thread an OS name (``/proc/<pid>/task/<tid>/comm``, at most 15
    bytes), so its CPU time can be told apart from the daemon's other threads. Linux only;
    elsewhere nothing happens."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


class McapFile:
    """One MCAP file being written; each schema and channel is registered on first use."""

    def __init__(self, path: Path, chunk_bytes: int = 128 * 1024) -> None:
        self.path = path
        self.f: BinaryIO = path.open("wb")
        self.w = Writer(self.f, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self.w.start(profile="", library=f"zigloc {RELEASE}")
        self._schemas: dict[ChannelSchema, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.opened = time.monotonic()

    def write(self, topic: str, schema: ChannelSchema, data: bytes, log_ns: int) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self.w.register_schema(schema.name, schema.encoding, schema.data)
                self._schemas[schema] = sid
            cid = self.w.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        self.w.add_message(cid, log_time=log_ns, data=data, publish_time=log_ns)
        self.messages += 1

    def flush(self) -> None:
        self.f.flush()

    def size(self) -> int:
        return self.f.tell()

    def close(self) -> None:
        try:
            self.w.finish()
        finally:
            self.f.close()


def check_writable(directory: Path) -> None:
    """Make ``directory`` and check a file can be created there; ``OSError`` (one line)
    names it when not."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".{FILE_PREFIX}probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OSError(
            f"record.mcap {str(directory)!r} is not writable: {exc.strerror or exc}"
        ) from None


class RotatingRecorder:
    """``zigloc-<UTC time>.mcap`` files in ``directory``: a new one when the current one
    reaches ``file_bytes`` or ``file_age_s``; at most ``keep_files`` kept (oldest deleted)."""

    def __init__(self, directory: Path, cfg: Any) -> None:
        self.dir = directory
        self.cfg = cfg
        self.queue: deque[tuple[str, ChannelSchema, bytes, int]] = deque()
        self.cv = threading.Condition()
        self.counters = Counters(RECORDER_COUNTERS)
        self.file: McapFile | None = None
        self.failed: str | None = None  # why recording stopped
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="zigloc-record", daemon=True)

    def start(self) -> None:
        check_writable(self.dir)
        self._thread.start()
        log.info("recording", directory=str(self.dir))

    def wants(self, topic: str) -> bool:
        return self.failed is None

    def write(self, topic: str, schema: ChannelSchema, data: bytes, log_ns: int) -> None:
        """Queue one message (any thread); dropped and counted when the queue is full."""
        with self.cv:
            if len(self.queue) >= self.cfg.queue:
                self.counters["dropped"] += 1
                return
            self.queue.append((topic, schema, data, log_ns))
            self.cv.notify()

    def stop(self) -> None:
        with self.cv:
            self._stop = True
            self.cv.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.counters, "queued": len(self.queue)}
        if self.file is not None:
            out["file"] = str(self.file.path)
        if self.failed:
            out["stopped"] = self.failed
        return out

    def _run(self) -> None:
        name_thread("zigloc-record")
        while True:
            with self.cv:
                while not self.queue and not self._stop:
                    self.cv.wait(timeout=1.0)
                batch = list(self.queue)
                self.queue.clear()
                stop = self._stop
            if batch and self.failed is None:
                self._write(batch)
            if stop:
                break
        self._close_file()

    def _write(self, batch: list[tuple[str, ChannelSchema, bytes, int]]) -> None:
        try:
            for topic, schema, data, log_ns in batch:
                f = self._current()
                f.write(topic, schema, data, log_ns)
                self.counters["written"] += 1
            if self.file is not None:
                self.file.flush()
                self.counters["bytes"] = self.file.size()
        except OSError as exc:  # a full disk, a removed directory: stop, keep the daemon
            self.counters["write_errors"] += 1
            self.failed = exc.strerror or str(exc)
            log.error("recording_stopped", error=self.failed, directory=str(self.dir),
                      unlimited=True)  # fmt: skip
            self.file = None  # its chunks so far stay readable

    def _current(self) -> McapFile:
        f = self.file
        if f is not None and (
            f.size() >= self.cfg.file_bytes or time.monotonic() - f.opened >= self.cfg.file_age_s
        ):
            self._close_file()
            self.counters["rotations"] += 1
            f = None
        if f is None:
            name = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = self.dir / f"{FILE_PREFIX}{name}-{self.counters['files']:04d}.mcap"
            f = self.file = McapFile(path, self.cfg.chunk_bytes)
            self.counters["files"] += 1
            self._prune()
        return f

    def _close_file(self) -> None:
        if self.file is not None:
            try:
                self.file.close()
            except OSError as exc:
                log.warning("recording_close_failed", error=str(exc), file=str(self.file.path))
            self.file = None

    def _prune(self) -> None:
        files = sorted(self.dir.glob(f"{FILE_PREFIX}*.mcap"))
        for old in files[: max(0, len(files) - self.cfg.keep_files)]:
            try:
                old.unlink()
            except OSError as exc:
                log.warning("recording_prune_failed", error=str(exc), file=str(old))
