"""Landmarks known only by range, in a particle filter: a ring of Gaussians per particle.

The first range ``r`` to an unseen landmark from the (sampled) position ``s`` of particle
``i`` says only that the landmark is on the circle of radius ``r`` about ``s``: a ring, not a
Gaussian. Following the RBPF range-only SLAM of Blanco et al. (MRPT ``CBeacon``, IROS 2008),
particle ``i`` then holds the landmark as a mixture of ``B`` Gaussians spaced evenly on its
ring (``B = clip(2 pi r / ring_spacing_m, ring_min_modes, ring_max_modes)``, rounded up to
even), each with radial sigma the range's and tangential sigma ``spacing / ring_tangent_ratio``,
starting at a random angle per particle (with a bearing-dependent range scale,
``RangeSensor.range_scale_per_rad2``, each mode's radius is the range undone at that mode's
bearing from the particle's pose). Every later range updates each mode by its own
Kalman step and multiplies the mode's weight by its likelihood; ranges taken from elsewhere
favour the modes near the true position (two places leave two mirror modes, a third place one).
Modes more than ``mode_prune_log`` below a particle's best are dropped, and the columns no
particle uses any more are compacted away, so the cost falls as the ring narrows. Once the
particles carrying at least :data:`COLLAPSE_MASS` of the weight hold the landmark within
``collapse_sigma_m`` (their mixture's moment-matched sigma), every particle's mixture is
moment-matched to one Gaussian and the landmark becomes an ordinary FastSLAM landmark EKF.

Differences from MRPT, where it is unsound or vague: the likelihood is the full mixture
marginal ``log sum_k w_k N(z; h_k, S_k)`` with the ``-1/2 log S_k`` term (MRPT drops it,
which favours wide modes); the likelihood is robust (``RangeSensor.robust``); the ring is
started at a random phase per particle, so the particles do not all miss the truth by the
same half-spacing. Arrays are per particle first, ``(N, B, ...)``, like the rest of the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.estimator import compiled_range as kernels_range
from gateway.estimator.base import LOG_RANGE
from gateway.estimator.config import RangeSensor
from gateway.estimator.models import wrap

COLLAPSE_MASS = 0.95


@dataclass
class Ring:
    """One landmark as a mixture per particle (world frame, m)."""

    mu: np.ndarray  # (N,B,2)
    P: np.ndarray  # (N,B,2,2)
    lw: np.ndarray  # (N,B) normalised log-weights, -inf for a dropped mode


@dataclass
class RingMap:
    """The landmarks not yet collapsed, by id."""

    rings: dict[int, Ring] = field(default_factory=dict)

    def __contains__(self, lid: int) -> bool:
        return lid in self.rings

    def start(
        self, lid: int, x: np.ndarray, z: float, var: float, space: int, sensor: RangeSensor,
        rng: np.random.Generator,
    ) -> None:  # fmt: skip
        """A ring for landmark ``lid`` about each particle's position ``x[:, :2]`` (m) from the
        calibrated reading ``z`` with variance ``var`` (log metres when ``space`` is 1)."""
        n = x.shape[0]
        r = float(np.exp(z)) if space == LOG_RANGE else float(z)
        radial_var = var * r * r if space == LOG_RANGE else var
        b = int(np.ceil(2.0 * np.pi * r / sensor.ring_spacing_m))
        b = int(np.clip(b, sensor.ring_min_modes, sensor.ring_max_modes))
        b += b % 2
        spacing = 2.0 * np.pi * max(r, 1e-3) / b
        tangent_var = (spacing / sensor.ring_tangent_ratio) ** 2
        theta = rng.uniform(0.0, 2.0 * np.pi, (n, 1)) + 2.0 * np.pi * np.arange(b) / b
        c, s = np.cos(theta), np.sin(theta)
        rk = np.full((n, b), r)
        if space != LOG_RANGE and sensor.range_scale_per_rad2:
            # A bearing-dependent scale: each mode's radius at its own bearing from the pose.
            kb = sensor.range_scale_per_rad2 / (1.0 + sensor.range_scale_error)
            cmax = sensor.range_scale_max_bearing_rad
            bearing = np.minimum(np.abs(wrap(theta - x[:, None, 2])), cmax)
            rk = r / (1.0 + kb * bearing**2)
        mu = np.empty((n, b, 2))
        mu[..., 0] = x[:, None, 0] + rk * c
        mu[..., 1] = x[:, None, 1] + rk * s
        P = np.empty((n, b, 2, 2))
        P[..., 0, 0] = radial_var * c * c + tangent_var * s * s
        P[..., 1, 1] = radial_var * s * s + tangent_var * c * c
        P[..., 0, 1] = P[..., 1, 0] = (radial_var - tangent_var) * c * s
        self.rings[lid] = Ring(mu, P, np.full((n, b), -np.log(b)))

    def update(
        self, lid: int, x: np.ndarray, z: float, var: float, space: int, kb: float,
        rob: np.ndarray, sensor: RangeSensor,
    ) -> None:  # fmt: skip
        """Update ring ``lid`` by one reading at poses ``x`` (N,3); ``kb`` the reading's
        bearing-dependent scale (``base.range_bearing_scale``)."""
        g = self.rings[lid]
        kernels_range.update_ring(x, g.mu, g.P, g.lw, z, var, space, kb, rob, sensor.mode_prune_log)
        self._compact(g)

    def collapse_if_narrow(
        self, lid: int, weights: np.ndarray, sensor: RangeSensor
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Each particle's moment-matched Gaussian of ring ``lid`` (mean (N,2), cov (N,2,2)),
        removing the ring, once the particles holding :data:`COLLAPSE_MASS` of ``weights`` have
        it within ``collapse_sigma_m``; else None."""
        g = self.rings[lid]
        w = np.exp(g.lw)  # -inf -> 0
        m = np.einsum("nb,nba->na", w, g.mu)
        e = g.mu - m[:, None, :]
        C = np.einsum("nb,nbij->nij", w, g.P) + np.einsum("nb,nbi,nbj->nij", w, e, e)
        tr, det = C[:, 0, 0] + C[:, 1, 1], C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] ** 2
        largest = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
        narrow = largest <= sensor.collapse_sigma_m**2
        if float(weights[narrow].sum()) < COLLAPSE_MASS:
            return None
        del self.rings[lid]
        return m, 0.5 * (C + C.transpose(0, 2, 1))

    @staticmethod
    def _compact(g: Ring) -> None:
        """Drop the mode columns no particle uses: each particle's live modes moved first."""
        live = np.isfinite(g.lw)
        keep = int(live.sum(axis=1).max())
        if keep >= g.lw.shape[1] or keep == 0:
            return
        order = np.argsort(~live, axis=1, kind="stable")[:, :keep]
        g.lw = np.take_along_axis(g.lw, order, axis=1)
        g.mu = np.take_along_axis(g.mu, order[..., None], axis=1)
        g.P = np.take_along_axis(g.P, order[..., None, None], axis=1)

    def resample(self, idx: np.ndarray) -> None:
        for g in self.rings.values():
            g.mu, g.P, g.lw = g.mu[idx], g.P[idx], g.lw[idx]

    def estimate(self, lid: int, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ring's mean and covariance over particles and modes (world, m): for display."""
        g = self.rings[lid]
        w = weights[:, None] * np.exp(g.lw)
        w = w / w.sum()
        m = np.einsum("nb,nba->a", w, g.mu)
        e = g.mu - m
        C = np.einsum("nb,nbij->ij", w, g.P) + np.einsum("nb,nbi,nbj->ij", w, e, e)
        return m, C
