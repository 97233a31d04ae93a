"""Estimators on MRCLAM dataset 7 (map unknown, all five robots, cooperative), over seeds.

Prints per estimator the median over seeds of: team position RMSE, worst robot's RMSE, heading
RMSE, mean NEES, landmark RMSE and the real-time factor, all measured in this one run (two
worker processes), then the particle filters' real-time factor with one process alone.
Includes the ablation of PSO-FastSLAM's two ingredients: ``move`` (PSO moves particles, weights
by likelihood only: the paper's scheme) and ``laplace-only`` (the weight-corrected proposal
without the swarm), and a diagnosis of the gap to EKF-SLAM: the same estimators localizing
against the surveyed map, with and without robot-robot fusion.

Run: ``.venv/bin/python bench/mrclam.py [--duration S] [--seeds N] [--particles N]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()

VARIANTS: dict[str, tuple[str, dict]] = {
    "pso-fastslam": ("pso-fastslam", {}),
    "fastslam": ("fastslam", {}),
    "ekf-slam": ("ekf-slam", {}),
    "dead-reckoning": ("dead-reckoning", {}),
    "ablation: PSO move only (paper)": ("pso-fastslam", {"mode": "move"}),
    "ablation: weight correction only": ("pso-fastslam", {"mode": "laplace-only"}),
    "ablation: no robot-robot fusion": ("pso-fastslam", {"cooperative": False}),
    "reporting: no map consider term": ("pso-fastslam", {"map_consider": False}),
    # Where the gap to EKF-SLAM comes from: localization against the surveyed map, with and
    # without robot-robot fusion (without it the five robots are independent problems).
    "known map: EKF-SLAM": ("ekf-slam", {"known_map": True}),
    "known map: PSO-FastSLAM": ("pso-fastslam", {"known_map": True}),
    "known map, no fusion: EKF-SLAM": ("ekf-slam", {"known_map": True, "cooperative": False}),
    "known map, no fusion: PSO-FastSLAM": (
        "pso-fastslam",
        {"known_map": True, "cooperative": False},
    ),
}
DETERMINISTIC = {"ekf-slam", "dead-reckoning"}


def one(args: tuple[str, str, dict, int, float | None, int]) -> tuple[str, dict]:
    label, est, change, seed, duration, particles = args
    from gateway.estimator.config import mrclam_config
    from gateway.tools.evaluate import public, run_mrclam

    cfg = mrclam_config(seed=seed, particles=particles)
    if "mode" in change:
        cfg = cfg.model_copy(update={"pso": cfg.pso.model_copy(update={"mode": change["mode"]})})
    for key in ("cooperative", "map_consider"):
        if key in change:
            cfg = cfg.model_copy(update={key: change[key]})
    known = bool(change.get("known_map", False))
    return label, public(run_mrclam(MRCLAM, est, cfg, duration=duration, known_map=known))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds of data (all: 900)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    jobs = []
    for label, (est, change) in VARIANTS.items():
        for seed in range(1 if est in DETERMINISTIC else a.seeds):
            jobs.append((label, est, change, seed, a.duration, a.particles))
    results: dict[str, list[dict]] = {}
    with ProcessPoolExecutor(2) as pool:
        for label, res in pool.map(one, jobs):
            results.setdefault(label, []).append(res)
    rows = {}
    for label, rs in results.items():
        med = {
            k: statistics.median(r[k] for r in rs)
            for k in (
                "rmse_position_m",
                "max_robot_rmse_position_m",
                "rmse_heading_rad",
                "nees_mean",
                "rmse_landmark_m",
                "realtime_factor",
            )
        }
        med["runs"] = len(rs)
        med["per_run_rmse_position_m"] = [round(r["rmse_position_m"], 3) for r in rs]
        rows[label] = med
    # Real-time factor without a second worker competing for the machine: one run alone.
    for est in ("pso-fastslam", "fastslam"):
        _, alone = one((est, est, {}, 0, a.duration, a.particles))
        rows[est]["realtime_factor_alone"] = alone["realtime_factor"]
    if a.json:
        print(json.dumps(rows))
        return
    print(f"MRCLAM7, {a.duration or 900:.0f} s, {a.particles} particles, median over seeds")
    print(
        f"{'estimator':<34} {'pos m':>6} {'worst':>6} {'head deg':>8} {'NEES':>6} "
        f"{'map m':>6} {'x RT':>6}  runs"
    )
    for label, m in rows.items():
        print(
            f"{label:<34} {m['rmse_position_m']:>6.3f} {m['max_robot_rmse_position_m']:>6.3f} "
            f"{m['rmse_heading_rad'] * 57.2958:>8.2f} {m['nees_mean']:>6.1f} "
            f"{m['rmse_landmark_m']:>6.3f} {m['realtime_factor']:>6.1f}  "
            f"{m['per_run_rmse_position_m']}"
        )
    for est in ("pso-fastslam", "fastslam"):
        print(f"{est}: {rows[est]['realtime_factor_alone']:.0f}x real time running alone")


if __name__ == "__main__":
    main()
