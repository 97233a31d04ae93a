"""EKF-SLAM's range-only update, a part of :class:`gateway.estimator.ekfslam.EkfSlamBackend`.

A range to a mapped landmark or to another robot is one scalar Kalman update of the joint
state, ``h = |m - p|`` (``ln |m - p|`` for an RSSI reading) with ``H`` the unit line of sight
on both positions (a robot-robot range updates both robots jointly and exactly, as sightings
do). The robust likelihood enters as iteratively reweighted least squares: the measurement
variance is divided by the reading's weight (``RangeSensor.robust``; a Gaussian's gate
rejects).

An unseen landmark cannot be initialised from one range (a ring is no Gaussian), so its
ranges are kept with the observer's position and position covariance at each (**delayed
initialisation**), up to ``triangulation_max_pending``, until :func:`triangulate` finds one
well-conditioned, unambiguous point (``gateway.estimator.triangulation``). The landmark then
enters the state at that point with the triangulation's covariance, doubled, and uncorrelated
with the rest of the state: the observers' poses at the kept ranges are no longer in the
state, so their correlation with the map cannot be reconstructed, and the doubling stands in
for it (conservative rather than exact). The kept ranges are not fused again.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gateway.estimator.base import (
    LOG_RANGE,
    RangeObs,
    UpdateStats,
    range_arrays,
    robust_params,
    robust_scalar,
)
from gateway.estimator.triangulation import triangulate

if TYPE_CHECKING:
    from gateway.estimator.ekfslam import EkfSlamBackend

INIT_INFLATION = 2.0


class RangeOnlyEkf:
    """Mixin of :class:`EkfSlamBackend`: :meth:`update_ranges`."""

    def update_ranges(
        self: EkfSlamBackend, rid: int, t: float, readings: list[RangeObs]
    ) -> UpdateStats:
        stats = UpdateStats()
        if not self.use_observations:
            return stats
        nis_sum, nis_n = 0.0, 0
        rs, lm_rs = self.robot_range_sensor, self.config.range_sensor
        for o, i, j, sensor in self._targets(rid, readings, rs, lm_rs, self._pend_range):
            z, var, space = range_arrays([o], sensor)
            log_space = int(space[0]) == LOG_RANGE
            d = self.x[j : j + 2] - self.x[i : i + 2]
            r = max(float(np.hypot(*d)), 1e-6)
            u = d / r / (r if log_space else 1.0)
            H = np.zeros(self.x.size)
            H[i : i + 2], H[j : j + 2] = -u, u
            y = float(z[0]) - (np.log(r) if log_space else r)
            PH = self.P @ H
            s = float(H @ PH) + float(var[0])
            _, w = robust_scalar(y, s, robust_params(sensor), log_space, float(z[0]))
            nis_sum, nis_n = nis_sum + y * y / s, nis_n + 1
            if w <= 1e-9:
                stats.rejected += 1
                continue
            reff = float(var[0]) / w
            se = s - float(var[0]) + reff
            K = PH / se
            self.x = self.x + K * y
            IKH = np.eye(self.x.size) - np.outer(K, H)
            self.P = IKH @ self.P @ IKH.T + reff * np.outer(K, K)
        self.updates[rid] += 1
        stats.nis = 2.0 * nis_sum / nis_n if nis_n else 0.0  # per two dimensions
        return stats

    def _pend_range(self: EkfSlamBackend, i: int, o: RangeObs) -> None:
        """Keep a range to an unseen landmark; initialise it once triangulated."""
        sensor = self.config.range_sensor
        z, var, space = range_arrays([o], sensor)
        r, v = float(z[0]), float(var[0])
        if int(space[0]) == LOG_RANGE:
            r = float(np.exp(r))
            v = v * r * r
        kept = self.range_pending.setdefault(o.subject, [])
        kept.append((self.x[i : i + 2].copy(), self.P[i : i + 2, i : i + 2].copy(), r, v))
        del kept[: -sensor.triangulation_max_pending]
        c = np.array([k[0] for k in kept])
        C = np.array([k[1] for k in kept])
        fix = triangulate(c, C, np.array([k[2] for k in kept]), np.array([k[3] for k in kept]),
                          sensor.triangulation_min_angle_rad)  # fmt: skip
        if fix is None:
            return
        del self.range_pending[o.subject]
        self.lm_index[o.subject] = self._grow(fix.point, INIT_INFLATION * fix.cov)
