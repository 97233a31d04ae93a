"""Estimator speed, measured side by side in one run:

1. one FastSLAM observation step (N particles, K landmark observations) vectorised vs a
   straightforward loop-per-particle reference written here (PythonRobotics style: a Python
   loop over particles and observations with 2x2 numpy matrices), equal N, same maths;
2. per-event latency p50/p99 of the streaming estimator at 5 robots x 100 particles x 50
   landmarks, odometry and observation events separately, PSO-FastSLAM and FastSLAM.

Run: ``.venv/bin/python bench/estimator.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, MotionNoise, SensorNoise
from gateway.estimator.events import Observations, Odometry
from gateway.estimator.fastslam import ParticleBackend
from gateway.estimator.models import wrap
from gateway.estimator.stream import StreamingEstimator


def reference_step(poses, lm_mu, lm_P, weights, obs, R, rng):
    """Loop-per-particle FastSLAM 1.0 observation update (the naive baseline)."""
    for i in range(poses.shape[0]):
        x = poses[i]
        for lid, r, b in obs:
            m = lm_mu[i][lid]
            P = lm_P[i][lid]
            dx, dy = m[0] - x[0], m[1] - x[1]
            q = dx * dx + dy * dy
            d = np.sqrt(q)
            zp = np.array([d, wrap(np.arctan2(dy, dx) - x[2])])
            H = np.array([[dx / d, dy / d], [-dy / q, dx / q]])
            S = H @ P @ H.T + R
            Sinv = np.linalg.inv(S)
            nu = np.array([r - zp[0], wrap(b - zp[1])])
            weights[i] *= np.exp(-0.5 * nu @ Sinv @ nu) / np.sqrt(np.linalg.det(2 * np.pi * S))
            K = P @ H.T @ Sinv
            lm_mu[i][lid] = m + K @ nu
            lm_P[i][lid] = (np.eye(2) - K @ H) @ P
    weights /= weights.sum()


def vectorised_vs_loop(n: int = 100, k: int = 8, reps: int = 20) -> None:
    rng = np.random.default_rng(0)
    cfg = FilterConfig(
        particles=n,
        sensor=SensorNoise(sigma_range_m=0.1, sigma_bearing_rad=0.02),
        motion=MotionNoise(),
    )
    cfg = cfg.model_copy(update={"pso": cfg.pso.model_copy(update={"enabled": False})})
    be = ParticleBackend(cfg)
    be.add_robot(1, 0.0, np.zeros(3), np.diag([0.01, 0.01, 0.001]))
    lms = rng.uniform(-5, 5, (k, 2))

    def obs_of(pose):
        out = []
        for j, m in enumerate(lms):
            d = m - pose[:2]
            out.append(
                Obs(
                    100 + j,
                    False,
                    float(np.hypot(*d) + rng.normal(0, 0.1)),
                    float(wrap(np.arctan2(d[1], d[0]) - pose[2] + rng.normal(0, 0.02))),
                )
            )
        return out

    be.update(1, 0.0, obs_of(np.zeros(3)))  # initialise the landmarks
    be.predict(1, 0.1, 0.1, 0.0)
    be.update(1, 0.05, obs_of(np.zeros(3)))  # warm: compiled kernels loaded before timing
    ps = be.team
    t0 = time.perf_counter()
    for _ in range(reps):
        be.predict(1, 0.1, 0.1, 0.0)
        be.update(1, 0.1, obs_of(np.zeros(3)))
    t_vec = (time.perf_counter() - t0) / reps
    poses = be.poses[1].xbar.copy()
    lm_mu = [{j: ps.lm_mu[i, ps.slots[100 + j]].copy() for j in range(k)} for i in range(n)]
    lm_P = [{j: ps.lm_P[i, ps.slots[100 + j]].copy() for j in range(k)} for i in range(n)]
    w = np.ones(n) / n
    R = np.diag([0.01, 0.0004])
    o = [(j, x.range, x.bearing) for j, x in enumerate(obs_of(np.zeros(3)))]
    t0 = time.perf_counter()
    reps_ref = max(2, reps // 5)
    for _ in range(reps_ref):
        reference_step(poses, lm_mu, lm_P, w, o, R, rng)
    t_ref = (time.perf_counter() - t0) / reps_ref
    print(
        f"FastSLAM observation step, N={n}, K={k}: zigloc {t_vec * 1e3:.2f} ms "
        f"(incl. sampling, resampling), loop-per-particle {t_ref * 1e3:.1f} ms "
        f"-> {t_ref / t_vec:.0f}x"
    )


def event_latency(
    estimator: str, robots: int = 5, n: int = 100, landmarks: int = 50, seconds: float = 60.0
) -> None:
    rng = np.random.default_rng(1)
    cfg = FilterConfig(
        particles=n, sensor=SensorNoise(sigma_range_m=0.1, sigma_bearing_rad=0.02, max_range_m=8.0)
    )
    est = StreamingEstimator(cfg, estimator)
    lms = rng.uniform(-10, 10, (landmarks, 2))
    poses = {
        r: np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), 0.0]) for r in range(1, robots + 1)
    }
    for r, p in poses.items():
        est.add_robot(r, 0.0, p)
    lat_odo, lat_obs = [], []
    t = 0.0
    # Warm-up: see every landmark once so the maps hold all 50.
    for r, p in poses.items():
        est.push(
            Observations(
                0.0,
                r,
                tuple(
                    [
                        Obs(
                            100 + j,
                            False,
                            float(np.hypot(*(m - p[:2]))),
                            float(wrap(np.arctan2(*(m - p[:2])[::-1]) - p[2])),
                        )
                        for j, m in enumerate(lms[:11])
                    ]
                ),
            )
        )
    while t < seconds:
        t += 0.015
        for r, p in poses.items():
            v, w = 0.1, 0.2 * np.sin(t + r)
            p[2] = wrap(p[2] + w * 0.015)
            p[:2] += 0.015 * v * np.array([np.cos(p[2]), np.sin(p[2])])
            t0 = time.perf_counter()
            est.push(Odometry(t, r, v, w))
            lat_odo.append(time.perf_counter() - t0)
            if int(t / 0.015) % 25 == r:  # ~2.7 Hz per robot, like MRCLAM
                d = lms - p[:2]
                rr = np.hypot(d[:, 0], d[:, 1])
                idx = np.argsort(rr)[:3]
                obs = [
                    Obs(
                        100 + int(j),
                        False,
                        float(abs(rr[j] + rng.normal(0, 0.1))),
                        float(wrap(np.arctan2(d[j, 1], d[j, 0]) - p[2] + rng.normal(0, 0.02))),
                    )
                    for j in idx
                ]
                t0 = time.perf_counter()
                est.push(Observations(t, r, tuple(obs)))
                lat_obs.append(time.perf_counter() - t0)
    lo, lb = np.array(lat_odo) * 1e3, np.array(lat_obs) * 1e3
    print(
        f"{estimator:>13}: {robots} robots x {n} particles x {landmarks} landmarks: odometry "
        f"p50 {np.percentile(lo, 50):.3f} ms p99 {np.percentile(lo, 99):.3f} ms; observation "
        f"p50 {np.percentile(lb, 50):.2f} ms p99 {np.percentile(lb, 99):.2f} ms"
    )


if __name__ == "__main__":
    vectorised_vs_loop()
    for name in ("pso-fastslam", "fastslam"):
        event_latency(name)
