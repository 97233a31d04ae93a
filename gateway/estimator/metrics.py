"""Accuracy and consistency metrics: unaligned ATE (RMSE), heading RMSE, NEES, landmark RMSE.

NEES: ``e^T P^-1 e`` with ``e = [dx, dy, wrap(dtheta)]`` (n = 3; mean 3 if consistent; a single
run's steps above chi2_3(0.95) = 7.81 are counted as a fraction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.estimator.models import wrap

CHI2_3_95 = 7.815


@dataclass
class Track:
    """Estimates of one robot: times (T,), means (T,3), covariances (T,3,3)."""

    t: list[float]
    mean: list[np.ndarray]
    cov: list[np.ndarray]

    @classmethod
    def empty(cls) -> Track:
        return cls([], [], [])

    def add(self, t: float, mean: np.ndarray, cov: np.ndarray) -> None:
        self.t.append(t)
        self.mean.append(mean)
        self.cov.append(cov)

    def after(self, t0: float) -> Track:
        """The samples at times > ``t0`` (s)."""
        keep = [i for i, t in enumerate(self.t) if t > t0]
        return Track([self.t[i] for i in keep], [self.mean[i] for i in keep],
                     [self.cov[i] for i in keep])  # fmt: skip


def rigid_fit(est_xy: np.ndarray, truth_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R`` (2,2) and translation ``t`` (2,) minimising
    ``sum |R est + t - truth|^2`` (no scale; Kabsch / Umeyama with the reflection excluded)."""
    me, mt = est_xy.mean(0), truth_xy.mean(0)
    H = (est_xy - me).T @ (truth_xy - mt)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    return R, mt - R @ me


def aligned(track: Track, R: np.ndarray, t: np.ndarray) -> Track:
    """``track`` moved by the rigid transform (``R``, ``t``): positions, headings, covariances."""
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    T = np.eye(3)
    T[:2, :2] = R
    out = Track.empty()
    for ti, m, c in zip(track.t, track.mean, track.cov, strict=True):
        mm = np.array([*(R @ m[:2] + t), float(wrap(m[2] + yaw))])
        out.add(ti, mm, T @ c @ T.T)
    return out


def track_metrics(track: Track, truth: np.ndarray) -> dict[str, float]:
    """``truth`` (T,3) ground truth at the track's times."""
    est = np.asarray(track.mean)
    cov = np.asarray(track.cov)
    e = est - truth
    e[:, 2] = wrap(e[:, 2])
    pos = np.hypot(e[:, 0], e[:, 1])
    cov = cov + np.eye(3) * 1e-12
    nees = np.einsum("ta,tab,tb->t", e, np.linalg.inv(cov), e)
    return {
        "rmse_position_m": float(np.sqrt(np.mean(pos**2))),
        "max_position_m": float(pos.max()),
        "final_position_m": float(pos[-1]),
        "rmse_heading_rad": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "nees_mean": float(np.mean(nees)),
        "nees_median": float(np.median(nees)),
        "nees_frac_above_95": float(np.mean(nees > CHI2_3_95)),
        "samples": len(track.t),
    }


def landmark_rmse(
    estimates: dict[int, tuple[np.ndarray, np.ndarray]], truth: dict[int, np.ndarray]
) -> tuple[float, int]:
    """RMSE (m) over landmarks both estimated and known, and how many were estimated."""
    common = [k for k in estimates if k in truth]
    if not common:
        return float("nan"), 0
    d = np.array([np.hypot(*(estimates[k][0] - truth[k])) for k in common])
    return float(np.sqrt(np.mean(d**2))), len(common)


def summarize(per_robot: dict[int, dict[str, float]]) -> dict[str, float]:
    """Overall figures: RMSE over all samples pooled, NEES mean of means."""
    keys = ("rmse_position_m", "rmse_heading_rad")
    out: dict[str, float] = {}
    scored = [m for m in per_robot.values() if m["samples"]]
    if not scored:
        return {k: float("nan") for k in (*keys, "nees_mean", "max_robot_rmse_position_m")}
    n = np.array([m["samples"] for m in scored], float)
    for k in keys:
        v = np.array([m[k] for m in scored])
        out[k] = float(np.sqrt(np.sum(n * v**2) / n.sum()))
    out["nees_mean"] = float(np.mean([m["nees_mean"] for m in scored]))
    out["max_robot_rmse_position_m"] = float(max(m["rmse_position_m"] for m in scored))
    return out
