"""The pose history: every published mode-3 pose (at most one per robot per
``min_interval_s``) in an embedded SQLite database in the state directory.

Rows are ``(robot, t_ms, x_mm, y_mm, yaw_mrad, sx_dmm, sy_dmm, rho_pm, syaw_mrad)``: Unix time in
ms, map-frame position in mm, yaw in mrad, the position's standard deviations (0.1 mm) and
correlation (per mille), the yaw's standard deviation (mrad). Small integers keep a row near
30 bytes. The table's key is ``(robot, t_ms)`` (``WITHOUT ROWID``): the one index serves "one
robot from T0 to T1" and "each robot at T"; a ``robots`` table lists who is in it.

Writes: the bus callback (event loop) only thins and appends to a buffer (a row is built only
for a pose that is kept); ``flush()`` (every
``batch_interval_s``) hands the buffer as one batch to the writer thread, which inserts it in
one transaction (WAL, ``synchronous=NORMAL``): a kill -9 loses at most the batch not yet
committed. The writer thread also opens the database (a corrupt file is renamed ``.bad`` and a
new one started), and deletes rows older than ``max_age_h`` or past ``max_bytes``. A write
that fails (full disk, read-only directory) is logged once, counted, and the batch dropped;
live poses never wait for the history.

Queries run on a read-only connection of the caller's thread, bounded by
``max_rows_per_query``.
"""

from __future__ import annotations

import contextlib
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import structlog

from gateway.api import schema
from gateway.config import HistoryConfig
from gateway.core.counters import Counters
from gateway.core.timespec import parse_time

log = structlog.get_logger("zigloc.history")

SCHEMA = (
    "CREATE TABLE IF NOT EXISTS poses (robot INTEGER NOT NULL, t_ms INTEGER NOT NULL, "
    "x_mm INTEGER, y_mm INTEGER, yaw_mrad INTEGER, sx_dmm INTEGER, sy_dmm INTEGER, "
    "rho_pm INTEGER, syaw_mrad INTEGER, PRIMARY KEY (robot, t_ms)) WITHOUT ROWID",
    "CREATE TABLE IF NOT EXISTS robots (robot INTEGER PRIMARY KEY, first_ms INTEGER, "
    "last_ms INTEGER)",
)
INSERT = "INSERT OR REPLACE INTO poses VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
UPSERT_ROBOT = (
    "INSERT INTO robots VALUES (?, ?, ?) ON CONFLICT(robot) DO UPDATE SET "
    "first_ms = min(first_ms, excluded.first_ms), last_ms = max(last_ms, excluded.last_ms)"
)
COLUMNS = "robot, t_ms, x_mm, y_mm, yaw_mrad, sx_dmm, sy_dmm, rho_pm, syaw_mrad"
QUEUE_BATCHES = 64  # batches waiting for the writer; past this a batch is dropped (counted)
PRUNE_PERIOD_S = 60.0
REOPEN_PERIOD_S = 30.0
SIZE_PRUNE_FRACTION = 0.1  # past max_bytes, the oldest tenth of the time span goes
AT_LOOKBACK_S = 3600.0  # --at T: a robot's newest row at most this old counts
HISTORY_COUNTERS = (
    "rows_offered",
    "rows_thinned",
    "rows_written",
    "batches_written",
    "batches_dropped",
    "rows_dropped",
    "write_errors",
    "open_errors",
    "corrupt_set_aside",
    "rows_pruned",
    "queries",
    "cpu_loop_us",  # CPU time of add/record/flush on the caller's thread (the event loop), us
    "cpu_writer_us",  # CPU time of the writer thread, us
)
Row = tuple[int, int, int, int, int, int, int, int, int]


def pose_row(pose: dict[str, Any], wall_t: float) -> Row | None:
    """A ``POSE`` (mode 3) at Unix time ``wall_t`` -> a row; None if it has no position."""
    if pose.get("mode") != 3 or "x" not in pose:
        return None
    cov = pose.get("cov") or [0.0] * 9
    sx, sy = math.sqrt(max(cov[0], 0.0)), math.sqrt(max(cov[4], 0.0))
    rho = cov[1] / (sx * sy) if sx > 0 and sy > 0 else 0.0
    return (
        int(pose["robot"]),
        round(wall_t * 1000),
        round(pose["x"] * 1000),
        round(pose["y"] * 1000),
        round(pose["yaw"] * 1000),
        round(sx * 10000),
        round(sy * 10000),
        round(max(-1.0, min(1.0, rho)) * 1000),
        round(math.sqrt(max(cov[8], 0.0)) * 1000),
    )


def row_object(r: tuple[Any, ...]) -> dict[str, Any]:
    """A stored row -> a ``HISTORY`` pose: Unix ``time`` s, ``x``/``y`` m, ``yaw`` rad, ``cov``
    the 2x2 position covariance m^2 row-major, ``yaw_sd`` rad."""
    rid, t_ms, x, y, yaw, sx, sy, rho, syaw = r
    sxy = rho * sx * sy / 1e11  # (0.1 mm)^2 x per mille -> m^2
    return {"robot": rid, "time": t_ms / 1000, "x": x / 1000, "y": y / 1000, "yaw": yaw / 1000,
            "cov": [sx * sx / 1e8, sxy, sxy, sy * sy / 1e8], "yaw_sd": syaw / 1000}  # fmt: skip


class _Writer(threading.Thread):
    """Owns the read-write connection: opens, inserts batches, prunes."""

    def __init__(self, store: HistoryStore) -> None:
        super().__init__(name="history-writer", daemon=True)
        self.store = store
        self.db: sqlite3.Connection | None = None
        self.failing: str | None = None  # the error being suppressed (logged once)
        self.next_open = 0.0
        self.next_prune = 0.0

    def run(self) -> None:
        s = self.store
        while True:
            batch = s.batches.get()
            if batch is None:
                break
            c0 = time.thread_time()
            self._write(batch)
            s.counters["cpu_writer_us"] += round((time.thread_time() - c0) * 1e6)
            s.batches.task_done()
        if self.db is not None:  # a last pass of the bounds, then close
            with contextlib.suppress(sqlite3.Error):
                s.counters["rows_pruned"] += prune(self.db, s.cfg, s.clock())
                self.db.close()
        s.batches.task_done()

    def _fail(self, what: str, exc: BaseException, rows: int) -> None:
        s = self.store
        s.counters["write_errors" if what == "write" else "open_errors"] += 1
        s.counters["rows_dropped"] += rows
        msg = f"{what}: {exc}"
        if self.failing != msg:
            self.failing = msg
            log.error("history_unavailable", path=str(s.path), error=msg, rows_lost=rows)

    def _write(self, batch: list[Row]) -> None:
        s = self.store
        if self.db is None:
            if time.monotonic() < self.next_open:
                s.counters["rows_dropped"] += len(batch)
                return
            try:
                self.db = s.open_for_writing()
            except (sqlite3.Error, OSError) as exc:
                self.next_open = time.monotonic() + REOPEN_PERIOD_S
                self._fail("open", exc, len(batch))
                return
        try:
            with self.db:
                self.db.executemany(INSERT, batch)
                span: dict[int, list[int]] = {}
                for r in batch:
                    lo_hi = span.setdefault(r[0], [r[1], r[1]])
                    lo_hi[0], lo_hi[1] = min(lo_hi[0], r[1]), max(lo_hi[1], r[1])
                self.db.executemany(UPSERT_ROBOT, [(k, v[0], v[1]) for k, v in span.items()])
        except sqlite3.DatabaseError as exc:
            corrupt = not isinstance(exc, sqlite3.OperationalError)
            self._fail("write", exc, len(batch))
            if corrupt:  # SQLITE_CORRUPT / NOTADB mid-run: set it aside, start again
                with contextlib.suppress(sqlite3.Error):
                    self.db.close()
                self.db = None
            return
        if self.failing is not None:
            log.info("history_recovered", path=str(s.path), after=self.failing)
            self.failing = None
        s.counters["rows_written"] += len(batch)
        s.counters["batches_written"] += 1
        if time.monotonic() >= self.next_prune:
            self.next_prune = time.monotonic() + PRUNE_PERIOD_S
            with contextlib.suppress(sqlite3.Error):
                s.counters["rows_pruned"] += prune(self.db, s.cfg, s.clock())


def prune(db: sqlite3.Connection, cfg: HistoryConfig, now: float) -> int:
    """Delete rows older than ``max_age_h``, then the oldest tenth of the time span while the
    used pages exceed ``max_bytes``; returns the rows deleted."""
    deleted = 0
    robots = [r[0] for r in db.execute("SELECT robot FROM robots")]
    cutoff = round((now - cfg.max_age_h * 3600) * 1000)
    for _ in range(20):
        with db:
            for rid in robots:
                deleted += db.execute(
                    "DELETE FROM poses WHERE robot = ? AND t_ms < ?", (rid, cutoff)
                ).rowcount
            db.execute("UPDATE robots SET first_ms = max(first_ms, ?)", (cutoff,))
        if used_bytes(db) <= cfg.max_bytes:
            break
        lo, hi = db.execute("SELECT min(first_ms), max(last_ms) FROM robots").fetchone()
        if lo is None or hi is None or hi <= lo:
            break
        cutoff = round(lo + (hi - lo) * SIZE_PRUNE_FRACTION) + 1
    return deleted


def used_bytes(db: sqlite3.Connection) -> int:
    """Bytes in pages that hold data (the file can be larger: freed pages are reused)."""
    pages = db.execute("PRAGMA page_count").fetchone()[0]
    free = db.execute("PRAGMA freelist_count").fetchone()[0]
    size = db.execute("PRAGMA page_size").fetchone()[0]
    return int((pages - free) * size)


class HistoryStore:
    def __init__(
        self,
        path: Path,
        cfg: HistoryConfig,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.path = path
        self.cfg = cfg
        self.clock = clock
        self.counters = Counters(HISTORY_COUNTERS)
        self.batches: queue.Queue[list[Row] | None] = queue.Queue(QUEUE_BATCHES)
        self._buffer: list[Row] = []
        self._last_t: dict[int, float] = {}
        self._held: dict[int, tuple[dict[str, Any], float]] = {}  # newest thinned (pose, t)
        self._reader: sqlite3.Connection | None = None
        self._reader_ino = 0
        self._lock = threading.Lock()  # one query at a time on the read connection
        self._writer = _Writer(self)

    # --- the event loop's side ----------------------------------------------------------
    def start(self) -> None:
        self._writer.start()

    def add(self, poses: Iterable[dict[str, Any]], wall_now: float | None = None) -> None:
        """Buffer the mode-3 poses of one publish at Unix time ``wall_now`` (thinned to
        ``min_interval_s`` per robot)."""
        c0 = time.thread_time()
        now = self.clock() if wall_now is None else wall_now
        for p in poses:
            self._offer(p, now)
        self.counters["cpu_loop_us"] += round((time.thread_time() - c0) * 1e6)

    def record(self, poses: Iterable[dict[str, Any]], wall_now: float, clock_scale: float) -> None:
        """Buffer the poses of one publish, each at its own Unix time: ``wall_now`` less its
        ``age`` (fleet s) over ``clock_scale`` (fleet s per wall s)."""
        c0 = time.thread_time()
        for p in poses:
            self._offer(p, wall_now - p.get("age", 0.0) / clock_scale)
        self.counters["cpu_loop_us"] += round((time.thread_time() - c0) * 1e6)

    def _offer(self, p: dict[str, Any], now: float) -> None:
        if p.get("mode") != 3 or "x" not in p:
            return
        self.counters["rows_offered"] += 1
        rid = int(p["robot"])
        if now - self._last_t.get(rid, -math.inf) < self.cfg.min_interval_s:
            self.counters["rows_thinned"] += 1
            self._held[rid] = (p, now)  # the newest one is kept back for flush()
            return
        row = pose_row(p, now)
        if row is None:
            return
        self._last_t[rid] = now
        self._held.pop(rid, None)
        self._buffer.append(row)

    def flush(self, wall_now: float | None = None) -> int:
        """Hand the buffered rows to the writer as one batch; returns how many. A robot's
        newest thinned pose is added once its interval has passed, so the last pose before a
        robot stops is stored too."""
        c0 = time.thread_time()
        try:
            return self._flush(self.clock() if wall_now is None else wall_now)
        finally:
            self.counters["cpu_loop_us"] += round((time.thread_time() - c0) * 1e6)

    def _flush(self, now: float) -> int:
        for rid, (p, t) in list(self._held.items()):
            last = self._last_t.get(rid, -math.inf)
            if now - last >= self.cfg.min_interval_s:
                del self._held[rid]
                if math.isfinite(last) and round(t * 1000) <= round(last * 1000):
                    continue  # not newer than the stored row (the same ms would replace it)
                row = pose_row(p, t)
                if row is None:
                    continue
                self.counters["rows_thinned"] -= 1  # stored after all
                self._last_t[rid] = t
                self._buffer.append(row)
        if not self._buffer:
            return 0
        batch, self._buffer = self._buffer, []
        try:
            self.batches.put_nowait(batch)
        except queue.Full:
            self.counters["batches_dropped"] += 1
            self.counters["rows_dropped"] += len(batch)
            return 0
        return len(batch)

    def close(self, timeout: float = 10.0) -> None:
        """Write what is buffered and stop the writer."""
        self.flush()
        if self._writer.is_alive():
            with contextlib.suppress(queue.Full):
                self.batches.put(None, timeout=timeout)
            self._writer.join(timeout)
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def report(self) -> dict[str, Any]:
        return {**self.counters.to_json(), "buffered": len(self._buffer),
                "queued_batches": self.batches.qsize()}  # fmt: skip

    # --- the writer thread's connection -------------------------------------------------
    def open_for_writing(self) -> sqlite3.Connection:
        """Open (or create) the database; a file SQLite cannot read is renamed ``.bad``."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            return _open_rw(self.path)
        except sqlite3.DatabaseError as exc:
            if isinstance(exc, sqlite3.OperationalError) and "corrupt" not in str(exc).lower():
                raise  # cannot open or write (permissions, disk): not the file's fault
            bad = self.set_aside()
            log.error(
                "history_corrupt_set_aside",
                path=str(self.path),
                moved_to=str(bad),
                error=str(exc),
                unlimited=True,
            )
            return _open_rw(self.path)

    def set_aside(self) -> Path:
        bad = self.path.with_name(self.path.name + ".bad")
        n = 1
        while bad.exists():
            n += 1
            bad = self.path.with_name(f"{self.path.name}.{n}.bad")
        self.path.rename(bad)
        for suffix in ("-wal", "-shm"):
            with contextlib.suppress(FileNotFoundError):
                self.path.with_name(self.path.name + suffix).rename(
                    bad.with_name(bad.name + suffix)
                )
        self.counters["corrupt_set_aside"] += 1
        return bad

    # --- queries (the caller's thread) --------------------------------------------------
    def _read(self) -> sqlite3.Connection:
        """The read-only connection, opened again when the file was replaced (set aside)."""
        try:
            ino = self.path.stat().st_ino
        except FileNotFoundError:
            raise LookupError(f"no history yet ({self.path} does not exist)") from None
        if self._reader is not None and ino != self._reader_ino:
            self._reader.close()
            self._reader = None
        if self._reader is None:
            self._reader = sqlite3.connect(
                f"file:{self.path}?mode=ro", uri=True, check_same_thread=False
            )
            self._reader_ino = ino
        return self._reader

    def query_robot(self, robot: int, t0: float, t1: float) -> list[dict[str, Any]]:
        """Robot ``robot``'s rows with ``t0 <= time <= t1`` (Unix s), oldest first."""
        self.counters["queries"] += 1
        cur = self._read().execute(
            f"SELECT {COLUMNS} FROM poses WHERE robot = ? AND t_ms BETWEEN ? AND ? "
            "ORDER BY t_ms LIMIT ?",
            (robot, round(t0 * 1000), round(t1 * 1000), self.cfg.max_rows_per_query),
        )
        return [row_object(r) for r in cur]

    def query_at(self, t: float, robots: list[int] | None = None) -> list[dict[str, Any]]:
        """Each robot's newest row at or before ``t`` (Unix s), at most ``AT_LOOKBACK_S`` old."""
        self.counters["queries"] += 1
        db = self._read()
        ids = (
            robots
            if robots is not None
            else [r[0] for r in db.execute("SELECT robot FROM robots ORDER BY robot")]
        )
        t_ms, lo = round(t * 1000), round((t - AT_LOOKBACK_S) * 1000)
        out = []
        for rid in ids:
            r = db.execute(
                f"SELECT {COLUMNS} FROM poses WHERE robot = ? AND t_ms BETWEEN ? AND ? "
                "ORDER BY t_ms DESC LIMIT 1",
                (rid, lo, t_ms),
            ).fetchone()
            if r is not None:
                out.append(row_object(r))
        return out

    def answer(self, req: dict[str, Any], now: float | None = None) -> dict[str, Any]:
        """The ``HISTORY`` reply: ``{"at": T}`` (optional ``robots``) or ``{"robot": N, "from":
        T0, "to": T1}`` (defaults: the last hour); times as ``gateway.core.timespec`` reads
        them; ``"span": true`` adds the oldest and newest stored times. ``ValueError`` for a
        bad request, ``LookupError`` before the first write."""
        with self._lock:
            reply = self._answer(req, self.clock() if now is None else now)
            if req.get("span"):
                span = self.span()
                reply["span"] = list(span) if span else None
        return reply

    def _answer(self, req: dict[str, Any], now: float) -> dict[str, Any]:
        if req.get("at") is not None:
            t = parse_time(req["at"], now)
            robots = req.get("robots")
            if robots is not None and not isinstance(robots, list):
                raise ValueError("robots must be a list of robot ids")
            ids = [int(r) for r in robots] if robots else None
            return schema.history_object({"at": t}, self.query_at(t, ids))
        if req.get("robot") is None:
            raise ValueError('give "robot" (with "from"/"to") or "at"')
        robot = int(req["robot"])
        t0 = parse_time(req.get("from", "-1h"), now)
        t1 = parse_time(req.get("to", "now"), now)
        if t1 < t0:
            raise ValueError(f"'to' ({t1}) is before 'from' ({t0})")
        poses = self.query_robot(robot, t0, t1)
        q = {"robot": robot, "from": t0, "to": t1}
        return schema.history_object(q, poses, len(poses) >= self.cfg.max_rows_per_query)

    def span(self) -> tuple[float, float] | None:
        """(oldest, newest) Unix time in the database, or None when it is empty."""
        lo, hi = self._read().execute("SELECT min(first_ms), max(last_ms) FROM robots").fetchone()
        return None if lo is None else (lo / 1000, hi / 1000)


def _open_rw(path: Path) -> sqlite3.Connection:
    db = sqlite3.connect(str(path), check_same_thread=False, isolation_level="DEFERRED")
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
        for stmt in SCHEMA:
            db.execute(stmt)
        db.execute("SELECT count(*) FROM robots").fetchone()
        check = db.execute("PRAGMA quick_check(1)").fetchone()[0]
        if check != "ok":
            raise sqlite3.DatabaseError(f"database disk image is malformed: {check}")
        db.commit()
    except sqlite3.Error:
        db.close()
        raise
    return db
