"""Range/bearing likelihood of observed targets from candidate poses, over (N, K) pairs.

A *target* is anything observed at a Gaussian position: a landmark's per-particle EKF
(mean, 2x2 covariance) or, for a robot-robot observation, the observed robot's pose Gaussian in
the same particle. The likelihood is the marginal ``N(z; h(x, m), S)`` with
``S = H_m P_m H_m^T + R`` (eq. 9's fitness uses it in log form; eq. 11-14 are the special case of
a robot target with ``P_m`` its position covariance). The arithmetic is in
:mod:`gateway.estimator.kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.estimator import compiled as kernels


@dataclass(slots=True)
class Targets:
    """K observed targets as seen by N particles.

    mu (N,K,2) target means; p11, p12, p22 (N,K) target covariances; z (K,2) measured range and
    bearing; r11, r22 (K,) measurement variances; gate: NIS cap of the robust likelihood.
    """

    mu: np.ndarray
    p11: np.ndarray
    p12: np.ndarray
    p22: np.ndarray
    z: np.ndarray
    r11: np.ndarray
    r22: np.ndarray
    gate: float

    @classmethod
    def of(
        cls, mu: np.ndarray, P: np.ndarray, z: np.ndarray, r11: np.ndarray, r22: np.ndarray,
        gate: float,
    ) -> Targets:  # fmt: skip
        """From target covariances ``P (N,K,2,2)``."""
        c = np.ascontiguousarray
        return cls(
            c(mu), c(P[..., 0, 0]), c(P[..., 0, 1]), c(P[..., 1, 1]), c(z), c(r11), c(r22), gate
        )

    def args(self) -> tuple:
        return self.mu, self.p11, self.p12, self.p22, self.z, self.r11, self.r22


def loglik(pose: np.ndarray, t: Targets) -> np.ndarray:
    """Total robust log-likelihood per pose (N,)."""
    return kernels.loglik(np.ascontiguousarray(pose), *t.args(), t.gate)


def mean_nis(pose: np.ndarray, t: Targets) -> float:
    """Mean normalised innovation squared over all (particle, target) pairs (2 = consistent)."""
    return float(kernels.mean_nis(np.ascontiguousarray(pose), *t.args()))
