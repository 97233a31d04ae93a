"""The paper's simulations over seeds, and Table 1 timing against the paper's, in one run.

For ``paper-small-noise``, ``paper-medium-noise`` and ``paper-large-noise`` (one loop of the 17
waypoints; noise in ``gateway/worlds/sim.py``), prints the
median and IQR over seeds of position RMSE and mean NEES for PSO-FastSLAM, FastSLAM and EKF-SLAM
at equal particle count; then the Table 1 grid with our accuracy and per-run time as a fraction
of the paper's MATLAB time.

Run: ``.venv/bin/python bench/paper.py [--seeds 30] [--particles 100]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ESTIMATORS = ("pso-fastslam", "fastslam", "ekf-slam")


def one(job: tuple[str, str, int, int]) -> tuple[str, str, dict]:
    scenario, est, seed, particles = job
    from gateway.tools.evaluate import public, run_sim

    return scenario, est, public(run_sim(scenario, est, seed=seed, particles=particles))


def q(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    k = (len(xs) - 1) * p
    lo = int(k)
    return xs[lo] + (xs[min(lo + 1, len(xs) - 1)] - xs[lo]) * (k - lo)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--particles", type=int, default=100)
    a = ap.parse_args()
    jobs = [
        (sc, e, s, a.particles)
        for sc in ("paper-small-noise", "paper-medium-noise", "paper-large-noise")
        for e in ESTIMATORS
        for s in range(a.seeds)
    ]
    res: dict[tuple[str, str], list[dict]] = {}
    with ProcessPoolExecutor(2) as pool:
        for sc, e, r in pool.map(one, jobs):
            res.setdefault((sc, e), []).append(r)
    print(
        f"paper scenarios, {a.seeds} seeds, {a.particles} particles: "
        "position RMSE m median [IQR], NEES median, wall s median"
    )
    for (sc, e), rs in res.items():
        rm = [r["rmse_position_m"] for r in rs]
        ne = [r["nees_mean"] for r in rs]
        wall = statistics.median(r["wall_s"] for r in rs)
        print(
            f"  {sc:<18} {e:<13} {statistics.median(rm):7.3f} [{q(rm, 0.25):.3f}, "
            f"{q(rm, 0.75):.3f}]  NEES {statistics.median(ne):7.1f}  wall {wall:5.2f}"
        )
    from gateway.tools.table1 import print_table, run_table1

    t1 = run_table1()
    print_table(t1)
    worst = max(c["time_ratio_vs_paper"] for c in t1["cells"])
    better = all(c["accuracy_m"] <= c["paper_accuracy_m"] for c in t1["cells"])
    print(
        f"Table 1: every cell at least as accurate as the paper's: {better}; slowest cell "
        f"takes 1/{1 / worst:.0f} of the paper's time"
    )


if __name__ == "__main__":
    main()
