"""Accuracy and consistency metrics: unaligned ATE (RMSE), heading RMSE, NEES, landmark RMSE.

NEES: ``e^T P^-1 e`` with ``e = [dx, dy, wrap(dtheta)]`` (n = 3; mean 3 if consistent; a single
run's steps above chi2_3(0.95) = 7.81 are counted as a fraction).
"""

from __future__ import annotations

import math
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


def chi2_quantile(p: float, dof: float) -> float:
    """The ``p`` quantile of chi-square with ``dof`` (> 0, not necessarily whole) degrees of
    freedom: the root of the regularized lower incomplete gamma ``P(dof/2, x/2) = p`` by
    bisection (to 1e-10 relative), started from Wilson–Hilferty."""
    a = 0.5 * dof
    z = float(_normal_quantile(p))
    h = 2.0 / (9.0 * dof)
    guess = dof * max(1.0 - h + z * np.sqrt(h), 0.05) ** 3
    lo, hi = 0.0, max(2.0 * guess, 1.0)
    while _gamma_p(a, 0.5 * hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gamma_p(a, 0.5 * mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-10 * hi:
            break
    return float(0.5 * (lo + hi))


def _gamma_p(a: float, x: float) -> float:
    """The regularized lower incomplete gamma function P(a, x) (series below a + 1, Lentz's
    continued fraction for the upper part above; Numerical Recipes 6.2)."""
    if x <= 0.0:
        return 0.0
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(1000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return total * math.exp(log_front)
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    f = d
    for i in range(1, 1000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        f *= step
        if abs(step - 1.0) < 1e-15:
            break
    return 1.0 - math.exp(log_front) * f


def _normal_quantile(p: float) -> float:
    """The standard normal's ``p`` quantile (Acklam's rational approximation, |error| < 1e-8)."""
    a = (-39.69683028665376, 220.9460984245205, -275.9285104469687, 138.3577518672690,
         -30.66479806614716, 2.506628274631000)  # fmt: skip
    b = (-54.47609879822406, 161.5858368580409, -155.6989798598866, 66.80131188771972,
         -13.28068155288572)  # fmt: skip
    c = (-7.784894002430293e-03, -0.3223964580411365, -2.400758277161838, -2.549732539343734,
         4.374664141464968, 2.938163982698783)  # fmt: skip
    d = (7.784695709041462e-03, 0.3224671290700398, 2.445134137142996, 3.754408661907416)
    if p < 0.02425 or p > 1 - 0.02425:
        q = np.sqrt(-2 * np.log(min(p, 1 - p)))
        x = (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / (
            (((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1
        )
        return float(x if p < 0.5 else -x)
    q = p - 0.5
    r = q * q
    num = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q
    return float(num / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1))


def nees_effective_samples(z: np.ndarray) -> float:
    """How many independent NEES samples the whitened errors ``z`` (n, d) — each error
    ``L^-1 e`` for the served covariance ``L L^T`` — are worth, for the mean NEES ``|z|^2``.

    Under the hypothesis the band tests (a consistent estimate) each ``z_t`` has mean 0, so its
    lag-k moments ``C_k = sum_t z_t z_{t+k}^T / n`` need no estimated mean (a window's own mean
    biases every lag low by about ``tau / n``, and the band comes out too narrow: a 95 % band
    then holds a consistent estimate's mean NEES only 80-90 % of the time at the correlations
    of a robot sampled at 2 Hz). For Gaussian errors the NEES's autocorrelation is
    ``sum_ij C_k,ij^2 / sum_ij C_0,ij^2`` (Isserlis), summed over the lags where the errors'
    own autocorrelation ``tr C_k / tr C_0`` is still positive in pairs (Geyer's initial
    positive sequence). Returns ``n / (1 + 2 sum rho_k)``, at most ``n``.

    A persistent offset in one window (a map error common to the window, say) looks like a
    slow consistent error and widens the band: one window cannot tell them apart."""
    z = np.asarray(z, float)
    if z.ndim == 1:
        z = z[:, None]
    n = len(z)
    if n < 3:
        return float(n)
    c0 = z.T @ z / n
    if not np.trace(c0) > 0:
        return float(n)
    rho_nees, last = 0.0, 0
    for m in range(n // 2):
        lags = [2 * m, 2 * m + 1]
        cs = [z[: n - k].T @ z[k:] / n for k in lags]
        if float(np.trace(cs[0]) + np.trace(cs[1])) <= 0:
            break
        last = lags[1]
    for k in range(1, last + 1):
        ck = z[: n - k].T @ z[k:] / n
        rho_nees += float((ck * ck).sum() / (c0 * c0).sum())
    return float(min(n, n / (1.0 + 2.0 * rho_nees)))


def family_level(level: float, tests: int) -> float:
    """The level each of ``tests`` tests needs so that all of them pass together with
    probability ``level`` when every hypothesis holds (Sidak: ``level ** (1 / tests)``; exact
    for independent tests, conservative for positively dependent ones, e.g. one robot's NEES2
    and NEES3). Five robots' two NEES at 95 % each pass together only ``0.95 ** 10`` = 60 % of
    the time; at ``family_level(0.95, 10)`` = 99.49 % each, 95 %."""
    if tests < 1:
        raise ValueError(f"tests must be >= 1, not {tests}")
    return float(level ** (1.0 / tests))


def nees_band(samples: float, dof: int, level: float = 0.95) -> tuple[float, float]:
    """The two-sided ``level`` band of the mean of ``samples`` independent NEES values of a
    consistent ``dof``-dimensional estimate: chi2(samples * dof) quantiles / samples."""
    k = samples * dof
    lo, hi = (1 - level) / 2, 1 - (1 - level) / 2
    return chi2_quantile(lo, k) / samples, chi2_quantile(hi, k) / samples
