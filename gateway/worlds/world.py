"""Worlds that drive the fake coordinator: simulated robots or the MRCLAM data set.

A world is a time-ordered list of robot packets plus ground truth, so the fake can also tell
the demo (and tests) where the robots really are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.datasets import mrclam
from gateway.estimator import events as ev
from gateway.estimator.base import Obs
from gateway.estimator.events import Observations, Odometry, time_order
from gateway.estimator.models import wrap
from gateway.worlds.ranges import (
    MAX_WIRE_RANGE_M,
    PathLossLike,
    drop_bearings,
    rssi_frames,
)
from gateway.worlds.robots import Packet, robot_packets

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
        return np.array([x, y, wrap(th)])

    def lqi(self, robot: int, t: float, rng: np.random.Generator) -> int:
        x, y, _ = self.pose(robot, t)
        d = float(np.hypot(x - COORDINATOR_XY[0], y - COORDINATOR_XY[1]))
        q = 255.0 * (1.0 - min(d / self.lqi_scale_m, 0.95)) + rng.normal(0, 4)
        return int(np.clip(q, 1, 255))


# MRCLAM's cameras report ranges up to 8.4 m (dataset 7); a range-only robot's hello announces
# a max range the gateway enforces (SPEC.md 5), so it is set above every range of the set.
MRCLAM_RANGE_ONLY_MAX_M = 10.0


def mrclam_world(
    directory: str | Path,
    robots: list[int] | None = None,
    duration: float | None = None,
    start_poses: bool = True,
    range_only: bool = False,
) -> World:
    """MRCLAM replayed; ``range_only``: the bearings dropped, every sighting sent as a range
    (ranges messages), robot-robot ranges kept."""
    data = mrclam.load(directory, robots, duration)
    initial = {r: data.initial_pose(r) for r in data.robots}
    epoch = data.start_time
    evs: list = mrclam.events(data)
    if range_only:
        evs = drop_bearings(evs)
    pk = list(
        robot_packets(
            evs,
            initial,
            set(data.robots),
            epoch,
            max_range_m=MRCLAM_RANGE_ONLY_MAX_M if range_only else 6.0,
            odom_rate_hz=67,
            start_poses=start_poses,
        )
    )
    truth = {r: d.groundtruth for r, d in data.robots.items()}
    name = "mrclam-range-only" if range_only else "mrclam"
    return World(name, pk, truth, data.landmarks, epoch, lqi_scale_m=10.0)


def sim_world(
    scenario: str = "paper-multi",
    robots: int | None = None,
    seed: int = 0,
    duration: float | None = None,
    loops: int = 2,
    start_poses: bool = True,
) -> World:
    from gateway.worlds.sim import simulate

    run = simulate(scenario, robots, seed, duration, loops=loops)
    ids = set(run.truth)
    arena = scenario == "mrclam-arena"  # MRCLAM-sized: 5 m camera, 50 Hz odometry, 10 m hall
    pk = list(
        robot_packets(
            run.events,
            run.initial,
            ids,
            0.0,
            max_range_m=5.0 if arena else 30.0,
            odom_rate_hz=50 if arena else 40,
            start_poses=start_poses,
        )
    )
    truth = {}
    for r, tr in run.truth.items():
        tr = tr.copy()
        tr[:, 3] = np.unwrap(tr[:, 3])
        truth[r] = tr
    lqi_scale = 15.0 if arena else 150.0
    return World(f"sim:{scenario}", pk, truth, run.landmarks, 0.0, lqi_scale_m=lqi_scale)


UWB_MAX_RANGE_M = 30.0  # a UWB module's indoor range, announced in the libRSF robot's hello


def librsf_world(
    input_file: str | Path,
    ground_truth: str | Path | None = None,
    duration: float | None = None,
    start_poses: bool = True,
) -> World:
    """A libRSF data set (``range2``/``odom2diff`` lines, ``gateway.datasets.librsf``) as one
    UWB robot: its odometry, and its ranges to the anchors with the file's σ per range (ranges
    messages, quality σ). ``ground_truth``: the ``point2`` file (default: the input's name
    with ``_Input`` replaced by ``_GT``), needed for the start pose and the truth."""
    from gateway.datasets import librsf

    gt = Path(ground_truth or str(input_file).replace("_Input", "_GT"))
    data = librsf.load(input_file, gt)
    epoch = data.start_time
    t_end = epoch + duration if duration is not None else np.inf
    robot = librsf.ROBOT
    evs: list = [
        Odometry(float(t), robot, float(v), float(w)) for t, v, w in data.odometry if t <= t_end
    ]
    rows = data.ranges[data.ranges[:, 0] <= t_end]
    times, starts = np.unique(rows[:, 0], return_index=True)
    for t, a, b in zip(times, starts, [*starts[1:], len(rows)], strict=True):
        items = tuple(ev.RangeReading(int(s), False, float(r), float(sd), None)
                      for _, s, r, sd in rows[a:b])  # fmt: skip
        evs.append(ev.Ranges(float(t), robot, items))
    evs.sort(key=time_order)
    rate = 1.0 / float(np.median(np.diff(data.odometry[:, 0])))
    pk = list(
        robot_packets(
            evs,
            {robot: data.initial_pose()},
            {robot},
            epoch,
            max_range_m=UWB_MAX_RANGE_M,
            odom_rate_hz=min(255, round(rate)),
            start_poses=start_poses,
        )
    )
    assert data.groundtruth is not None
    truth = {robot: data.groundtruth}
    return World(
        f"librsf:{Path(input_file).name}", pk, truth, data.anchors, epoch, lqi_scale_m=10.0
    )


RSSI_PERIOD_S = 0.5  # each robot hears the anchors' and robots' frames twice a second
RSSI_SENSITIVITY_DBM = -95.0  # CC2530: -97 dBm; frames below are not heard


def rssi_world(
    scenario: str = "mrclam-arena",
    robots: int | None = None,
    seed: int = 0,
    duration: float | None = None,
    start_poses: bool = True,
    path_loss: PathLossLike | None = None,
) -> World:
    """A site with nothing but ZigBee radios: the simulated robots of ``scenario`` (their
    odometry) range to the scenario's landmarks, here ZigBee anchor nodes, and to each other,
    by the RSSI of their frames (``path_loss``; default: the estimator's default log-distance
    model). Ranges messages carry the RSSI-derived range and the RSSI of every item."""
    from gateway.worlds.sim import simulate

    if path_loss is None:
        from gateway.estimator.ranging import PathLoss

        path_loss = PathLoss()
    model = path_loss
    run = simulate(scenario, robots, seed, duration)
    truth = _unwrapped(run.truth)
    rng = np.random.default_rng(seed + 7919)  # its own stream: the motion stays the sim's
    frames = rssi_frames(truth, run.landmarks, model, rng, RSSI_PERIOD_S, RSSI_SENSITIVITY_DBM)
    odometry = [e for e in run.events if isinstance(e, Odometry)]
    evs = sorted([*odometry, *frames], key=time_order)
    arena = scenario == "mrclam-arena"
    pk = list(
        robot_packets(
            evs,
            run.initial,
            set(truth),
            0.0,
            max_range_m=MAX_WIRE_RANGE_M,
            odom_rate_hz=50 if arena else 40,
            start_poses=start_poses,
        )
    )
    lqi_scale = 15.0 if arena else 150.0
    return World(f"rssi:{scenario}", pk, truth, run.landmarks, 0.0, lqi_scale_m=lqi_scale)


def _unwrapped(truth: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    out = {}
    for r, tr in truth.items():
        tr = tr.copy()
        tr[:, 3] = np.unwrap(tr[:, 3])
        out[r] = tr
    return out


def parse_world(
    spec: str,
    robots: int | None = None,
    duration: float | None = None,
    seed: int = 0,
    no_start_poses: bool = False,
    range_only: bool = False,
) -> World:
    """``sim:NAME``, ``mrclam:DIR``, ``librsf:INPUT[,GT]``, ``rssi[:NAME]``, ``load:N``;
    ``no_start_poses``: hellos without start poses (no motion capture); ``range_only``: MRCLAM
    with the bearings dropped (ranges messages)."""
    kind, _, arg = spec.partition(":")
    if range_only and kind != "mrclam":
        raise ValueError(f"--range-only applies to mrclam worlds, not {kind!r}")
    if kind == "sim":
        return sim_world(
            arg or "paper-multi", robots, seed, duration, start_poses=not no_start_poses
        )
    if kind == "mrclam":
        ids = list(range(1, robots + 1)) if robots else None
        return mrclam_world(
            arg, ids, duration, start_poses=not no_start_poses, range_only=range_only
        )
    if kind == "librsf":
        input_file, _, gt = arg.partition(",")
        return librsf_world(input_file, gt or None, duration, start_poses=not no_start_poses)
    if kind == "rssi":
        return rssi_world(
            arg or "mrclam-arena", robots, seed, duration, start_poses=not no_start_poses
        )
    if kind in ("load", "load-sync"):
        n = int(arg or robots or 50)
        return load_world(n, duration or 60.0, seed=seed, synchronized=kind == "load-sync")
    if kind == "areas":
        n, _, factor = arg.partition(":")
        return areas_world(
            int(n or robots or 50), duration or 60.0, float(factor or 1.0), seed=seed
        )
    raise ValueError(
        f"unknown world {spec!r}: use sim:NAME, mrclam:DIR, librsf:INPUT[,GT], rssi[:NAME], "
        "load:N, load-sync:N or areas:N[:F]"
    )


AREA_ROBOTS = 20  # robots per area of ``areas_world``
AREA_SPACING_M = 100.0  # between area centres: no robot sees another area's landmarks
AREA_LANDMARKS = 19


def areas_world(robots: int, duration: float, factor: float = 1.0, seed: int = 0) -> World:
    """A saturated coordinator's load: ``robots`` robots in areas of :data:`AREA_ROBOTS`, each
    area a 40 m field of :data:`AREA_LANDMARKS` landmarks of its own (ids 0-246: a subject is
    one byte), :data:`AREA_SPACING_M` apart. Each robot
    sends odometry sampled at ``10 * factor`` Hz in messages of 10 samples and observations of
    its 3 nearest landmarks every ``2 / factor`` s: about 1.5 ``factor`` frames a second per
    robot (254 robots: 381 at ``factor`` 1, the radio's capacity)."""
    rng = np.random.default_rng(seed)
    odom_hz, obs_period = 10.0 * factor, 2.0 / factor
    n_areas = -(-robots // AREA_ROBOTS)
    lms = {}
    for a in range(n_areas):
        centre = np.array([AREA_SPACING_M * (a % 4), AREA_SPACING_M * (a // 4)])
        for j in range(AREA_LANDMARKS):
            lms[AREA_LANDMARKS * a + j] = centre + rng.uniform(-20, 20, 2)
    ids, xy = np.array(list(lms)), np.array(list(lms.values()))
    evs: list[Odometry | Observations] = []
    truth: dict[int, list[list[float]]] = {}
    initial = {}
    dt = 1.0 / odom_hz
    every = max(1, round(obs_period * odom_hz))
    for r in range(1, robots + 1):
        a = (r - 1) // AREA_ROBOTS
        centre = np.array([AREA_SPACING_M * (a % 4), AREA_SPACING_M * (a // 4)])
        x = np.array([*(centre + rng.uniform(-15, 15, 2)), rng.uniform(-np.pi, np.pi)])
        v, w = 0.3 + 0.2 * rng.random(), rng.uniform(-0.3, 0.3)
        initial[r] = (0.0, x.copy())
        tr = truth[r] = []
        phase, obs_phase = float(rng.uniform(0.0, dt)), int(rng.integers(every))
        for k in range(int(duration * odom_hz)):
            t = k * dt + phase
            tr.append([t, *x])
            evs.append(Odometry(t, r, v, w))
            if k % every == obs_phase:
                d = xy - x[:2]
                rr = np.hypot(d[:, 0], d[:, 1])
                idx = np.argsort(rr)[:3]
                b = wrap(np.arctan2(d[idx, 1], d[idx, 0]) - x[2])
                obs = tuple(
                    Obs(int(ids[j]), False, float(rr[j]), float(bj))
                    for j, bj in zip(idx, b, strict=True)
                )
                evs.append(Observations(t, r, obs))
            x[2] += w * dt
            x[0] += v * dt * np.cos(x[2])
            x[1] += v * dt * np.sin(x[2])
    evs.sort(key=time_order)
    pk = list(
        robot_packets(
            evs, initial, set(initial), 0.0, max_range_m=40.0, odom_rate_hz=int(odom_hz),
            batch_span_s=10.0 / odom_hz,
        )
    )  # fmt: skip
    return World(
        f"areas:{robots}:{factor:g}", pk, {r: np.array(v) for r, v in truth.items()}, lms, 0.0,
        lqi_scale_m=60.0,
    )  # fmt: skip


def load_world(
    robots: int = 50,
    duration: float = 60.0,
    odom_hz: float = 10.0,
    obs_hz: float = 2.0,
    seed: int = 0,
    synchronized: bool = False,
) -> World:
    """A synthetic load: ``robots`` robots circling in a 40 m field with 60 landmarks, odometry
    at ``odom_hz`` and observations of the 3 nearest landmarks at ``obs_hz`` (benchmarks).
    Robots' clocks are independent, as on real robots: each one ticks at its own random phase
    (``synchronized=True`` makes every robot tick at the same instants, the worst case)."""
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-20, 20, (60, 2))
    evs: list[Odometry | Observations] = []
    truth: dict[int, list[list[float]]] = {}
    initial = {}
    dt = 1.0 / odom_hz
    every = max(1, round(odom_hz / obs_hz))
    for r in range(1, robots + 1):
        x = np.array([rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-np.pi, np.pi)])
        v, w = 0.3 + 0.2 * rng.random(), rng.uniform(-0.3, 0.3)
        initial[r] = (0.0, x.copy())
        tr = truth[r] = []
        phase = 0.0 if synchronized else float(rng.uniform(0.0, dt))
        for k in range(int(duration * odom_hz)):
            t = k * dt + phase
            tr.append([t, *x])
            evs.append(Odometry(t, r, v, w))
            if k % every == r % every:
                d = lms - x[:2]
                rr = np.hypot(d[:, 0], d[:, 1])
                idx = np.argsort(rr)[:3]
                b = np.arctan2(d[idx, 1], d[idx, 0]) - x[2]
                b = wrap(b)
                items = tuple(
                    Obs(100 + int(j), False, float(rr[j]), float(bj))
                    for j, bj in zip(idx, b, strict=True)
                )
                evs.append(Observations(t, r, items))
            x[2] += w * dt
            x[0] += v * dt * np.cos(x[2])
            x[1] += v * dt * np.sin(x[2])
    evs.sort(key=time_order)
    pk = list(
        robot_packets(evs, initial, set(initial), 0.0, max_range_m=40.0, odom_rate_hz=int(odom_hz))
    )
    tru = {r: np.array(v) for r, v in truth.items()}
    return World(
        f"load:{robots}", pk, tru, {100 + j: m for j, m in enumerate(lms)}, 0.0, lqi_scale_m=60.0
    )
