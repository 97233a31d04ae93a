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
    range_bearing_scale,
    range_without_bearing,
    robust_params,
    robust_scalar,
)
from gateway.estimator.models import wrap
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
            kb = float(range_bearing_scale([o], sensor)[0])
            H = np.zeros(self.x.size)
            h = self._range_model(H, i, j, log_space, kb, sensor.range_scale_max_bearing_rad)
            y = float(z[0]) - h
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

    def _range_model(
        self: EkfSlamBackend, H: np.ndarray, i: int, j: int, log_space: bool, kb: float,
        cmax: float,
    ) -> float:  # fmt: skip
        """The predicted range from the robot at state index ``i`` to the target at ``j``
        (``kernels_range`` module docstring: ``|d| (1 + kb c^2)``, or ``ln |d|``), its Jacobian
        written into ``H`` (the robot's heading at ``i + 2`` when the bearing term applies)."""
        d = self.x[j : j + 2] - self.x[i : i + 2]
        r = max(float(np.hypot(*d)), 1e-6)
        u = d / r
        if log_space:
            H[i : i + 2], H[j : j + 2] = -u / r, u / r
            return float(np.log(r))
        if not kb:
            H[i : i + 2], H[j : j + 2] = -u, u
            return r
        c = float(wrap(np.arctan2(d[1], d[0]) - self.x[i + 2]))
        held = abs(c) >= cmax
        c = float(np.clip(c, -cmax, cmax))
        g = 1.0 + kb * c * c
        hm = g * u
        if not held:
            hm = hm + 2.0 * kb * c * np.array([-d[1], d[0]]) / r
            H[i + 2] = -2.0 * kb * c * r
        H[i : i + 2], H[j : j + 2] = -hm, hm
        return r * g

    def _pend_range(self: EkfSlamBackend, i: int, o: RangeObs) -> None:
        """Keep a range to an unseen landmark; initialise it once triangulated."""
        sensor = self.config.range_sensor
        z, var, space = range_arrays([o], sensor)
        r, v = float(z[0]), float(var[0])
        if int(space[0]) == LOG_RANGE:
            r = float(np.exp(r))
            v = v * r * r
        else:
            kb = float(range_bearing_scale([o], sensor)[0])
            r, v = range_without_bearing(r, v, kb, sensor.range_scale_max_bearing_rad)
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
