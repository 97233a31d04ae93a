"""Worlds that drive the fake coordinator: simulated robots or the MRCLAM data set.

A world is a time-ordered list of robot packets plus ground truth, so the fake can also tell
the demo (and tests) where the robots really are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.datasets import mrclam
from gateway.fake.robots import Packet, robot_packets

COORDINATOR_XY = (0.0, 0.0)  # where the coordinator stands, for LQI (m, world frame)


@dataclass
class World:
    name: str
    packets: list[Packet]
    truth: dict[int, np.ndarray]  # robot -> (T,4) t, x, y, theta (unwrapped)
    landmarks: dict[int, np.ndarray]
    epoch: float  # world time of robot clock zero
    lqi_scale_m: float = 8.0  # LQI falls from 255 to ~0 over this distance (plus noise)

    @property
    def robots(self) -> list[int]:
        return sorted(self.truth)

    @property
    def duration(self) -> float:
        return (self.packets[-1].t - self.epoch) if self.packets else 0.0

    def pose(self, robot: int, t: float) -> np.ndarray:
        tr = self.truth[robot]
        x = np.interp(t, tr[:, 0], tr[:, 1])
        y = np.interp(t, tr[:, 0], tr[:, 2])
        th = np.interp(t, tr[:, 0], tr[:, 3])
        return np.array([x, y, (th + np.pi) % (2 * np.pi) - np.pi])

    def lqi(self, robot: int, t: float, rng: np.random.Generator) -> int:
        x, y, _ = self.pose(robot, t)
        d = float(np.hypot(x - COORDINATOR_XY[0], y - COORDINATOR_XY[1]))
        q = 255.0 * (1.0 - min(d / self.lqi_scale_m, 0.95)) + rng.normal(0, 4)
        return int(np.clip(q, 1, 255))


def mrclam_world(
    directory: str | Path, robots: list[int] | None = None, duration: float | None = None
) -> World:
    data = mrclam.load(directory, robots, duration)
    initial = {r: data.initial_pose(r) for r in data.robots}
    epoch = data.start_time
    pk = list(
        robot_packets(
            mrclam.events(data),
            initial,
            set(data.robots),
            epoch,
            max_range_m=6.0,
            odom_rate_hz=67,
            robot_subjects=set(range(1, 6)),
        )
    )
    truth = {r: d.groundtruth for r, d in data.robots.items()}
    return World("mrclam", pk, truth, data.landmarks, epoch, lqi_scale_m=10.0)


def sim_world(
    scenario: str = "paper-multi",
    robots: int | None = None,
    seed: int = 0,
    duration: float | None = None,
    loops: int = 2,
) -> World:
    from gateway.sim import simulate

    run = simulate(scenario, robots, seed, duration, loops=loops)
    ids = set(run.truth)
    pk = list(robot_packets(run.events, run.initial, ids, 0.0, max_range_m=30.0, odom_rate_hz=40))
    truth = {}
    for r, tr in run.truth.items():
        tr = tr.copy()
        tr[:, 3] = np.unwrap(tr[:, 3])
        truth[r] = tr
    return World(f"sim:{scenario}", pk, truth, run.landmarks, 0.0, lqi_scale_m=150.0)


def parse_world(
    spec: str, robots: int | None = None, duration: float | None = None, seed: int = 0
) -> World:
    """``sim:NAME`` or ``mrclam:DIR``."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        return sim_world(arg or "paper-multi", robots, seed, duration)
    if kind == "mrclam":
        ids = list(range(1, robots + 1)) if robots else None
        return mrclam_world(arg, ids, duration)
    raise ValueError(f"unknown world {spec!r}: use sim:NAME or mrclam:DIR")
