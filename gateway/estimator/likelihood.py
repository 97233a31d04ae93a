"""Likelihoods of observed targets from candidate poses, over (N, K) pairs, for the proposal.

Range/bearing (:class:`Targets`): a *target* is anything observed at a Gaussian position: a
landmark's per-particle EKF (mean, 2x2 covariance) or, for a robot-robot observation, the
observed robot's pose Gaussian in the same particle. The likelihood is the marginal
``N(z; h(x, m), S)`` with ``S = H_m P_m H_m^T + R`` (eq. 9's fitness uses it in log form; eq.
11-14 are the special case of a robot target with ``P_m`` its position covariance). The
arithmetic is in :mod:`gateway.estimator.kernels`.

Range-only (:class:`RangeTargets`): each target is a Gaussian mixture per particle (a landmark
still known only as a ring of modes, or one mode), the likelihood robust and marginal over the
modes (:mod:`gateway.estimator.kernels_range`).

Both give the particle filter's proposal the same five operations: ``loglik``, ``mean_nis``,
``log_posterior`` (the swarm's fitness), ``laplace_sample`` and ``dof`` (measurement
dimensions per target: the NIS of a consistent fit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.estimator import compiled as kernels
from gateway.estimator import compiled_range as kernels_range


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
    dof = 2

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

    def loglik(self, pose: np.ndarray) -> np.ndarray:
        """Total robust log-likelihood per pose (N,)."""
        return kernels.loglik(np.ascontiguousarray(pose), *self.args(), self.gate)

    def mean_nis(self, pose: np.ndarray) -> float:
        """Mean NIS over all (particle, target) pairs (2 = consistent)."""
        return float(kernels.mean_nis(np.ascontiguousarray(pose), *self.args()))

    def log_posterior(self, pose: np.ndarray, xbar: np.ndarray, prec: np.ndarray) -> np.ndarray:
        return kernels.log_posterior(pose, xbar, prec, *self.args(), self.gate)

    def laplace_sample(
        self, xbar: np.ndarray, sigma: np.ndarray, prec: np.ndarray, lin: np.ndarray,
        steps: int, eps: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        return kernels.laplace_sample(
            xbar, sigma, prec, np.ascontiguousarray(lin), *self.args(), self.gate, steps, eps
        )


@dataclass(slots=True)
class RangeTargets:
    """K range-only readings as seen by N particles: target mixtures ``mu (N,K,B,2)``,
    ``p11, p12, p22, lw (N,K,B)``; readings ``z, var (K,)`` and ``space (K,)`` (0 metres, 1
    log metres), ``kb (K,)`` the bearing-dependent scale (``base.range_bearing_scale``); ``rob``
    the robust likelihood (``base.robust_params``)."""

    mu: np.ndarray
    p11: np.ndarray
    p12: np.ndarray
    p22: np.ndarray
    lw: np.ndarray
    z: np.ndarray
    var: np.ndarray
    space: np.ndarray
    kb: np.ndarray
    rob: np.ndarray
    heading_var: np.ndarray | None = None  # (N,) rad^2, set by laplace_sample
    dof = 1

    def args(self) -> tuple:
        return self.mu, self.p11, self.p12, self.p22, self.lw, self.z, self.var, self.space, self.kb

    def loglik(self, pose: np.ndarray) -> np.ndarray:
        return kernels_range.loglik(np.ascontiguousarray(pose), *self.args(), self.rob)

    def mean_nis(self, pose: np.ndarray) -> float:
        """Mean NIS per reading (1 = consistent)."""
        pose = np.ascontiguousarray(pose)
        return float(kernels_range.mean_nis(pose, *self.args(), float(self.rob[3])))

    def log_posterior(self, pose: np.ndarray, xbar: np.ndarray, prec: np.ndarray) -> np.ndarray:
        return kernels_range.log_posterior(pose, xbar, prec, *self.args(), self.rob)

    def laplace_sample(
        self, xbar: np.ndarray, sigma: np.ndarray, prec: np.ndarray, lin: np.ndarray,
        steps: int, eps: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The draws (N,3) and weight increments (N,); the heading is Rao-Blackwellised:
        ``x[:, 2]`` is its mean given the drawn position and :attr:`heading_var` its
        variance (``kernels_range.laplace_sample``)."""
        x, dlogw, self.heading_var = kernels_range.laplace_sample(
            xbar, sigma, prec, np.ascontiguousarray(lin), *self.args(), self.rob, steps, eps
        )
        return x, dlogw


def loglik(pose: np.ndarray, t: Targets) -> np.ndarray:
    """Total robust log-likelihood per pose (N,)."""
    return t.loglik(pose)


def mean_nis(pose: np.ndarray, t: Targets) -> float:
    """Mean normalised innovation squared over all (particle, target) pairs (2 = consistent)."""
    return t.mean_nis(pose)
