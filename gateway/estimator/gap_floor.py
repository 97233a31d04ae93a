"""A robot's Gaussian posterior after a radio gap, the floor of its served covariance.

After a gap (or a re-localization) a robot's pose is spread wide (``Backend.diffuse``) and the
frames that follow narrow it again. The joint particle set carries every robot at once, so its
weights degenerate on the robot's wide posterior within a frame or two, and a resampling keeps a
few distinct particles: their mixture covariance is then much narrower than the posterior the
spread and the frames define (a single landmark, for one, fixes a ring around it, not a point),
and the served sigma is over-confident while the set sorts itself out.

:class:`GapPosterior` keeps, per robot, that posterior as one Gaussian through the updates, as an
EKF localizing against the particles' map would: it starts from the served covariance plus the
gap's spread, grows with the same odometry noise as every particle (``kernels.propagate``), and
takes each frame's information ``H^T S^-1 H`` (range/bearing of mapped landmarks and of seen
robots; ``S = R + H_m P_m H_m^T`` with the target's covariance ``P_m``), linearised at the
particles' weighted mean pose. The served covariance is the particle mixture's with the part of
this Gaussian it does not cover added: ``C + max(P - C, 0)`` (the positive eigen-part).

It changes no particle, weight or draw: estimates are exactly those without it, and it exists
only for ``gap_posterior_window_s`` after a gap (where the frames have narrowed it below the
mixture it adds nothing). Range-only frames end it (it takes range/bearing information only).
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
        self, mean: np.ndarray, targets: np.ndarray, target_cov: np.ndarray, z: np.ndarray,
        r11: np.ndarray, r22: np.ndarray, gate: float,
    ) -> None:  # fmt: skip
        """Range/bearing ``z`` (K,2: m, rad) of targets at ``targets`` (K,2, m) with position
        covariances ``target_cov`` (K,2,2, m^2) and measurement variances ``r11``, ``r22``,
        taken from the pose ``mean`` (3,) (the particles' weighted mean before this frame: the
        linearisation point). Innovations with NIS above ``gate`` are left out (the particles'
        likelihood gates them too)."""
        self.mean = np.asarray(mean, float).copy()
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
        # Information of the kept terms.
        info = np.einsum("kba,kbc,kcd->ad", H[keep], np.linalg.inv(Rm[keep]), H[keep])
        cov = np.linalg.inv(np.linalg.inv(self.cov) + info)
        self.cov = 0.5 * (cov + cov.T)

    def uncovered(self, cov: np.ndarray) -> np.ndarray:
        """The part of this Gaussian's covariance that ``cov`` (3,3) does not cover: the
        positive eigen-part of ``self.cov - cov`` (3,3; zero when ``cov`` covers it)."""
        d = self.cov - cov
        vals, vecs = np.linalg.eigh(0.5 * (d + d.T))
        vals = np.where(vals > POSITIVE_EPS, vals, 0.0)
        return (vecs * vals) @ vecs.T
