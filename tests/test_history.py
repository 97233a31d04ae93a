"""The pose history store against real SQLite files: batches, queries, thinning, pruning, a
corrupt file set aside, a directory it cannot write, a full disk, and a kill -9 in the middle
of writing (a real child process) that loses at most the batch not yet committed."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from gateway.config import HistoryConfig
from gateway.runtime.history import HistoryStore, used_bytes
from tests.conftest import ROOT, wait_for

T0 = 1_800_000_000.0


def pose(robot: int, x: float, mode: int = 3) -> dict:
    return {"robot": robot, "mode": mode, "x": x, "y": -x, "yaw": 0.5,
            "cov": [0.0004, 0.0001, 0, 0.0001, 0.0009, 0, 0, 0, 0.0025]}  # fmt: skip


def fill(store: HistoryStore, seconds: int, robots: int = 3, hz: float = 1.0) -> None:
    for k in range(int(seconds * hz)):
        store.add([pose(r, k / hz) for r in range(1, robots + 1)], T0 + k / hz)
        if k % 10 == 9:
            store.flush(T0 + k / hz)
            if store.batches.qsize() > 8:  # a writer that lags drops batches; wait for it here
                store.batches.join()
    store.flush()
    store.batches.join()


@pytest.fixture
def store(tmp_path: Path):
    s = HistoryStore(
        tmp_path / "h.sqlite", HistoryConfig(min_interval_s=0.5), clock=lambda: T0 + 100
    )
    s.start()
    yield s
    s.close()


def test_rows_round_trip_thinned_and_queried(store: HistoryStore) -> None:
    fill(store, 60, hz=4.0)  # 4 Hz offered, min_interval 0.5 s: every second pose kept
    store.add([pose(1, 9.0, mode=1)], T0 + 61)  # no fix: never stored
    c = store.counters
    # every second pose, and each robot's last one (held back until its interval passed)
    assert c["rows_offered"] == 720 and c["rows_written"] == 363 and c["rows_thinned"] == 357
    rows = store.query_robot(2, T0 + 10, T0 + 20)
    assert len(rows) == 21 and rows[0]["time"] == T0 + 10 and rows[-1]["time"] == T0 + 20
    r = rows[0]
    assert (r["x"], r["y"], r["yaw"]) == (10.0, -10.0, 0.5)
    assert r["cov"] == pytest.approx([0.0004, 0.0001, 0.0001, 0.0009], rel=3e-3)  # rho in 1e-3
    assert r["yaw_sd"] == pytest.approx(0.05)
    at = store.query_at(T0 + 30.2)
    assert [(p["robot"], p["time"]) for p in at] == [(1, T0 + 30), (2, T0 + 30), (3, T0 + 30)]
    assert store.query_at(T0 - 10) == []
    rep = store.answer({"robot": 1, "from": T0, "to": "now", "span": True})
    assert rep["class"] == "HISTORY" and len(rep["poses"]) == 121
    assert rep["span"] == [T0, T0 + 59.75] and rep["poses"][-1]["x"] == 59.75
    with pytest.raises(ValueError, match="unknown time format 'teatime'"):
        store.answer({"at": "teatime"})
    with pytest.raises(ValueError, match='give "robot"'):
        store.answer({})


def test_rows_are_pruned_by_age_and_by_size(tmp_path: Path) -> None:
    cfg = HistoryConfig(min_interval_s=0, max_age_h=0.5, max_bytes=1024 * 1024)
    s = HistoryStore(tmp_path / "h.sqlite", cfg, clock=lambda: T0 + 3600)
    s.start()
    fill(s, 3600, robots=20)  # 72 000 rows over one hour: the first half is too old
    s.close()
    db = sqlite3.connect(tmp_path / "h.sqlite")
    oldest = db.execute("SELECT min(t_ms) FROM poses").fetchone()[0] / 1000
    assert oldest >= T0 + 1800
    assert used_bytes(db) <= cfg.max_bytes
    assert s.counters["rows_pruned"] > 36_000


def test_a_corrupt_database_is_set_aside_and_a_new_one_started(tmp_path: Path) -> None:
    f = tmp_path / "h.sqlite"
    f.write_bytes(b"this was never an SQLite file " * 200)
    with capture_logs() as logs:
        s = HistoryStore(f, HistoryConfig(min_interval_s=0))
        s.start()
        fill(s, 5)
        s.close()
    assert (tmp_path / "h.sqlite.bad").read_bytes().startswith(b"this was never")
    assert s.counters["corrupt_set_aside"] == 1 and s.counters["rows_written"] == 15
    assert [e["event"] for e in logs].count("history_corrupt_set_aside") == 1


def test_a_database_it_cannot_open_is_logged_once_counted_and_never_raises(
    tmp_path: Path,
) -> None:
    (tmp_path / "h.sqlite").mkdir()  # the path is taken: SQLite cannot open it
    with capture_logs() as logs:
        s = HistoryStore(tmp_path / "h.sqlite", HistoryConfig(min_interval_s=0))
        s.start()
        fill(s, 30)  # 3 batches of 10 s: the first fails to open, the rest wait for the retry
        s.close()
    assert [e["event"] for e in logs].count("history_unavailable") == 1
    assert s.counters["open_errors"] == 1 and s.counters["rows_dropped"] == 90
    assert s.counters["rows_written"] == 0


def test_a_full_disk_is_logged_once_and_the_store_keeps_accepting(tmp_path: Path) -> None:
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:  # fmt: skip
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        with capture_logs() as logs:
            s = HistoryStore(mnt / "h.sqlite", HistoryConfig(min_interval_s=0))
            s.start()
            fill(s, 3000, robots=10)  # ~1 MB of rows into 256 kB
        assert s.counters["write_errors"] >= 1 and s.counters["rows_written"] > 0
        assert [e["event"] for e in logs].count("history_unavailable") == 1
        s.add([pose(1, 1.0)], T0 + 5000)  # still accepts, never raises
        s.close()
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


CHILD = """
import sys, time
from pathlib import Path
from gateway.config import HistoryConfig
from gateway.runtime.history import HistoryStore
s = HistoryStore(Path(sys.argv[1]), HistoryConfig(min_interval_s=0))
s.start()
handed = k = 0
while True:
    k += 1
    s.add([{"robot": r, "mode": 3, "x": k * 0.01, "y": 0.0, "yaw": 0.0, "cov": [1e-4] * 9}
           for r in range(1, 51)], 1.8e9 + k * 0.1)
    if k % 5 == 0:
        handed += s.flush()
        print(handed, s.counters["rows_written"], flush=True)
    time.sleep(0.01)
"""


def test_kill_9_loses_at_most_the_unwritten_batch(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(db)], stdout=subprocess.PIPE, text=True,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    lines: list[tuple[int, int]] = []
    try:
        assert p.stdout is not None
        wait_for(lambda: lines.append(tuple(map(int, p.stdout.readline().split()))) or
                 lines[-1][1] >= 5000, 60, "5000 rows committed")  # fmt: skip
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    handed, committed = lines[-1]
    batch = 250  # 5 publishes of 50 robots
    with contextlib.closing(sqlite3.connect(db)) as c:
        rows = c.execute("SELECT count(*) FROM poses").fetchone()[0]
        assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert rows >= committed  # every committed batch survived
    assert rows >= handed - batch  # the batch in flight is all that can be lost
    assert json.dumps(rows)  # (an int)


def test_a_republished_pose_is_not_stored_twice_so_every_counted_row_is_in_the_file(
    tmp_path: Path,
) -> None:
    """The same estimate published again (same pose time) is thinned, and not stored by the
    flush either: its row would replace the stored one, and ``rows_written`` would count a row
    the file does not hold."""
    s = HistoryStore(tmp_path / "h.sqlite", HistoryConfig(min_interval_s=0.2))
    s.start()
    p = {**pose(1, 1.0), "age": 0.0}
    s.record([p], T0, 1.0)
    s.record([{**p, "age": 0.1}], T0 + 0.1, 1.0)  # the same pose time, T0
    s.flush(T0 + 1.0)
    s.batches.join()
    s.close()
    with sqlite3.connect(tmp_path / "h.sqlite") as db:
        assert db.execute("SELECT count(*) FROM poses").fetchone()[0] == 1
    assert s.counters["rows_written"] == 1 and s.counters["rows_thinned"] == 1
