"""A robot's Gaussian posterior after a radio gap, the floor of its served covariance.

After a gap (or a re-localization) a robot's pose is spread wide (``Backend.diffuse``) and the
frames that follow narrow it again. The joint particle set carries every robot at once, so its
weights degenerate on the robot's wide posterior within a frame or two, and a resampling keeps a
few distinct particles: their mixture covariance is then much narrower than the posterior the
spread and the frames define (a single landmark, for one, fixes a ring around it, not a point),
and the set may settle on the wrong part of that ring (0.2-0.5 m and 0.1-0.2 rad off, the
error then taking 20-30 s of frames to decay) with a tight spread.

:class:`GapPosterior` keeps, per robot, that posterior as one Gaussian through the updates, an
EKF localizing against the particles' map with its *own* mean: it starts from the served
estimate plus the gap's spread, moves and grows with the same odometry and noise as every
particle (``kernels.propagate``), and each frame updates it with the range/bearing of mapped
landmarks and of seen robots (``S = R + H_m P_m H_m^T`` with the target's served covariance
``P_m``, the map consider term in it), linearised at its own mean. Innovations outside the gate
are left out.

The served covariance (``ParticleBackend.robot_estimates``) is, about the particles' weighted
mean ``m``: the particle mixture ``C`` (spread plus each particle's Gaussian, with the map
consider term), and what the post-gap Gaussian ``N(g, P)`` puts about ``m`` that ``C`` does not
cover: the positive eigen-part of ``P + (g - m)(g - m)^T - C``. ``P + (g - m)(g - m)^T`` is the
Gaussian's second moment about the served mean, so where the particles and the EKF agree the
floor is the EKF's covariance where it is wider, and where the particles settled on another
part of the ring than the EKF the served sigma covers the distance between them until the
frames bring the two together. Linearised at the particles' mean instead (its mean reset to
it every frame, as before), the Gaussian narrowed as fast at a wrong mean as at the right one:
offline (the arena, 20 outages, twelve schedules), 4.9 % of the poses served between outages
were beyond NEES2 10 (a consistent estimate: 0.7 %), 0.5 % with its own mean.

It changes no particle, weight or draw: estimates are exactly those without it. It exists for
``gap_posterior_window_s`` after a gap (30 s: the time a wrong re-find took to decay; where the
two estimates agree and the frames have narrowed it below the mixture it adds nothing), and
while it exists the robot's landmark sightings enter the map consider term with their error
beyond the landmark's as an independent one (``map_consider.MapConsider.sighted``: a re-found
robot's error is a new one per gap, not the error it carried before). Range-only frames end
it (it takes range/bearing information only).

Serving the Gaussian itself (``FilterConfig.serve_gap_posterior``): after a gap the EKF's mean
is the better estimate (offline, 1.5-3 s after a gap: 0.089 m and 0.044 rad off against the
particles' 0.151 m and 0.164 rad), so inside the window the served estimate is the EKF's own
mean ``g`` with the mirror image of the floor above: ``P (+) (C + d d^T) = P + pos(C + d d^T -
P)``, ``d = g - m`` (:meth:`GapPosterior.served`), the EKF's covariance where it covers the
particles' Gaussian about ``g``, and that second moment where it does not. Serving ``N(g, P)``
or ``N(g, P + pos(C - P))`` alone was over-confident offline (between ten outages, seeds 0-2,
mean NEES2 5.3 / 3.6 / 6.4 and 3.7 / 1.8 / 3.4, a consistent 2): ``P`` narrows with every frame
against the same landmarks as if their errors were independent, and where the particles and
the EKF disagree the truth is often between them. The hand-over at the window's end fades, not
switches: over its last ``gap_posterior_fade_s`` the served estimate is the two-component
mixture ``alpha N(g, P (+) (C + d d^T)) + (1 - alpha) N(m, C)``, ``alpha`` falling linearly from
1 to 0, so its mean moves from ``g`` to ``m`` along ``d`` and its covariance (the mixture's,
with ``alpha (1 - alpha) d d^T`` for the distance between the two) ends at the particles' own
``C``: neither the served pose nor its covariance jumps when the window ends. A
covariance-weighted fusion of the two was not chosen: both are conditioned on the same frames,
so fusing them as independent counts every frame twice (an over-confident served sigma).
Particles, weights and draws stay those without it; only the served pose and covariance change.
``FilterConfig.gap_posterior_cover`` (``f``) scales the ``d d^T``: offline ``f = 1`` gave mean
NEES2 between outages 1.31 (seeds 0-5; the floor above 1.84) at a position RMSE of 0.127 m
(0.210), ``f = 0.5`` 1.53 (seeds 0-3), ``f = 0`` 2.58; through the daemon (``bench/faults.py``,
20 unplugs) both ``f = 1`` and ``0.5`` were under-confident after the faults, so serving is
off by default (README, issue 24 item 8: the experiment's table).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.estimator import compiled as kernels
from gateway.estimator.models import wrap

POSITIVE_EPS = 1e-12  # m^2 / rad^2: an uncovered part smaller than this is no part


@dataclass
class GapPosterior:
    """One robot's post-gap Gaussian: ``mean`` (3,) and ``cov`` (3,3) world frame (m, rad),
    started at robot time ``t0`` (s)."""

    mean: np.ndarray
    cov: np.ndarray
    t0: float

    def propagate(self, moments: np.ndarray, q_xy: float) -> None:
        """Move along an odometry path with :func:`kernels.path_moments` ``moments``."""
        xbar, sigma = self.mean[None].copy(), self.cov[None].copy()
        kernels.propagate(xbar, sigma, moments, q_xy)
        self.mean, self.cov = xbar[0], sigma[0]

    def observe(
        self, targets: np.ndarray, target_cov: np.ndarray, z: np.ndarray, r11: np.ndarray,
        r22: np.ndarray, gate: float,
    ) -> None:  # fmt: skip
        """An EKF update with range/bearing ``z`` (K,2: m, rad) of targets at ``targets`` (K,2,
        m) with position covariances ``target_cov`` (K,2,2, m^2) and measurement variances
        ``r11``, ``r22``, linearised at this Gaussian's mean. Innovations with NIS above
        ``gate`` are left out (the particles' likelihood gates them too)."""
        mean = self.mean
        dx, dy = targets[:, 0] - mean[0], targets[:, 1] - mean[1]
        q = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(q)
        k = len(z)
        H = np.zeros((k, 2, 3))  # d(range, bearing) / d(x, y, theta)
        H[:, 0, 0], H[:, 0, 1] = -dx / r, -dy / r
        H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
        Hm = -H[:, :, :2]  # d(range, bearing) / d(target x, y)
        # The measurement noise with the target's covariance in it, and the innovation's.
        Rm = np.einsum("kab,kbc,kdc->kad", Hm, target_cov, Hm)
        Rm[:, 0, 0] += r11
        Rm[:, 1, 1] += r22
        S = Rm + np.einsum("kab,bc,kdc->kad", H, self.cov, H)
        nu = np.stack([z[:, 0] - r, wrap(z[:, 1] - (np.arctan2(dy, dx) - mean[2]))], axis=1)
        S_inv = np.linalg.inv(S)
        keep = np.einsum("ka,kab,kb->k", nu, S_inv, nu) <= gate
        if not keep.any():
            return
        # Information form of the kept terms: P+ = (P^-1 + H^T Rm^-1 H)^-1, and the mean's
        # step P+ H^T Rm^-1 nu (the Kalman gain's, K = P H^T S^-1 = P+ H^T Rm^-1).
        H, Rm_inv, nu = H[keep], np.linalg.inv(Rm[keep]), nu[keep]
        cov = np.linalg.inv(np.linalg.inv(self.cov) + np.einsum("kba,kbc,kcd->ad", H, Rm_inv, H))
        self.cov = 0.5 * (cov + cov.T)
        step = self.cov @ np.einsum("kba,kbc,kc->a", H, Rm_inv, nu)
        self.mean = np.array([mean[0] + step[0], mean[1] + step[1], wrap(mean[2] + step[2])])

    def served(
        self, mean: np.ndarray, cov: np.ndarray, alpha: float, cover: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The served estimate from this Gaussian and the particles' ``mean`` (3,) and
        ``cov`` (3,3): the mixture ``alpha N(g, P (+) (C + d d^T)) + (1 - alpha) N(m, C)``
        (module docstring), ``alpha`` in [0, 1] (1: this Gaussian's mean, 0: the particles');
        ``cover`` in [0, 1] scales the ``d d^T`` in ``P (+) (C + d d^T)``."""
        d = self.mean - mean
        d[2] = wrap(d[2])
        cov_g = self.cov + _positive_part(cov + cover * np.outer(d, d) - self.cov)
        out_mean = mean + alpha * d
        out_mean[2] = wrap(out_mean[2])
        out_cov = alpha * cov_g + (1.0 - alpha) * cov + alpha * (1.0 - alpha) * np.outer(d, d)
        return out_mean, 0.5 * (out_cov + out_cov.T)

    def uncovered(self, cov: np.ndarray, served_mean: np.ndarray) -> np.ndarray:
        """What this Gaussian puts about ``served_mean`` (3,) that the covariance ``cov`` (3,3)
        does not cover: the positive eigen-part of ``P + d d^T - cov``, ``d`` this mean minus
        ``served_mean`` (heading wrapped) (3,3; zero when ``cov`` covers it)."""
        d = self.mean - served_mean
        d[2] = wrap(d[2])
        return _positive_part(self.cov + np.outer(d, d) - cov)


def _positive_part(a: np.ndarray) -> np.ndarray:
    """The positive eigen-part of the symmetric part of ``a`` (3,3)."""
    vals, vecs = np.linalg.eigh(0.5 * (a + a.T))
    vals = np.where(vals > POSITIVE_EPS, vals, 0.0)
    return (vecs * vals) @ vecs.T
