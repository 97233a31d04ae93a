"""Loader for the UTIAS MRCLAM data set (raw ``.dat`` files), as event streams.

Leung, Halpern, Barfoot, Liu, "The UTIAS Multi-Robot Cooperative Localization and Mapping
Dataset", IJRR 30(8):969-974, 2011, doi:10.1177/0278364911398404.

Measurements name *barcodes*; they are mapped to *subjects* through ``Barcodes.dat``. The
robots are the subjects that have ``Robot<N>_*.dat`` files (MRCLAM: 1-5), however many; the
landmarks are the subjects of ``Landmark_Groundtruth.dat`` (MRCLAM: 6-20). Unknown barcodes are
dropped and counted. Times are the
data set's own clock (Unix epoch seconds).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gateway.estimator.base import Obs
from gateway.estimator.events import (
    Observations,
    Odometry,
    RangeReading,
    Ranges,
    time_order,
)
from gateway.estimator.models import wrap

ROBOT_FILE = re.compile(r"^Robot(\d+)_Odometry\.dat$")


@dataclass
class RobotData:
    robot: int
    odometry: np.ndarray  # (K,3) t, v m/s, w rad/s
    measurements: np.ndarray  # (M,4) t, subject, range m, bearing rad
    groundtruth: np.ndarray  # (G,4) t, x, y, theta (theta unwrapped)


@dataclass
class MrclamData:
    path: Path
    robots: dict[int, RobotData]
    landmarks: dict[int, np.ndarray]  # subject -> (x, y)
    unknown_barcodes: dict[int, int] = field(default_factory=dict)
    landmark_sigma: dict[int, np.ndarray] = field(default_factory=dict)  # Vicon (sx, sy), m
    robot_subjects: set[int] = field(default_factory=set)  # every robot of the set, loaded or not

    @property
    def start_time(self) -> float:
        return min(float(r.odometry[0, 0]) for r in self.robots.values())

    def initial_pose(self, robot: int) -> tuple[float, np.ndarray]:
        """Ground-truth pose interpolated at the robot's first odometry time."""
        r = self.robots[robot]
        t0 = float(r.odometry[0, 0])
        return t0, interp_pose(r.groundtruth, np.array([t0]))[0]


def _load(path: Path) -> np.ndarray:
    return np.atleast_2d(np.loadtxt(path, comments="#"))


def load(
    directory: str | Path, robots: list[int] | None = None, duration: float | None = None
) -> MrclamData:
    d = Path(directory)
    if not (d / "Barcodes.dat").exists():
        raise FileNotFoundError(f"{d} has no Barcodes.dat: not an MRCLAM data set directory")
    bc = _load(d / "Barcodes.dat").astype(int)
    barcode_to_subject = {int(b): int(s) for s, b in bc}
    lm = _load(d / "Landmark_Groundtruth.dat")
    landmarks = {int(row[0]): row[1:3].copy() for row in lm}
    landmark_sigma = {int(row[0]): row[3:5].copy() for row in lm}
    fleet = sorted(int(m.group(1)) for f in d.iterdir() if (m := ROBOT_FILE.match(f.name)))
    if not fleet:
        raise FileNotFoundError(f"{d} has no Robot<N>_Odometry.dat: no robots in it")
    missing = [r for r in robots or [] if r not in fleet]
    if missing:
        raise FileNotFoundError(f"{d} has no robot {', '.join(map(str, missing))}; robots: {fleet}")
    ids = robots or fleet
    out: dict[int, RobotData] = {}
    unknown: dict[int, int] = {}
    t_start = None
    for rid in ids:
        odo = _load(d / f"Robot{rid}_Odometry.dat")
        meas = _load(d / f"Robot{rid}_Measurement.dat")
        gt = _load(d / f"Robot{rid}_Groundtruth.dat")
        subj = np.array([barcode_to_subject.get(int(b), -1) for b in meas[:, 1]])
        unknown[rid] = int(np.sum(subj < 0))
        meas = np.column_stack([meas[:, 0], subj, meas[:, 2], meas[:, 3]])[subj >= 0]
        gt = gt.copy()
        gt[:, 3] = np.unwrap(gt[:, 3])
        out[rid] = RobotData(rid, odo, meas, gt)
        t0 = float(odo[0, 0])
        t_start = t0 if t_start is None else min(t_start, t0)
    if duration is not None and t_start is not None:
        t_end = t_start + duration
        for r in out.values():
            r.odometry = r.odometry[r.odometry[:, 0] <= t_end]
            r.measurements = r.measurements[r.measurements[:, 0] <= t_end]
            r.groundtruth = r.groundtruth[r.groundtruth[:, 0] <= t_end + 1.0]
    return MrclamData(d, out, landmarks, unknown, landmark_sigma, set(fleet))


def interp_pose(gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ground truth (t, x, y, unwrapped theta) interpolated at times ``t`` -> (len(t), 3)."""
    x = np.interp(t, gt[:, 0], gt[:, 1])
    y = np.interp(t, gt[:, 0], gt[:, 2])
    th = np.interp(t, gt[:, 0], gt[:, 3])
    return np.column_stack([x, y, wrap(th)])


def events(data: MrclamData, range_only: bool = False) -> list[Odometry | Observations | Ranges]:
    """All robots' events merged by time (:func:`~gateway.estimator.events.time_order`); a
    subject is a robot if it is one of the data set's robots (loaded or not).

    ``range_only``: every sighting's bearing is dropped and its range kept, as the range-only
    readings of a UWB-like fleet (:class:`~gateway.estimator.events.Ranges`, sigma and RSSI
    None: the sensor model's)."""
    evs: list[Odometry | Observations | Ranges] = []
    robots = data.robot_subjects
    for rid, r in data.robots.items():
        evs.extend(Odometry(float(t), rid, float(v), float(w)) for t, v, w in r.odometry)
        m = r.measurements
        if len(m):
            times, starts = np.unique(m[:, 0], return_index=True)
            bounds = [*starts[1:], len(m)]
            for t, a, b in zip(times, starts, bounds, strict=True):
                if range_only:
                    rng = tuple(
                        RangeReading(int(s), int(s) in robots, float(rg), None, None)
                        for _, s, rg, _ in m[a:b]
                    )
                    evs.append(Ranges(float(t), rid, rng))
                    continue
                obs = tuple(
                    Obs(int(s), int(s) in robots, float(rg), float(br)) for _, s, rg, br in m[a:b]
                )
                evs.append(Observations(float(t), rid, obs))
    evs.sort(key=time_order)
    return evs
