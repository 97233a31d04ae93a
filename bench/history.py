"""The pose history's cost and speed.

1. Daemon cost: 50 robots (``load:50``) at 10 Hz odometry through the fake coordinator into
   the real daemon, with the history off and on, interleaved in one run (off, on, on, off;
   ``--together``: each off/on pair at the same time): p99 frame->pose latency and daemon
   CPU (``bench/load.py``'s run), and the history's own CPU time inside the daemon (its
   counters).
2. Size: bytes per robot-hour of a database written through the store's own path at the
   default one row per robot per second.
3. Queries on that database, 24 h x 50 robots: one robot over one hour (``--robot --from
   --to``) and every robot at one instant (``--at``), median and worst of repeated queries at
   random times.

Run: ``nice -n 5 .venv/bin/python bench/history.py [--robot-count 50] [--seconds 40]
[--pairs 2] [--together] [--hours 24] [--skip-daemon]``.
"""

from __future__ import annotations

import argparse
import random
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from load import run_once  # noqa: E402

from gateway.config import HistoryConfig  # noqa: E402
from gateway.runtime.history import HistoryStore, pose_row  # noqa: E402

T0 = 1_800_000_000.0


def one_run(a: argparse.Namespace, on: bool) -> dict:
    toml = "[history]\nenabled = true\n" if on else "[history]\nenabled = false\n"
    r = run_once(a, None, toml)
    feed = r["status"]["counters"]["feed"]
    hist = r["status"]["counters"].get("history", {})
    own = (hist.get("cpu_loop_us", 0) + hist.get("cpu_writer_us", 0)) / 1e6
    line = (
        f"history {'on ' if on else 'off'}: p99 frame->pose {feed.get('latency_p99_ms')} ms, "
        f"daemon CPU {r['cpu']:.2f} s in {r['wall']:.1f} s = {100 * r['cpu'] / r['wall']:.1f} %"
        " of a core"
    )
    if on:
        line += (
            f", the history's own {own:.3f} s (loop {hist['cpu_loop_us'] / 1e6:.3f} s, writer "
            f"{hist['cpu_writer_us'] / 1e6:.3f} s), rows written {hist.get('rows_written', 0)}, "
            f"write errors {hist.get('write_errors', 0)}"
        )
    return {"on": on, "cpu": r["cpu"], "p99": feed.get("latency_p99_ms"), "own": own,
            "line": line}  # fmt: skip


def together(a: argparse.Namespace) -> list[dict]:
    """One off and one on run at the same time (two daemons, two fake coordinators)."""
    pair: dict[bool, dict] = {}
    ts = [threading.Thread(target=lambda on=on: pair.__setitem__(on, one_run(a, on)))
          for on in (False, True)]  # fmt: skip
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return [pair[False], pair[True]]


def daemon_runs(a: argparse.Namespace) -> None:
    """``a.pairs`` off/on pairs: one after the other, the order alternating (off on, on off,
    ...) so a drift in the machine's load falls on both sides, or with ``a.together`` each
    pair's two daemons at the same time (the same load for both). Each run's load average is
    printed with it. The history's own CPU in the daemon (``cpu_loop_us`` + ``cpu_writer_us``,
    thread CPU time) is the figure against the target; the off/on difference also holds what
    the history costs beyond its own code, and a shared machine's noise."""
    runs = []
    for k in range(a.pairs):
        if a.together:
            done = together(a)
        else:
            done = [one_run(a, on) for on in ((False, True) if k % 2 == 0 else (True, False))]
        load = Path("/proc/loadavg").read_text().split()[0]
        for r in done:
            print(f"{r['line']}; load average {load}", flush=True)
        runs += done
    off = [r for r in runs if not r["on"]]
    on_ = [r for r in runs if r["on"]]
    cpu_off, cpu_on = sum(r["cpu"] for r in off), sum(r["cpu"] for r in on_)
    print(
        f"{'together' if a.together else 'alternating'}, {a.pairs} pairs: the history's own "
        f"CPU {100 * sum(r['own'] for r in on_) / cpu_on:.1f} % of the daemon's CPU with it on; "
        f"daemon CPU off {cpu_off:.2f} s, on {cpu_on:.2f} s in all: difference "
        f"{100 * (cpu_on - cpu_off) / cpu_on:+.1f} % of the daemon's CPU; p99 off "
        f"{[r['p99'] for r in off]}, on {[r['p99'] for r in on_]} ms"
    )


def store_cost(robots: int, hz: float = 10.0, seconds: int = 300) -> None:
    """The history's own CPU, measured as CPU time (so a busy machine does not skew it): the
    poses of ``robots`` at ``hz`` for ``seconds`` of simulated time through ``record`` (the bus
    callback) and ``flush`` (once a second), the writer thread included."""
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-history-cost-"))
    s = HistoryStore(tmp / "h.sqlite", HistoryConfig(), clock=lambda: T0)
    s.start()
    cov = [4e-4, 1e-5, 0, 1e-5, 5e-4, 0, 0, 0, 1e-3]
    poses = [{"robot": r, "mode": 3, "x": 1.0, "y": 2.0, "yaw": 0.3, "cov": cov}
             for r in range(1, robots + 1)]  # fmt: skip
    c0 = time.process_time()
    steps = int(seconds * hz)
    for k in range(steps):
        now = T0 + k / hz
        s.record(poses, now, 1.0)  # as the daemon does: a publish's poses, ages 0 here
        if k % int(hz) == 0:
            s.flush(now)
            while s.batches.qsize() > 4:  # real time gives the writer a second a batch
                time.sleep(0.001)
    s.close(timeout=120)
    cpu = time.process_time() - c0
    shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"history CPU (in-process, CPU time): {robots} robots x {hz:g} Hz for {seconds} s of "
        f"poses: {cpu:.2f} s = {100 * cpu / seconds:.2f} % of a core; rows written "
        f"{s.counters['rows_written']}"
    )


def build(path: Path, robots: int, hours: float) -> float:
    """A database of ``robots`` x ``hours`` at one row per robot per second, written through
    the store's writer thread in one-minute batches (the rows ``pose_row`` makes, generated
    with numpy here for speed); returns the seconds it took."""
    import numpy as np

    cfg = HistoryConfig(min_interval_s=1.0, max_age_h=hours + 1, max_bytes=8 * 1024**3)
    s = HistoryStore(path, cfg, clock=lambda: T0 + hours * 3600)
    s.start()
    t = time.perf_counter()
    rng = np.random.default_rng(0)
    sample = pose_row({"robot": 1, "mode": 3, "x": 1.0, "y": 2.0, "yaw": 0.3,
                       "cov": [4e-4, 1e-5, 0, 1e-5, 5e-4, 0, 0, 0, 1e-3]}, T0)  # fmt: skip
    assert sample is not None
    tail = sample[4:]  # yaw and the covariance as the store encodes them
    for minute in range(int(hours * 60)):
        k = np.arange(60) + minute * 60
        t_ms = np.repeat(np.round((T0 + k) * 1000).astype(np.int64), robots)
        rid = np.tile(np.arange(1, robots + 1), 60)
        xy = rng.integers(0, 20_000, (60 * robots, 2))
        batch = [(int(r), int(tm), int(x), int(y), *tail)
                 for r, tm, (x, y) in zip(rid, t_ms, xy, strict=True)]  # fmt: skip
        s.batches.put(batch)  # blocks while the writer is 64 batches behind
    s.close(timeout=600)
    return time.perf_counter() - t


def timed(fn, n: int) -> tuple[float, float]:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(1000 * (time.perf_counter() - t))
    return statistics.median(ts), max(ts)


def queries(a: argparse.Namespace) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-history-bench-"))
    db = tmp / "history.sqlite"
    took = build(db, a.robot_count, a.hours)
    size = sum(f.stat().st_size for f in tmp.iterdir())
    robot_hours = a.robot_count * a.hours
    print(
        f"database: {a.robot_count} robots x {a.hours:g} h at 1 row/robot/s, built in "
        f"{took:.0f} s: {size / 1e6:.1f} MB, {size / robot_hours / 1e3:.1f} kB per robot-hour"
    )
    s = HistoryStore(db, HistoryConfig(), clock=lambda: T0 + a.hours * 3600)
    rng = random.Random(1)
    span = a.hours * 3600

    def one_robot() -> None:
        t0 = T0 + rng.uniform(0, span - 3600)
        rows = s.query_robot(rng.randint(1, a.robot_count), t0, t0 + 3600)
        assert len(rows) >= 3599, len(rows)

    def at() -> None:
        rows = s.query_at(T0 + rng.uniform(60, span))
        assert len(rows) == a.robot_count

    med, worst = timed(one_robot, 30)
    print(f"query one robot over one hour (3600 rows): median {med:.1f} ms, worst {worst:.1f} ms")
    med, worst = timed(at, 30)
    print(f"query --at T over {a.robot_count} robots: median {med:.1f} ms, worst {worst:.1f} ms")
    s.close()
    shutil.rmtree(tmp, ignore_errors=True)  # 150 MB at 24 h x 50 robots


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot-count", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--pairs", type=int, default=2, help="off/on pairs of daemon runs")
    ap.add_argument("--together", action="store_true", help="run each pair at the same time")
    ap.add_argument("--skip-daemon", action="store_true")
    a = ap.parse_args()
    a.estimator, a.synchronized = "pso-fastslam", False
    if not a.skip_daemon:
        daemon_runs(a)
    store_cost(a.robot_count)
    queries(a)


if __name__ == "__main__":
    main()
