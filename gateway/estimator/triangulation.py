"""A point from ranges taken at several known places (a landmark's delayed initialisation).

Inputs (world frame, m): the places ``c (K,2)`` with their position covariances ``C (K,2,2)``,
the ranges ``r (K,)`` and their variances ``v (K,)``. Two circles meet in two mirror points
(``a = (r1^2 - r2^2 + D^2) / 2D``, ``h = sqrt(r1^2 - a^2)``, ``p = c1 + a u +- h u_perp``, valid
when ``|r1 - r2| < D < r1 + r2``); every pair's points are candidates, each scored by the
truncated sum of squared *range residuals* ``sum min((|p - c_k| - r_k)^2 / s_k, GATE)``
(``s_k = v_k + u_k^T C_k u_k``; gtsam's ``SmartRangeFactor`` sums squared distances to the
centres instead, which does not tell a good point from a bad one). The best is polished by
Gauss-Newton on its inliers, and accepted only when

* at least :data:`MIN_INLIERS` ranges agree with it;
* the lines of sight from it to the places differ by at least ``min_angle`` (their
  intersection is well conditioned: at 30 degrees the worst axis is 2.7 range sigmas);
* its mirror point across the line through the places is worse by :data:`MIRROR_MARGIN`
  (places along one straight line cannot tell the two apart: wait for a turn).

The covariance is ``(J^T W J)^-1`` over the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GATE = 9.0  # a range contributes at most a 3-sigma miss
MIN_INLIERS = 3
MIRROR_MARGIN = 9.0
MAX_CANDIDATE_PAIRS = 400


@dataclass(frozen=True, slots=True)
class Fix:
    point: np.ndarray  # (2,) m
    cov: np.ndarray  # (2,2) m^2
    inliers: int
    cost: float


def _cost(p: np.ndarray, c: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Truncated squared range residuals of points ``p (M,2)``: (M,)."""
    d = np.hypot(p[:, None, 0] - c[None, :, 0], p[:, None, 1] - c[None, :, 1])
    return np.minimum((d - r) ** 2 / s, GATE).sum(axis=1)


def _polish(p: np.ndarray, c: np.ndarray, r: np.ndarray, s: np.ndarray, steps: int = 6):
    """Gauss-Newton on the inliers from ``p`` (2,): (point, information (2,2), inlier mask)."""
    info = np.zeros((2, 2))
    inl = np.zeros(len(r), bool)
    for _ in range(steps):
        d = p - c
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-6)
        res = dist - r
        inl = res * res / s < GATE
        if inl.sum() < 2:
            break
        J = d[inl] / dist[inl, None]
        W = 1.0 / s[inl]
        info = (J * W[:, None]).T @ J
        g = (J * W[:, None]).T @ res[inl]
        try:
            p = p - np.linalg.solve(info + 1e-9 * np.eye(2), g)
        except np.linalg.LinAlgError:
            break
    return p, info, inl


def triangulate(
    c: np.ndarray, C: np.ndarray, r: np.ndarray, v: np.ndarray, min_angle: float
) -> Fix | None:
    """The point the ranges agree on, or None while they do not pin one down (see module)."""
    k = len(r)
    if k < MIN_INLIERS:
        return None
    i, j = np.triu_indices(k, 1)
    if len(i) > MAX_CANDIDATE_PAIRS:  # the newest places first
        keep = np.argsort(-(i + j))[:MAX_CANDIDATE_PAIRS]
        i, j = i[keep], j[keep]
    dv = c[j] - c[i]
    D = np.hypot(dv[:, 0], dv[:, 1])
    ok = (D > 1e-3) & (r[i] + r[j] > D) & (np.abs(r[i] - r[j]) < D)
    if not ok.any():
        return None
    i, j, dv, D = i[ok], j[ok], dv[ok], D[ok]
    a = (r[i] ** 2 - r[j] ** 2 + D * D) / (2.0 * D)
    h = np.sqrt(np.maximum(r[i] ** 2 - a * a, 0.0))
    u = dv / D[:, None]
    perp = np.column_stack([-u[:, 1], u[:, 0]])
    base = c[i] + a[:, None] * u
    cand = np.concatenate([base + h[:, None] * perp, base - h[:, None] * perp])
    d0 = np.hypot(*(cand[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    los = (cand[:, None, :] - c[None, :, :]) / np.maximum(d0, 1e-6)[..., None]
    s = v[None, :] + np.einsum("mka,kab,mkb->mk", los, C, los)
    s_mean = s.mean(axis=0)
    best = cand[int(np.argmin(_cost(cand, c, r, s_mean)))]
    p, info, inl = _polish(best, c, r, s_mean)
    if inl.sum() < MIN_INLIERS:
        return None
    bearings = np.arctan2(p[1] - c[inl, 1], p[0] - c[inl, 0])
    spread = np.abs(np.sin(bearings[:, None] - bearings[None, :])).max()
    if spread < np.sin(min_angle):
        return None
    # The mirror across the places' principal line.
    cm = c[inl].mean(axis=0)
    _, _, vt = np.linalg.svd(c[inl] - cm)
    axis = vt[0]
    q = p - cm
    mirror = cm + 2.0 * (q @ axis) * axis - q
    pm, _, _ = _polish(mirror, c, r, s_mean)
    cost = float(_cost(p[None], c, r, s_mean)[0])
    mirror_cost = float(_cost(pm[None], c, r, s_mean)[0])
    if np.hypot(*(pm - p)) > 1e-3 and mirror_cost - cost < MIRROR_MARGIN:
        return None
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    return Fix(p, 0.5 * (cov + cov.T), int(inl.sum()), cost)
