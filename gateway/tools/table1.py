"""``zigloc table1``: the paper's Table 1 experiment, with the set-up the paper leaves out stated.

The paper: "when the robot position is fixed, the experiment is carried out with different
particle numbers and iteration times", over particles 20/30/40/50 x iterations 50/60/70/80,
reporting accuracy (m) and running time (s, MATLAB) per cell; its Fig. 10 spreads the swarm over
the square (-2, -2)...(2, 2) around the optimum.

Our set-up: the paper's map (35 landmarks); the robot stands still at one of the 17 waypoints
(trial k uses waypoint k mod 17), heading known to +-0.1 rad; it observes every landmark within
30 m once, with the simulator's own sensor noise (``paper-small-noise``: sigma_r 0.1 m,
sigma_b 1 deg, from the map's SOURCE.md); the landmark map is known. The PSO particle filter
starts its particles uniformly over a 4 m x 4 m square around the true position (heading
uniform in +-0.1 rad), moves them with PSO (eq. 4-5, fitness eq. 9 = the observation
likelihood) for the given number of iterations with no early stop, weights them by the
likelihood (eq. 11, 14) and takes the weighted mean (eq. 18). The errors sit at the
maximum-likelihood limit of this geometry (a Gauss-Newton polish of the result does not change
them). Accuracy = mean position error over the trials (m); time = wall time of one
localization run (the cell's total over its trials), the paper's "algorithm running time".
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from gateway.estimator.config import PSOConfig
from gateway.estimator.likelihood import Targets, loglik
from gateway.estimator.models import wrap
from gateway.estimator.pso import run_swarm
from gateway.worlds.sim import MAX_RANGE, SCENARIOS, load_webmap

PARTICLES = (20, 30, 40, 50)
ITERATIONS = (50, 60, 70, 80)
# The paper's Table 1: accuracy (m) and time (s) per (particles, iterations) cell.
PAPER = {
    20: ((0.380, 9.55), (0.355, 10.45), (0.349, 11.34), (0.328, 12.38)),
    30: ((0.364, 10.23), (0.282, 12.65), (0.266, 13.49), (0.256, 14.55)),
    40: ((0.327, 12.50), (0.243, 14.20), (0.220, 15.16), (0.210, 17.48)),
    50: ((0.337, 14.58), (0.255, 16.15), (0.246, 17.35), (0.235, 19.21)),
}
HALF_SQUARE_M = 2.0
HEADING_SPREAD_RAD = 0.1


def localize_once(
    landmarks: np.ndarray,
    truth: np.ndarray,
    n: int,
    iters: int,
    sr: float,
    sb: float,
    rng: np.random.Generator,
) -> float:
    d = landmarks - truth[:2]
    r = np.hypot(d[:, 0], d[:, 1])
    seen = r <= MAX_RANGE
    d, r = d[seen], r[seen]
    b = wrap(np.arctan2(d[:, 1], d[:, 0]) - truth[2])
    z = np.column_stack([r + rng.normal(0, sr, r.size), wrap(b + rng.normal(0, sb, r.size))])
    k = z.shape[0]
    mu = np.broadcast_to(landmarks[seen], (n, k, 2))
    zero = np.zeros((n, k))
    tg = Targets(mu, zero, zero, zero, z, np.full(k, sr * sr), np.full(k, sb * sb), 1e9)
    x0 = np.empty((n, 3))
    x0[:, :2] = truth[:2] + rng.uniform(-HALF_SQUARE_M, HALF_SQUARE_M, (n, 2))
    x0[:, 2] = truth[2] + rng.uniform(-HEADING_SPREAD_RAD, HEADING_SPREAD_RAD, n)
    cfg = PSOConfig(iterations=iters, early_stop_tol=0.0, c1=2.0, c2=2.0)
    vmax = np.array([0.5, 0.5, 0.05])
    res = run_swarm(x0, lambda x: loglik(x, tg), vmax, cfg, rng, iterations=iters)
    lw = res.pbest_fit - res.pbest_fit.max()
    w = np.exp(lw)
    w /= w.sum()
    est = w @ res.pbest  # eq. 18 over the swarm's best positions (heading spread is tiny)
    return float(np.hypot(*(est[:2] - truth[:2])))


def run_table1(trials: int = 20, seed: int = 0) -> dict[str, Any]:
    lms, wps = load_webmap()
    sc = SCENARIOS["paper-small-noise"]
    sr, sb = float(sc["sigma_r"]), float(sc["sigma_b"])
    cells = []
    for n in PARTICLES:
        for j, iters in enumerate(ITERATIONS):
            rng = np.random.default_rng(seed * 1000 + n * 10 + j)
            t0 = time.perf_counter()
            errs = []
            for k in range(trials):
                wp = wps[k % len(wps)]
                nxt = wps[(k + 1) % len(wps)]
                truth = np.array([wp[0], wp[1], np.arctan2(nxt[1] - wp[1], nxt[0] - wp[0])])
                errs.append(localize_once(lms, truth, n, iters, sr, sb, rng))
            wall = time.perf_counter() - t0
            pa, pt = PAPER[n][j]
            per_run = wall / trials
            cells.append(
                {
                    "particles": n,
                    "iterations": iters,
                    "accuracy_m": float(np.mean(errs)),
                    "median_m": float(np.median(errs)),
                    "time_s": per_run,
                    "cell_total_s": wall,
                    "trials": trials,
                    "paper_accuracy_m": pa,
                    "paper_time_s": pt,
                    "time_ratio_vs_paper": per_run / pt,
                }
            )
    return {"cells": cells, "noise": {"sigma_r_m": sr, "sigma_b_rad": sb}, "trials": trials}


def print_table(res: dict[str, Any]) -> None:
    print(
        f"Table 1, ours | paper: mean position error m (time s per run; {res['trials']} "
        "trials per cell)"
    )
    print(f"{'particles':>9} " + " ".join(f"{'iter ' + str(i):>26}" for i in ITERATIONS))
    for n in PARTICLES:
        row = [c for c in res["cells"] if c["particles"] == n]
        print(
            f"{n:>9} "
            + " ".join(
                f"{c['accuracy_m']:.3f} ({c['time_s']:.4f}s)|{c['paper_accuracy_m']:.3f}"
                f" ({c['paper_time_s']:.1f}s)".rjust(26)
                for c in row
            )
        )
