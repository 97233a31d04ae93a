"""The estimator feed alone at fleet scale, in one process (no radio, no daemon): the events of
``areas:N`` (see ``bench/scale.py``) through ``runtime.feed.EstimatorFeed`` on a fake clock,
20 events (messages) a batch (``--batch 1``: processed after every frame, as the daemon's
worker does when it keeps up); CPU per frame with the estimator's independent groups on and off.

Run: ``.venv/bin/python bench/estimator_scale.py [--robots 25,254] [--seconds 20] [--batch 20]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import AddRobot, Observations, OdometryRun
from gateway.runtime.feed import EstimatorFeed
from gateway.worlds.world import areas_world


def feed_events(robots: int, seconds: float) -> tuple[list[tuple[float, object]], int]:
    """(arrival, event) of every robot frame of ``areas:N``, and the number of frames."""
    events: list[tuple[float, object]] = []
    frames = 0
    for p in areas_world(robots, seconds).packets:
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


def run(events: list[tuple[float, object]], groups: bool, batch: int = 20) -> float:
    cfg = FilterConfig(particles=100, independent_groups=groups)
    cfg = cfg.model_copy(
        update={"sensor": cfg.sensor.model_copy(update={"sigma_range_m": 0.1,
                                                         "sigma_bearing_rad": 0.02})}
    )  # fmt: skip
    now = [0.0]
    feed = EstimatorFeed(
        cfg, "pso-fastslam", 10**9, lambda p: None, clock=lambda: now[0], reorder_window_s=0.3
    )
    t0 = time.process_time()
    for k, (arrival, ev) in enumerate(events):
        now[0] = arrival
        feed.put(ev, arrival)
        if k % batch == batch - 1:
            feed.process_pending()
    feed.process_pending()
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", default="25,254")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--batch", type=int, default=20, help="events a batch (1: every frame)")
    a = ap.parse_args()
    for n in (int(x) for x in a.robots.split(",")):
        events, frames = feed_events(n, a.seconds)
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
