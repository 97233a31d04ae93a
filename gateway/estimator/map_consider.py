"""The map's world-frame uncertainty, a consider term on the particle filters' covariances.

Once the particles' lineages coalesce they share one map, whose per-particle landmark EKFs
have averaged hundreds of sightings as if the observers' pose errors were independent, so the
map's own error in world coordinates is missing from every reported covariance (Bailey et al.
2006). :class:`MapConsider` puts it back as a Schmidt-style consider term: no particle, weight
or draw depends on it.

Each sighting of a landmark places it at ``x + r (cos phi, sin phi)``, ``phi = theta + b``,
from the observer's pose ``(x, theta)``. The error that placement inherits from the observer
is ``J e`` with ``J = [I, r (-sin phi, cos phi)]``: its position error *and* its heading error
times the range (at 3 m a heading sigma of 0.02 rad is 6 cm, more than the position sigma of
a robot localized against the map). Its per-axis variance is ``trace(J P J^T) / 2``, ``P``
the observer's persistent pose error at the frame (:func:`observer_cov`: the particle
mixture's position block before the frame's update, its heading variance after it).

``P`` is the mixture's, relative to the particles' map, not the served covariance with the
robot's own consider term in it: a sighting would then re-add the variance of the landmark
the robot is localized against to that landmark at every frame, and the arena's landmark
sigmas ran away to 0.4 m against 0.05-0.13 m errors.

A landmark's world-frame variance is then ``(weighted mean of those sigmas)^2 + 1 / sum(info)``:

* the observers' errors are treated as fully correlated (one robot's pose error persists over
  its many sightings of a landmark, so they do not average out); the mean is weighted by each
  sighting's measurement information, the share a sighting has in the EKF's mean (each
  particle's EKF takes the sampled pose as exact and weighs a sighting by its measurement noise
  alone);
* the measurement errors are independent and do average: ``info`` is the summed per-axis
  information ``2 / (r11 + r^2 r22)`` of the sightings.

A sighting by a robot being re-found after a radio gap (its post-gap Gaussian live,
``gap_floor``) is the exception: the gap ended the error the robot carried, and the error it
is re-found with is a new draw per gap, which the next gaps do not repeat. The part of its
inherited variance beyond the landmark's persistent sigma goes with the measurement's, as an
independent error (the sighting's information ``1 / (1 / info + excess)``); the part up to it
is persistent as any sighting's, so a well-placed re-found robot still counts, and a landmark
nothing else has placed takes all of it. Counted as persistent, the sightings of 20 outages
(half the map's sighting information over that span, at an observer sigma of 0.08 m against
0.04 m outside the windows) widened every landmark's term from 0.045 m to 0.075 m and with it
every robot's served sigma long after the outages, on a map no further off than without them
(offline arena, seeds 0-11). With all of a re-found sighting independent (a first form), a
landmark first mapped in a window kept that one sighting's sigma for good
(``bench/map_consider.py``, seed 0, 10-90 s after 10 outages: the robots' consider sigma
0.123 m, 0.047 m without outages; 0.049 m with the rule above).

A robot's reported position covariance adds the mean of that variance over the landmarks its
latest frame placed it by (those already mapped: a landmark first seen in the frame is only as
good as that one sighting, and the robot's pose does not rest on it); each landmark's reported
covariance adds its own. No free parameter; NEES
against ground truth checks it (README, "The map's own error").
"""

from __future__ import annotations

import math

import numpy as np

from gateway.estimator import compiled as kernels


class MapConsider:
    """Per landmark (``index``: landmark id -> slot): the information-weighted sum of the
    observers' sigmas (m, ``sd_sum``), the weights' sum (1/m^2, ``weight``) and the summed
    per-axis measurement information (1/m^2, ``info``); per robot, the variance (m^2, per axis)
    added to its reported position covariance (``robot_var``)."""

    def __init__(self) -> None:
        self.index: dict[int, int] = {}
        self.sd_sum = np.zeros(16)
        self.weight = np.zeros(16)
        self.info = np.zeros(16)
        self.robot_var: dict[int, float] = {}

    def _slots(self, lids: list[int]) -> np.ndarray:
        for lid in lids:
            if lid not in self.index:
                self.index[lid] = len(self.index)
        if len(self.index) > self.info.shape[0]:
            grow = len(self.index)
            self.sd_sum, self.weight, self.info = (
                np.concatenate([a, np.zeros(grow)]) for a in (self.sd_sum, self.weight, self.info)
            )
        return np.array([self.index[lid] for lid in lids])

    def _var(self, idx: np.ndarray) -> np.ndarray:
        return (self.sd_sum[idx] / self.weight[idx]) ** 2 + 1.0 / self.info[idx]

    def landmark_var(self, lid: int) -> float:
        """Landmark ``lid``'s world-frame variance per axis (m^2; 0 if never sighted)."""
        i = self.index.get(lid)
        if i is None or not self.weight[i]:
            return 0.0
        return float(self._var(np.array([i]))[0])

    def sighted(
        self, rid: int, observer_var: float | np.ndarray, lids: list[int], r: np.ndarray,
        r11: np.ndarray, r22: np.ndarray, placed_by: np.ndarray | None = None,
        independent: bool = False,
    ) -> None:  # fmt: skip
        """Robot ``rid`` saw landmarks ``lids`` at ranges ``r`` (m) with range/bearing
        variances ``r11`` (m^2), ``r22`` (rad^2); ``observer_var`` (m^2 per axis, one or one
        per sighting) is the variance each placement inherits from the observer's pose.
        ``placed_by`` (bool per sighting; default all): the landmarks the frame placed the robot
        by, those mapped before it. The robot's term is their mean variance; a frame of landmarks
        first seen leaves it as it was (they are only as good as this sighting, and the robot's
        pose does not rest on them). ``independent`` (a robot being re-found after a gap):
        the part of the observer's variance beyond the landmark's persistent sigma is
        independent of the other sightings' and goes with the measurement's; the part up to
        it (all of it for a landmark nothing has placed yet) is persistent as any sighting's."""
        idx = self._slots(lids)
        var = np.empty(r.shape)
        var[...] = observer_var
        placed = np.ones(idx.shape, bool) if placed_by is None else np.asarray(placed_by, bool)
        # One compiled pass (kernels.consider_sighted): per sighting the per-axis information
        # of its position fix, 2 / (r11 + r^2 r22) (range along, r*bearing across), the
        # information-weighted sigma added to the landmark's sum; then the placed mean.
        mean = kernels.consider_sighted(
            self.sd_sum, self.weight, self.info, idx, var, r, r11, r22, placed, independent
        )
        if not math.isnan(mean):
            self.robot_var[rid] = float(mean)

    def merged(self, other: MapConsider) -> MapConsider:
        """One consider term over both terms' landmarks and robots (a landmark both know: this
        term's)."""
        out = MapConsider()
        lids = list(self.index) + [lid for lid in other.index if lid not in self.index]
        out.index = {lid: k for k, lid in enumerate(lids)}
        size = max(len(lids), out.info.shape[0])
        out.sd_sum, out.weight, out.info = np.zeros(size), np.zeros(size), np.zeros(size)
        for src in (other, self):  # this term's entries last: its copy wins
            for lid, i in src.index.items():
                j = out.index[lid]
                out.sd_sum[j], out.weight[j] = src.sd_sum[i], src.weight[i]
                out.info[j] = src.info[i]
        out.robot_var = self.robot_var | other.robot_var
        return out


def placement_var(pose_cov: np.ndarray, heading: float, r: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-axis variance (m^2, (K,)) that sightings at ranges ``r`` (m) and bearings ``b``
    (rad) inherit from an observer at heading ``heading`` (rad) with pose covariance
    ``pose_cov`` (3,3; m^2, m rad, rad^2): ``trace(J P J^T) / 2``,
    ``J = [I, r (-sin phi, cos phi)]``, ``phi = heading + b`` (one compiled pass)."""
    f = np.asarray
    return kernels.placement_var(f(pose_cov, float), float(heading), f(r, float), f(b, float))


def observer_cov(prior_xy_cov: np.ndarray, posterior_heading_var: float) -> np.ndarray:
    """The observer's persistent pose error at a frame (3,3; m^2, rad^2): its x-y mixture
    covariance before the frame's update (``prior_xy_cov``, 2,2), its heading variance after
    it, no cross terms.

    Position: the odometry since the previous frame (0.38 s in the arena) adds little to it,
    and the frame's own landmarks would narrow it relative to themselves (circular), so the
    prior is the position error the robot brings (arena, 5 robots mapping, median sigma
    0.027 m before and 0.025 m after). Heading: the prior is mostly the turn-rate noise since
    the previous frame, independent from frame to frame, which the frame's bearings remove
    (median sigma 0.043 rad before, 0.017 rad after); taken as persistent, the prior made the
    arena's landmarks under-confident (mean NEES2 0.6 over seeds 0-5, a consistent map: 2;
    README, "The map's own error").
    """
    out = np.zeros((3, 3))
    out[:2, :2] = prior_xy_cov
    out[2, 2] = posterior_heading_var
    return out
