"""The map consider term against the truth, offline: five robots mapping the arena.

Per seed: the mean NEES of x-y (dof 2, a consistent estimate: 2) of the landmarks after 70 s
(their served covariance, the consider term in it), of the robots over those 70 s (one sample
per robot every 1.5 s from 5 s on), and of the robots between ten 5.5 s outages of every robot
at once (``tests/test_gap_consistency.py``'s ``mean_nees_during_outages``); the landmarks' RMS
error. Then the served covariance's parts 10-90 s after the last outage (and over the same
span without outages): RMS error per axis against the particle, consider and served sigma.

Run: ``.venv/bin/python bench/map_consider.py [--seeds 0,1,2,3,4,5] [--parts-seed 0]``.
"""

from __future__ import annotations

import argparse
import random
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gateway.estimator.fastslam import position_mixture_cov  # noqa: E402
from gateway.estimator.stream import StreamingEstimator  # noqa: E402
from gateway.worlds.arena import simulate_arena  # noqa: E402
from gateway.worlds.silence import FleetOutages  # noqa: E402
from gateway.worlds.sim import scenario_config  # noqa: E402
from tests.test_gap_consistency import mean_nees_during_outages  # noqa: E402


def xy_error(r, tr: np.ndarray) -> np.ndarray:
    return np.array([r.mean[0] - np.interp(r.t, tr[:, 0], tr[:, 1]),
                     r.mean[1] - np.interp(r.t, tr[:, 0], tr[:, 2])])  # fmt: skip


def mapping(seed: int, seconds: float = 70.0) -> dict[str, float]:
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    evs, truth, initial, landmarks = simulate_arena(5, seed, seconds)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    robot, next_sample = [], 5.0
    for e in evs:
        if e.t >= next_sample:
            next_sample += 1.5
            for rid, r in est.estimate().items():
                err = xy_error(r, truth[rid])
                robot.append(float(err @ np.linalg.solve(r.cov[:2, :2], err)))
        est.push(e)
    est.flush()
    lm, lm_err = [], []
    for lid, (m, P) in est.landmarks().items():
        e = m - np.asarray(landmarks[lid], float)
        lm.append(float(e @ np.linalg.solve(P, e)))
        lm_err.append(float(e @ e))
    return {"landmark_nees2": float(np.mean(lm)), "landmark_rms_m": float(np.sqrt(np.mean(lm_err))),
            "robot_nees2": float(np.mean(robot))}  # fmt: skip


def parts_after_outages(seed: int, outages: int) -> tuple[float, float, float, float]:
    """RMS per-axis error, and the particle, consider and served sigma (m), 10-90 s after the
    last of ``outages`` outages (or the same span without)."""
    rng = random.Random(seed)
    t, quiet = 40.0, []
    for _ in range(outages):
        t += rng.uniform(1.5, 9.0)
        quiet.append((t, t + 5.5))
        t += 5.5
    t_last = t if outages else 100.0
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    evs, truth, initial, _ = simulate_arena(5, seed, t_last + 90.0)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    radio = FleetOutages(quiet)
    rows, next_sample = [], t_last + 10.0
    for e in evs:
        if e.t >= next_sample:
            next_sample += 1.5
            be = est.backend
            w = be.team.weights()
            for rid, r in est.estimate().items():
                err = xy_error(r, truth[rid])
                particle = np.trace(position_mixture_cov(be.poses[rid], w)) / 2
                consider = be.consider.robot_var.get(rid, 0.0)
                rows.append((err @ err / 2, particle, consider, np.trace(r.cov[:2, :2]) / 2))
        if (seen := radio.passes(e)) is not None:
            est.push(seen)
    return tuple(float(x) for x in np.sqrt(np.mean(rows, axis=0)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2,3,4,5")
    ap.add_argument("--parts-seed", type=int, default=0)
    a = ap.parse_args()
    print("seed  landmark NEES2  landmark RMS m  robot NEES2  robot NEES2 between outages")
    rows = []
    for seed in (int(s) for s in a.seeds.split(",")):
        m = mapping(seed)
        between = float(np.mean(list(mean_nees_during_outages(seed).values())))
        rows.append((m["landmark_nees2"], m["landmark_rms_m"], m["robot_nees2"], between))
        print(f"{seed:>4}  {rows[-1][0]:>14.2f}  {rows[-1][1]:>14.3f}  {rows[-1][2]:>11.2f}  "
              f"{between:>27.2f}", flush=True)  # fmt: skip
    mean = np.mean(rows, axis=0)
    print(f"mean  {mean[0]:>14.2f}  {mean[1]:>14.3f}  {mean[2]:>11.2f}  {mean[3]:>27.2f}")
    for outages in (0, 10):
        err, particle, consider, served = parts_after_outages(a.parts_seed, outages)
        print(
            f"seed {a.parts_seed}, {outages} outages, 10-90 s after: error {err:.3f} m per "
            f"axis; sigma particles {particle:.3f}, consider {consider:.3f}, served {served:.3f} m"
        )


if __name__ == "__main__":
    main()
