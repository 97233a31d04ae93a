"""Without motion capture: known vs unknown start poses, with and without the surveyed map,
and a robot re-found after 60 s of silence (a reboot, a kidnapping), on MRCLAM dataset 7.

Every estimator uses the same joining step (``gateway.estimator.joining``: held events, the
ring-topology swarm search, replay). Figures are per-robot position RMSE (m) after the first
60 s of data (from the start with known starts): with unknown starts and no surveyed map after
one rigid 2-D alignment of all robots together (rotation + translation, least squares over the
samples after 60 s); with the surveyed map plain. Particle filters: the median over seeds of
each figure; "worst" is the worst robot of that run, "join" the slowest robot's time from its
first observation to its join (s of data). Silence rows: robot 3 sends nothing for 60 s from
t = 300 s while driving on, then reboots without a start pose or just resumes; "refound" is
how many seconds of data after the silence it was re-found, "jump" the largest error in the
60 s after that, "map" the landmark RMSE against the run without the silence.

Run: ``.venv/bin/python bench/unknown_start.py [--seeds N] [--particles N] [--jobs N]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()
ESTIMATORS = ("pso-fastslam", "fastslam", "ekf-slam")
CASES = {
    "known starts": {},
    "known starts, surveyed map": {"known_map": True},
    "unknown starts": {"unknown_start": True},
    "unknown starts, surveyed map": {"unknown_start": True, "known_map": True},
    "silence 60 s + reboot": {"silence": True, "reboot": True},
    "silence 60 s (kidnap)": {"silence": True},
}
SILENT_ROBOT, SILENT_FROM_S, SILENT_S = 3, 300.0, 60.0


def one(args: tuple[str, str, int, int]) -> tuple[str, str, dict]:
    case, est, seed, particles = args
    from gateway.datasets import mrclam
    from gateway.estimator.config import mrclam_config
    from gateway.tools.evaluate import run_mrclam
    from gateway.worlds.silence import Silence

    kw = dict(CASES[case])
    cfg = mrclam_config(seed=seed, particles=particles)
    silences = []
    if kw.pop("silence", False):
        silences = [Silence(SILENT_ROBOT, SILENT_FROM_S, SILENT_S, kw.pop("reboot", False))]
    res = run_mrclam(MRCLAM, est, cfg, silences=silences, **kw)
    per = [m["rmse_position_m"] for m in res["robots"].values()]
    first = [j[0] for j in res["joins"].values() if j[0]["how"] == "joined"]
    out = {
        "rmse": float(np.sqrt(np.mean(np.square(per)))),
        "worst": max(per),
        "landmarks": res["rmse_landmark_m"],
        "join": max((j["time_to_join_s"] for j in first), default=0.0),
        "never": len(res["never_joined"]),
    }
    if silences:
        back = SILENT_FROM_S + SILENT_S
        refound = [j for j in res["joins"].get(str(SILENT_ROBOT), []) if j["joined_s"] >= back]
        if refound:
            out["refound"] = refound[0]["joined_s"] - back
            out["how"] = refound[0]["how"]
            tr = res["_tracks"][SILENT_ROBOT]
            t = np.asarray(tr.t)
            data = mrclam.load(MRCLAM, [SILENT_ROBOT])
            t_join = data.start_time + refound[0]["joined_s"]
            sel = (t > t_join) & (t < t_join + 60.0)
            truth = mrclam.interp_pose(data.robots[SILENT_ROBOT].groundtruth, t[sel])
            out["jump"] = float(np.hypot(*(np.asarray(tr.mean)[sel, :2] - truth[:, :2]).T).max())
        else:
            out["refound"] = float("nan")
    return case, est, out


def search_cost(repeats: int = 10) -> float:
    """Milliseconds per join search with the default budget on a synthetic problem (15
    landmarks, 100 observations of them along a held path)."""
    import time

    from gateway.estimator.config import JoinConfig, MotionNoise
    from gateway.estimator.joining import Anchor, HeldPath, SeesLandmark, search

    rng = np.random.default_rng(0)
    lms = {i: (rng.uniform(-5, 5, 2), np.eye(2) * 1e-4) for i in range(15)}
    cfg = JoinConfig()
    anchors: list[Anchor] = [
        SeesLandmark(k * 0.3, int(rng.integers(0, 15)),
                     (float(rng.uniform(1, 4)), float(rng.uniform(-0.5, 0.5))), 0.01, 0.001)
        for k in range(cfg.max_anchors)
    ]  # fmt: skip
    path = HeldPath(0.0, 0.1, 0.05).at(np.array([a.t for a in anchors]), MotionNoise())
    search(anchors, lms, path, cfg, rng)
    t0 = time.perf_counter()
    for _ in range(repeats):
        search(anchors, lms, path, cfg, rng)
    return (time.perf_counter() - t0) / repeats * 1000.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    jobs = [
        (case, est, seed, a.particles)
        for case in CASES
        for est in ESTIMATORS
        for seed in range(1 if est == "ekf-slam" else a.seeds)
    ]
    runs: dict[tuple[str, str], list[dict]] = {}
    with ProcessPoolExecutor(a.jobs) as pool:
        for case, est, out in pool.map(one, jobs):
            runs.setdefault((case, est), []).append(out)
    print(f"join search: {search_cost():.0f} ms per search (default budget, one process)")
    print(f"MRCLAM7, 900 s, {a.particles} particles, median of {a.seeds} seeds (EKF: one run)")
    print(f"{'case':<30} {'estimator':<13} {'RMSE m':>7} {'worst m':>8} {'map m':>7} "
          f"{'join s':>7} {'refound s':>10} {'jump m':>7}")  # fmt: skip
    baseline = {est: runs[("known starts", est)] for est in ESTIMATORS}
    for (case, est), rs in runs.items():

        def med(k: str, rs: list[dict] = rs) -> float:
            vals = [r[k] for r in rs if k in r]
            return statistics.median(vals) if vals else float("nan")

        extra = ""
        if "refound" in rs[0]:
            base = statistics.median(r["landmarks"] for r in baseline[est])
            ratio = med("landmarks") / base
            hows = ", ".join(r.get("how", "-") for r in rs)
            extra = f" {med('refound'):>10.1f} {med('jump'):>7.2f}  map {ratio:.2f}x ({hows})"
        print(f"{case:<30} {est:<13} {med('rmse'):>7.3f} {med('worst'):>8.3f} "
              f"{med('landmarks'):>7.3f} {med('join'):>7.1f}{extra}")  # fmt: skip
        if any(r["never"] for r in rs):
            print(f"{'':<30} {'':<13} robots never joined: {[r['never'] for r in rs]}")


if __name__ == "__main__":
    main()
