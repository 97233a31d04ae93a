"""Baselines on the same models: joint EKF-SLAM over all robots and landmarks, dead reckoning.

EKF-SLAM keeps one Gaussian over ``[robot poses..., landmark positions...]`` (metres, radians,
world frame). Prediction uses the same batched motion integration as the particle filter
(``Sigma <- G Sigma G^T + Q`` on the robot's block and ``G`` on its cross-covariances; note
G P G^T, not G^T P G, a bug of a popular reference). Robot-robot observations update both robots
jointly and exactly, so there is nothing to split. Innovations with NIS above the gate are
rejected.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import TypeVar

import numpy as np

from gateway.estimator.base import Backend, Obs, RangeObs, RobotEstimate, UpdateStats, obs_arrays
from gateway.estimator.config import FilterConfig, RangeSensor, SensorNoise
from gateway.estimator.ekfslam_range import RangeOnlyEkf
from gateway.estimator.models import integrate, predict_obs, wrap

T = TypeVar("T", Obs, RangeObs)  # a reading: range/bearing or range only
S = TypeVar("S", SensorNoise, RangeSensor)  # its sensor model


class EkfSlamBackend(RangeOnlyEkf, Backend):
    name = "ekf-slam"

    def __init__(self, config: FilterConfig, use_observations: bool = True) -> None:
        super().__init__(config)
        self.use_observations = use_observations
        self.x = np.zeros(0)
        self.P = np.zeros((0, 0))
        self.robot_index: dict[int, int] = {}
        self.lm_index: dict[int, int] = {}
        self.pending: dict[int, list[tuple[float, float, float]]] = {}
        self.t: dict[int, float] = {}
        self.updates: dict[int, int] = {}
        # Unseen landmarks' ranges: (observer position (2,), its covariance, range m, var m^2)
        self.range_pending: dict[int, list[tuple[np.ndarray, np.ndarray, float, float]]] = {}

    def _robot_ids(self) -> list[int]:
        return list(self.robot_index)

    def _grow(self, mean: np.ndarray, cov: np.ndarray, cross: np.ndarray | None = None) -> int:
        n, k = self.x.size, mean.size
        self.x = np.concatenate([self.x, mean])
        P = np.zeros((n + k, n + k))
        P[:n, :n] = self.P
        P[n:, n:] = cov
        if cross is not None:
            P[n:, :n] = cross
            P[:n, n:] = cross.T
        self.P = P
        return n

    def add_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        self.robot_index[rid] = self._grow(np.asarray(pose, float), np.asarray(cov, float))
        self.pending[rid] = []
        self.t[rid] = t
        self.updates[rid] = 0

    def reset_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        self.pending[rid].clear()
        i = self.robot_index[rid]
        s = slice(i, i + 3)
        self.x[s] = pose
        self.P[s, :] = 0.0
        self.P[:, s] = 0.0
        self.P[s, s] = cov
        self.t[rid] = t

    def seed_landmarks(self, lms: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Start unmapped landmarks from known estimates (mean (2,), covariance (2,2), world
        frame, m), uncorrelated with the rest of the state (e.g. a restored snapshot)."""
        for lid, (mean, cov) in lms.items():
            if lid not in self.lm_index:
                self.lm_index[lid] = self._grow(np.asarray(mean, float), np.asarray(cov, float))

    def predict(self, rid: int, dt: float, v: float, w: float) -> None:
        self.pending[rid].append((dt, v, w))
        self.t[rid] += dt
        if len(self.pending[rid]) >= 512:
            self._flush(rid)

    def _flush(self, rid: int) -> None:
        segs = self.pending[rid]
        if not segs:
            return
        i = self.robot_index[rid]
        s = slice(i, i + 3)
        pose, G, Q = integrate(self.x[None, s], np.asarray(segs), self.config.motion)
        segs.clear()
        self.x[s] = pose[0]
        g = G[0]
        self.P[s, :] = g @ self.P[s, :]
        self.P[:, s] = self.P[:, s] @ g.T
        self.P[s, s] += Q[0]

    def diffuse(self, rid: int, cov: np.ndarray) -> None:
        self._flush(rid)
        i = self.robot_index[rid]
        self.P[i : i + 3, i : i + 3] += np.asarray(cov, float)

    def robot_estimate(self, rid: int, t: float) -> RobotEstimate:
        self._flush(rid)
        i = self.robot_index[rid]
        return RobotEstimate(
            rid,
            self.t[rid],
            self.x[i : i + 3].copy(),
            self.P[i : i + 3, i : i + 3].copy(),
            1.0,
            self.updates[rid],
        )

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return {
            lid: (self.x[j : j + 2].copy(), self.P[j : j + 2, j : j + 2].copy())
            for lid, j in self.lm_index.items()
        }

    def update(self, rid: int, t: float, obs: list[Obs]) -> UpdateStats:
        stats = UpdateStats()
        if not self.use_observations:
            return stats
        nis_sum, nis_n = 0.0, 0
        sensors = self.robot_sensor, self.config.sensor
        for o, i, j, sensor in self._targets(rid, obs, *sensors, self._init_landmark):
            z, r11, r22 = obs_arrays([o], sensor)
            pose = self.x[i : i + 3]
            r, b, dx, dy, q = predict_obs(pose, self.x[j : j + 2])
            H = np.zeros((2, self.x.size))
            H[:, i : i + 3] = [[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]]
            H[:, j : j + 2] = [[dx / r, dy / r], [-dy / q, dx / q]]
            S = H @ self.P @ H.T + np.diag([r11[0], r22[0]])
            nu = np.array([z[0, 0] - r, wrap(z[0, 1] - b)])
            Si = np.linalg.inv(S)
            nis = float(nu @ Si @ nu)
            nis_sum, nis_n = nis_sum + nis, nis_n + 1
            if nis > sensor.gate_nis:
                stats.rejected += 1
                continue
            K = self.P @ H.T @ Si
            self.x = self.x + K @ nu
            self.x[i + 2] = wrap(self.x[i + 2])
            if o.is_robot:
                self.x[j + 2] = wrap(self.x[j + 2])
            IKH = np.eye(self.x.size) - K @ H
            self.P = IKH @ self.P @ IKH.T + K @ np.diag([r11[0], r22[0]]) @ K.T
        self.updates[rid] += 1
        stats.nis = nis_sum / nis_n if nis_n else 0.0
        return stats

    def _targets(
        self,
        rid: int,
        items: Sequence[T],
        robot_sensor: S,
        sensor: S,
        new_landmark: Callable[[int, T], None],
    ) -> Iterator[tuple[T, int, int, S]]:
        """Every robot predicted to now; then, one by one, each of ``rid``'s readings with
        its observer's state index ``i``, its target's ``j`` and its sensor. A reading of a
        landmark not in the state goes to ``new_landmark(i, reading)`` instead; one of itself,
        of an unknown robot, or of any robot without ``cooperative``, is skipped."""
        for r in self.robot_index:
            self._flush(r)
        i = self.robot_index[rid]
        for o in items:
            if o.is_robot:
                if not self.config.cooperative or o.subject not in self.robot_index:
                    continue
                if o.subject == rid:
                    continue
                yield o, i, self.robot_index[o.subject], robot_sensor
            elif o.subject not in self.lm_index:
                new_landmark(i, o)
            else:
                yield o, i, self.lm_index[o.subject], sensor

    def _init_landmark(self, i: int, o: Obs) -> None:
        z, r11, r22 = obs_arrays([o], self.config.sensor)
        r, b = z[0]
        x, y, th = self.x[i : i + 3]
        phi = th + b
        c, s = np.cos(phi), np.sin(phi)
        mean = np.array([x + r * c, y + r * s])
        Gx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
        Gz = np.array([[c, -r * s], [s, r * c]])
        Prr = self.P[i : i + 3, i : i + 3]
        cov = Gx @ Prr @ Gx.T + Gz @ np.diag([r11[0], r22[0]]) @ Gz.T
        cross = Gx @ self.P[i : i + 3, :]
        self.lm_index[o.subject] = self._grow(mean, cov, cross)


class DeadReckoningBackend(EkfSlamBackend):
    """Odometry only: the EKF prediction with every observation ignored."""

    name = "dead-reckoning"

    def __init__(self, config: FilterConfig) -> None:
        super().__init__(config, use_observations=False)
