"""Range/bearing likelihood of observed targets from candidate poses, vectorised over (N, K).

A *target* is anything observed at a Gaussian position: a landmark's per-particle EKF
(mean, 2x2 covariance) or another robot's current estimate. The likelihood is the marginal
``N(z; h(x, m), S)`` with ``S = H_m P_m H_m^T + R`` (eq. 9's fitness uses it in log form; eq. 11-14
are the special case of a robot target with ``P_m`` its position covariance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.estimator.models import LOG_2PI, predict_obs, sym2_inv, wrap


@dataclass(slots=True)
class Targets:
    """K observed targets as seen by N particles.

    mu (N,K,2) target means; p11, p12, p22 (N,K) target covariances; z (K,2) measured range and
    bearing; r11, r22 (K,) measurement variances.
    """

    mu: np.ndarray
    p11: np.ndarray
    p12: np.ndarray
    p22: np.ndarray
    z: np.ndarray
    r11: np.ndarray
    r22: np.ndarray
    gate: float

    @property
    def k(self) -> int:
        return self.z.shape[0]


@dataclass(slots=True)
class Innovation:
    """Innovations and their statistics at a set of poses (all (N,K) arrays)."""

    nu_r: np.ndarray
    nu_b: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    r: np.ndarray
    q: np.ndarray
    si11: np.ndarray
    si12: np.ndarray
    si22: np.ndarray
    nis: np.ndarray
    loglik: np.ndarray  # (N,K), robust: NIS capped at the gate


def innovate(pose: np.ndarray, t: Targets) -> Innovation:
    """Innovations of targets ``t`` at poses (N,3)."""
    r, b, dx, dy, q = predict_obs(pose[:, None, :], t.mu)
    h11, h12 = dx / r, dy / r
    h21, h22 = -dy / q, dx / q
    a11 = h11 * t.p11 + h12 * t.p12
    a12 = h11 * t.p12 + h12 * t.p22
    a21 = h21 * t.p11 + h22 * t.p12
    a22 = h21 * t.p12 + h22 * t.p22
    s11 = a11 * h11 + a12 * h12 + t.r11
    s12 = a11 * h21 + a12 * h22
    s22 = a21 * h21 + a22 * h22 + t.r22
    i11, i12, i22, logdet = sym2_inv(s11, s12, s22)
    nu_r = t.z[:, 0] - r
    nu_b = wrap(t.z[:, 1] - b)
    nis = nu_r * nu_r * i11 + 2 * nu_r * nu_b * i12 + nu_b * nu_b * i22
    ll = -0.5 * (np.minimum(nis, t.gate) + logdet + 2 * LOG_2PI)
    return Innovation(nu_r, nu_b, dx, dy, r, q, i11, i12, i22, nis, ll)


def loglik(pose: np.ndarray, t: Targets) -> np.ndarray:
    """Total log-likelihood per pose (N,)."""
    return innovate(pose, t).loglik.sum(axis=1)


def pose_information(inn: Innovation) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton terms w.r.t. the pose: ``(sum H^T S^-1 H (N,3,3), sum H^T S^-1 nu (N,3))``."""
    r, q, dx, dy = inn.r, inn.q, inn.dx, inn.dy
    # Pose Jacobian rows: range [-dx/r, -dy/r, 0], bearing [dy/q, -dx/q, -1].
    H = np.empty((*r.shape, 2, 3))
    H[..., 0, 0] = -dx / r
    H[..., 0, 1] = -dy / r
    H[..., 0, 2] = 0.0
    H[..., 1, 0] = dy / q
    H[..., 1, 1] = -dx / q
    H[..., 1, 2] = -1.0
    Si = np.empty((*r.shape, 2, 2))
    Si[..., 0, 0] = inn.si11
    Si[..., 0, 1] = Si[..., 1, 0] = inn.si12
    Si[..., 1, 1] = inn.si22
    # Down-weight gated (outlier) terms so the proposal does not chase them.
    keep = (inn.nis <= 30.0)[..., None, None]
    SiH = (Si @ H) * keep  # (N,K,2,3)
    info = np.einsum("nkia,nkib->nab", H, SiH)
    nu = np.stack([inn.nu_r, inn.nu_b], axis=-1)  # (N,K,2)
    grad = np.einsum("nkia,nki->na", SiH, nu)
    return info, grad
