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

Each landmark's reported covariance adds its own variance. A robot's reported pose covariance
adds what its fixes inherit from the map (:meth:`MapConsider.fixed`): a frame moves the robot's
pose by the Kalman gain of its mapped landmarks (linearised at the particles' mean pose, the
mixture covariance before the frame as the prior, the landmark's particle covariance in the
measurement noise), so the robot's world-frame error is ``sum_l B_l e_l`` over the landmarks'
errors ``e_l``, with ``B <- (I - K H) B`` (what the frame keeps of the earlier fixes) and
``B_l += -K_l H_m,l`` (what it takes from landmark ``l``; ``H_m`` the measurement's Jacobian in
the landmark). The landmarks' errors are taken as the landmark variance takes its observers':
the inherited parts as one error (``sd_l`` times a common 2-vector), the measurement parts
independent, so the robot adds ``c c^T + sum_l B_l B_l^T / info_l``, ``c = sum_l sd_l B_l``
(3,2). A landmark the frame cannot place the robot by (first seen, or wide in the particles'
map) has little gain and adds little; a robot re-found after a gap (a wide prior) takes the
frame's landmarks whole; heading and position get what the geometry gives them. No free
parameter; NEES against ground truth checks it (README, "The map's own error").
"""

from __future__ import annotations

import numpy as np

POSE_FLOOR = np.eye(3) * 1e-9  # m^2 / rad^2: keeps a collapsed prior invertible


class MapConsider:
    """Per landmark (``index``: landmark id -> slot): the information-weighted sum of the
    observers' sigmas (m, ``sd_sum``), the weights' sum (1/m^2, ``weight``) and the summed
    per-axis measurement information (1/m^2, ``info``); per robot, its pose error's gains on
    the landmarks' errors (``gains``: (3, slots, 2), rad/m in the heading row) and the
    covariance (3,3; m^2, m rad, rad^2) added to its reported pose covariance
    (``robot_cov``)."""

    def __init__(self) -> None:
        self.index: dict[int, int] = {}
        self.sd_sum = np.zeros(16)
        self.weight = np.zeros(16)
        self.info = np.zeros(16)
        self.gains: dict[int, np.ndarray] = {}
        self.robot_cov: dict[int, np.ndarray] = {}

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
        r11: np.ndarray, r22: np.ndarray,
    ) -> None:  # fmt: skip
        """Robot ``rid`` saw landmarks ``lids`` at ranges ``r`` (m) with range/bearing
        variances ``r11`` (m^2), ``r22`` (rad^2); ``observer_var`` (m^2 per axis, one or one
        per sighting) is the variance each placement inherits from the observer's pose."""
        idx = self._slots(lids)
        sd = np.sqrt(np.maximum(np.broadcast_to(observer_var, r.shape), 0.0))
        # Per-axis information of a sighting's position fix: range along, r*bearing across.
        info = 2.0 / (r11 + r * r * r22)
        if len(set(lids)) == len(lids):
            self.sd_sum[idx] += info * sd
            self.weight[idx] += info
            self.info[idx] += info
        else:  # a landmark twice in one batch: unbuffered adds
            np.add.at(self.sd_sum, idx, info * sd)
            np.add.at(self.weight, idx, info)
            np.add.at(self.info, idx, info)

    def fixed(self, rid: int, lids: list[int], keep: np.ndarray, gains: np.ndarray) -> None:
        """Robot ``rid``'s frame placed it by landmarks ``lids`` (each once): of its earlier
        gains it keeps ``keep @ B`` (``keep`` (3,3): ``I - K H``), and takes ``gains``
        (K,3,2: ``-K_l H_m,l``) on theirs; its added covariance follows (the class docstring's
        ``c c^T + sum_l B_l B_l^T / info_l``, over the landmarks sighted so far)."""
        idx = self._slots(lids)
        size = self.info.shape[0]
        G = self.gains.get(rid, np.zeros((3, 0, 2)))  # B_l as G[:, l, :]
        if G.shape[1] < size:
            G = np.concatenate([G, np.zeros((3, size - G.shape[1], 2))], axis=1)
        G = (keep @ G.reshape(3, -1)).reshape(3, size, 2)
        G[:, idx] += gains.transpose(1, 0, 2)
        self.gains[rid] = G
        self.robot_cov[rid] = self._inherited(G)

    def _inherited(self, G: np.ndarray) -> np.ndarray:
        """``c c^T + sum_l B_l B_l^T / info_l`` for gains ``G`` (3, slots, 2)."""
        on = self.weight > 0
        sd = np.divide(self.sd_sum, self.weight, out=np.zeros_like(self.sd_sum), where=on)
        meas = np.divide(1.0, self.info, out=np.zeros_like(self.info), where=on)
        c = G.transpose(0, 2, 1) @ sd  # (3,2)
        flat = G.reshape(3, -1)
        return c @ c.T + (flat * np.repeat(meas, 2)) @ flat.T

    def forget(self, rid: int) -> None:
        """Robot ``rid`` was placed anew (a reset pose): it owes the map nothing yet."""
        self.gains.pop(rid, None)
        self.robot_cov.pop(rid, None)

    def merged(self, other: MapConsider) -> MapConsider:
        """One consider term over both terms' landmarks and robots (a landmark or robot both
        know: this term's)."""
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
        for src in (other, self):  # each robot's gains moved to the merged slots
            for rid, G in src.gains.items():
                moved = np.zeros((3, size, 2))
                for lid, i in src.index.items():
                    if i < G.shape[1]:
                        moved[:, out.index[lid]] = G[:, i]
                out.gains[rid] = moved
        out.robot_cov = other.robot_cov | self.robot_cov
        return out


def placement_var(pose_cov: np.ndarray, heading: float, r: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-axis variance (m^2, (K,)) that sightings at ranges ``r`` (m) and bearings ``b``
    (rad) inherit from an observer at heading ``heading`` (rad) with pose covariance
    ``pose_cov`` (3,3; m^2, m rad, rad^2): ``trace(J P J^T) / 2``,
    ``J = [I, r (-sin phi, cos phi)]``, ``phi = heading + b``."""
    phi = heading + b
    jx, jy = -r * np.sin(phi), r * np.cos(phi)
    P = pose_cov
    xx = P[0, 0] + 2.0 * jx * P[0, 2] + jx * jx * P[2, 2]
    yy = P[1, 1] + 2.0 * jy * P[1, 2] + jy * jy * P[2, 2]
    return 0.5 * (xx + yy)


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


def frame_gains(
    mean: np.ndarray, cov: np.ndarray, lm: np.ndarray, lm_cov: np.ndarray, z: np.ndarray,
    r11: np.ndarray, r22: np.ndarray, gate: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """A frame's range/bearing ``z`` (K,2: m, rad) of landmarks at ``lm`` (K,2, world m) with
    particle covariances ``lm_cov`` (K,2,2) and measurement variances ``r11``, ``r22``, taken by
    a robot with prior pose ``mean`` (3,) and covariance ``cov`` (3,3): what the robot's pose
    keeps of its prior error, ``I - K H`` (3,3), and its gain on each landmark's position
    error, ``-K_l H_m,l`` (K,3,2). ``K`` is the Kalman gain of the frame linearised at
    ``mean``, the landmark covariance in the measurement noise; a sighting whose innovation's
    NIS is above ``gate`` has no gain (the particles' likelihood gates it too)."""
    dx, dy = lm[:, 0] - mean[0], lm[:, 1] - mean[1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    H = np.zeros((len(z), 2, 3))  # d(range, bearing) / d(x, y, theta)
    H[:, 0, 0], H[:, 0, 1] = -dx / r, -dy / r
    H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
    Hm = -H[:, :, :2]  # d(range, bearing) / d(landmark x, y)
    Rm = Hm @ lm_cov @ Hm.transpose(0, 2, 1)
    Rm[:, 0, 0] += r11
    Rm[:, 1, 1] += r22
    S = Rm + H @ cov @ H.transpose(0, 2, 1)
    db = z[:, 1] - (np.arctan2(dy, dx) - mean[2])
    nu = np.stack([z[:, 0] - r, np.arctan2(np.sin(db), np.cos(db))], axis=1)
    kept = (nu[:, None, :] @ inv2(S) @ nu[:, :, None])[:, 0, 0] <= gate
    HtRi = H.transpose(0, 2, 1) @ inv2(Rm) * kept[:, None, None]  # (K,3,2)
    prior_info = np.linalg.inv(cov + POSE_FLOOR)
    post = np.linalg.inv(prior_info + (HtRi @ H).sum(0))
    return post @ prior_info, -(post @ HtRi) @ Hm


def inv2(A: np.ndarray) -> np.ndarray:
    """The inverses of 2x2 matrices ``A`` (K,2,2), in closed form."""
    a, b, c, d = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    out = np.stack([d, -b, -c, a], axis=1).reshape(-1, 2, 2)
    return out / (a * d - b * c)[:, None, None]
