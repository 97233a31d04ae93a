"""The estimator feed alone at fleet scale, in one process (no radio, no daemon): the events of
``areas:N`` (see ``bench/scale.py``) through ``runtime.feed.EstimatorFeed`` on a fake clock,
20 events (messages) a batch (``--batch 1``: processed after every frame, as the daemon's
worker does when it keeps up); CPU per frame with the estimator's independent groups on and off.

``--backlog S``: the estimator behind instead: the events of ``areas:N:F`` (``--factor``)
queued S s of arrivals at a time and each such backlog applied at once, with each robot's
odometry merged exactly (newest first off) and with its newest observations first (the
feed's ``newest_first_s`` 0: every backlog), alternately ``--repeat`` times in one process:
CPU, events applied, observations applied late, and the error of every robot's end pose
against the truth.

``--threads``: what a thread pool over independent groups could give at best: the robots
split by area into two halves that share nothing (each its own feed and estimator, as two
groups that never merge), applied one after the other on one thread and at once on two,
alternately ``--repeat`` times: events per second of wall time, and CPU. The kernels are the
ahead-of-time library's unless ``ZIGLOC_KERNELS=jit`` (numba's JIT, ``nogil``).

Run: ``.venv/bin/python bench/estimator_scale.py [--robots 25,254] [--seconds 20] [--batch 20]
[--backlog S --factor F | --threads] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.estimator import compiled
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import AddRobot, Observations, OdometryRun
from gateway.runtime.feed import EstimatorFeed
from gateway.worlds.world import World, areas_world


def feed_events(world: World) -> tuple[list[tuple[float, object]], int]:
    """(arrival, event) of every robot frame of ``world`` (``areas_world``), and the number of
    frames."""
    events: list[tuple[float, object]] = []
    frames = 0
    for p in world.packets:
        m, kind = p.message, type(p.message).__name__
        if kind == "Hello":
            events.append((p.t, AddRobot(m.t, p.robot, m.start_pose)))
        elif kind == "Odometry":
            frames += 1
            cmds = tuple((m.t + s.dt, s.v, s.w) for s in m.samples)
            events.append((p.t, OdometryRun(p.robot, cmds)))  # one run a message, as the pipeline
        elif kind == "Observations":
            frames += 1
            obs = tuple(Obs(i.subject, False, i.range, i.bearing) for i in m.items)
            events.append((p.t, Observations(m.t, p.robot, obs)))
    return events, frames


def make_feed(groups: bool) -> tuple[EstimatorFeed, list[float]]:
    """The daemon's feed of the bench's profile (PSO-FastSLAM x 100) on a fake clock ``now``."""
    cfg = FilterConfig(particles=100, independent_groups=groups)
    cfg = cfg.model_copy(
        update={"sensor": cfg.sensor.model_copy(update={"sigma_range_m": 0.1,
                                                         "sigma_bearing_rad": 0.02})}
    )  # fmt: skip
    now = [0.0]
    feed = EstimatorFeed(
        cfg, "pso-fastslam", 10**9, lambda p: None, clock=lambda: now[0], reorder_window_s=0.3
    )
    return feed, now


def run(events: list[tuple[float, object]], groups: bool, batch: int = 20) -> float:
    feed, now = make_feed(groups)
    t0 = time.process_time()
    for k, (arrival, ev) in enumerate(events):
        now[0] = arrival
        feed.put(ev, arrival)
        if k % batch == batch - 1:
            feed.process_pending()
    feed.process_pending()
    return time.process_time() - t0


def behind(
    events: list[tuple[float, object]], truth: dict[int, np.ndarray], backlog_s: float, newest: bool
) -> str:
    """The events applied ``backlog_s`` s of arrivals at a time (each backlog at once, a
    window after its last arrival), newest observations first or not: a line of figures."""
    feed, now = make_feed(False)
    feed.newest_first_s = 0.0 if newest else math.inf
    t0, end = time.process_time(), backlog_s
    for arrival, ev in events:
        if arrival > end:
            now[0], end = end + 0.3, end + backlog_s
            feed.process_pending()
        now[0] = arrival
        feed.put(ev, arrival)
    now[0] += 0.3
    feed.process_pending()
    feed.flush()
    cpu = time.process_time() - t0
    est, c, ec = feed.est.estimate(), feed.counters, feed.est.counters
    err = []
    for r, tr in truth.items():  # the truth at the robot's own last time
        i = max(int(np.searchsorted(tr[:, 0], feed.est.tracks[r].t)) - 1, 0)
        err.append(float(np.hypot(*(est[r].mean[:2] - tr[i, 1:3]))))
    return (
        f"newest first {'on ' if newest else 'off'}: CPU {cpu:.2f} s, {c['processed']} events "
        f"applied of {c['queued']}, {ec.observations} observations ({ec.late_applied} late, "
        f"{ec.late} dropped late), {ec.odometry} commands | end error median "
        f"{np.median(err):.3f} m, p90 {np.percentile(err, 90):.3f} m | load "
        f"{os.getloadavg()[0]:.1f}"
    )


def halves(events: list[tuple[float, object]]) -> list[list[tuple[float, object]]]:
    """The events of robots in even areas and in odd ones (``areas_world``: 20 robots an area,
    each area its own landmarks): two sets that share nothing."""
    out: list[list[tuple[float, object]]] = [[], []]
    for arrival, ev in events:
        out[((ev.robot - 1) // 20) % 2].append((arrival, ev))  # type: ignore[attr-defined]
    return out


def threaded(parts: list[list[tuple[float, object]]], threads: int, batch: int) -> str:
    """Each part through its own feed, on one thread in turn or on one thread each."""
    t0, c0 = time.perf_counter(), time.process_time()
    if threads == 1:
        for part in parts:
            run(part, False, batch)
    else:
        pool = [threading.Thread(target=run, args=(part, False, batch)) for part in parts]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = sum(len(p) for p in parts)
    return (
        f"{threads} thread{'s' if threads > 1 else ' '}: {n / wall:7.0f} events/s (wall "
        f"{wall:.2f} s, CPU {cpu:.2f} s) | kernels {compiled.SOURCE} | load "
        f"{os.getloadavg()[0]:.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", default="25,254")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--batch", type=int, default=20, help="events a batch (1: every frame)")
    ap.add_argument("--backlog", type=float, default=0.0, help="s of arrivals a batch (behind)")
    ap.add_argument("--factor", type=float, default=1.0, help="load factor (--backlog)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each (--backlog)")
    ap.add_argument("--threads", action="store_true", help="two halves on 1 and 2 threads")
    a = ap.parse_args()
    if a.threads:
        for n in (int(x) for x in a.robots.split(",")):
            parts = halves(feed_events(areas_world(n, a.seconds))[0])
            run(parts[0][:2000], False, a.batch)  # the kernels loaded before the first timing
            for _ in range(a.repeat):
                for threads in (1, 2):
                    print(f"{n:4d} robots, two halves, " + threaded(parts, threads, a.batch),
                          flush=True)  # fmt: skip
        return
    if a.backlog > 0:
        for n in (int(x) for x in a.robots.split(",")):
            world = areas_world(n, a.seconds, a.factor)
            events, truth = feed_events(world)[0], world.truth
            for _ in range(a.repeat):
                for newest in (False, True):
                    print(f"{n:4d} robots x{a.factor:g}, {a.backlog:g} s behind, "
                          + behind(events, truth, a.backlog, newest), flush=True)  # fmt: skip
        return
    for n in (int(x) for x in a.robots.split(",")):
        events, frames = feed_events(areas_world(n, a.seconds))
        for groups in (False, True):
            cpu = run(events, groups, a.batch)
            print(
                f"{n:4d} robots, groups {'on ' if groups else 'off'}: {1000 * cpu / frames:.3f} "
                f"ms CPU per frame, {cpu / a.seconds:.3f} cores at real time | load "
                f"{os.getloadavg()[0]:.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
