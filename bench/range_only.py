"""Range-only estimation: PSO-FastSLAM, FastSLAM and EKF-SLAM on real and RSSI data.

Cases (each estimator; the particle filters over seeds, median reported, with every robot's
median RMSE):

* ``mrclam surveyed``: MRCLAM7 with the bearings dropped, the surveyed landmarks, known starts;
* ``mrclam slam``: the same, mapping the landmarks (known starts);
* ``mrclam slam, unknown starts``: no start poses, aligned (one rigid 2-D transform) after 60 s;
* ``mrclam surveyed, unknown starts``: no start poses, the surveyed map frames them;
* ``labyrinth surveyed`` / ``labyrinth slam``: the libRSF Labyrinth UWB set (one robot, four
  anchors; CC BY-SA 4.0, Tim Pfeifer, TU Chemnitz);
* ``rssi world``: MRCLAM7's real trajectories with every range replaced by an RSSI reading
  drawn from the log-distance path-loss model at the true distance (P0 -45 dBm, n 2.5,
  sigma 4 dB: ranges off by a factor of 1.44 at 1 sigma), surveyed map, known starts.

The cost per event is the wall time per released event (odometry and readings) and the
real-time factor, measured in the same run (two worker processes on a two-core machine; a
Raspberry-Pi-class board is about 4x slower).

Run: ``.venv/bin/python bench/range_only.py [--duration S] [--seeds N] [--particles N]
[--cases a,b]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()
LAB = (ROOT / ".." / "shared" / "datasets" / "labyrinth-uwb").resolve()
ESTIMATORS = ("pso-fastslam", "fastslam", "ekf-slam")
JOIN_CHECK_S = 10.0  # s of a joined robot's track checked against Vicon (a wrong join: metres)
CASES = {
    "mrclam surveyed": {"known_map": True},
    "mrclam slam": {},
    "mrclam slam, unknown starts": {"unknown_start": True},
    "mrclam surveyed, unknown starts": {"known_map": True, "unknown_start": True},
    "labyrinth surveyed": {"librsf": True, "known_map": True},
    "labyrinth slam": {"librsf": True},
    "rssi world": {"rssi": True, "known_map": True},
}


def rssi_run(est: str, cfg: Any, duration: float | None) -> dict[str, Any]:
    """MRCLAM7's trajectories, every range an RSSI reading at the true distance."""
    import numpy as np

    from gateway.datasets import mrclam
    from gateway.estimator.events import RangeReading, Ranges
    from gateway.estimator.ranging import PathLoss
    from gateway.tools.evaluate import KNOWN_MAP_SIGMA_FLOOR_M, run_events

    pl = PathLoss(p0_dbm=-45.0, exponent=2.5, sigma_db=4.0)
    rs = cfg.range_sensor.model_copy(update={"rssi": pl})
    cfg = cfg.model_copy(update={"range_sensor": rs, "robot_range_sensor": rs})
    data = mrclam.load(MRCLAM, None, duration)
    rng = np.random.default_rng(cfg.seed + 1000)
    evs = []
    for e in mrclam.events(data, range_only=True):
        if not isinstance(e, Ranges):
            evs.append(e)
            continue
        me = mrclam.interp_pose(data.robots[e.robot].groundtruth, np.array([e.t]))[0, :2]
        out = []
        for o in e.items:
            s = o.subject
            if s in data.robots:
                other = mrclam.interp_pose(data.robots[s].groundtruth, np.array([e.t]))[0, :2]
            elif s in data.landmarks:
                other = data.landmarks[s]
            else:
                continue
            rssi = float(pl.sample_rssi(np.hypot(*(other - me)), rng))
            out.append(RangeReading(s, o.is_robot, float(pl.range_from_rssi(rssi)), None, rssi))
        evs.append(Ranges(e.t, e.robot, tuple(out)))
    surveyed = {
        lid: (xy, np.diag(np.maximum(data.landmark_sigma[lid], KNOWN_MAP_SIGMA_FLOOR_M) ** 2))
        for lid, xy in data.landmarks.items()
    }
    return run_events(
        evs, {rid: data.initial_pose(rid) for rid in data.robots},
        lambda rid, t: mrclam.interp_pose(data.robots[rid].groundtruth, t), data.landmarks,
        est, cfg, min(data.landmarks), known_map=surveyed,
    )  # fmt: skip


def one(args: tuple[str, str, int, float | None, int]) -> tuple[str, str, dict]:
    case, est, seed, duration, particles = args
    from gateway.estimator.config import FilterConfig, mrclam_config
    from gateway.tools.evaluate import public, run_librsf, run_mrclam

    opts = CASES[case]
    if opts.get("librsf"):
        cfg = FilterConfig(seed=seed, particles=particles)
        res = run_librsf(LAB / "Indoor_UWB_Input.txt", LAB / "Indoor_UWB_GT.txt", est, cfg,
                         known_map=bool(opts.get("known_map")))  # fmt: skip
    elif opts.get("rssi"):
        res = rssi_run(est, mrclam_config(seed=seed, particles=particles), duration)
    elif opts.get("unknown_start"):
        with tempfile.TemporaryDirectory() as tmp:
            res = run_mrclam(
                MRCLAM, est, mrclam_config(seed=seed, particles=particles), duration=duration,
                known_map=bool(opts.get("known_map")), unknown_start=True, range_only=True,
                trajectory_dir=tmp,
            )  # fmt: skip
            if opts.get("known_map"):
                res["join_error_m"] = join_errors(Path(tmp), res, duration)
    else:
        res = run_mrclam(
            MRCLAM, est, mrclam_config(seed=seed, particles=particles), duration=duration,
            known_map=bool(opts.get("known_map")), range_only=True,
        )  # fmt: skip
    out = public(res)
    if "join_error_m" in res:
        out["join_error_m"] = res["join_error_m"]
    return case, est, out


def join_errors(tmp: Path, res: dict, duration: float | None) -> dict[str, float]:
    """Each joined robot's largest position error (m, against Vicon) over the first
    :data:`JOIN_CHECK_S` of its scored track after it joined (scoring starts 60 s into the
    data): a wrong join (a mirror pose, a wrong ring mode) shows as metres, a sound one as the
    filter's own error."""
    import numpy as np

    from gateway.datasets import mrclam
    from gateway.tools.tum import read_tum

    data = mrclam.load(MRCLAM, None, duration)
    t_start = data.start_time
    out = {}
    for r, js in res["joins"].items():
        first = next((j for j in js if j["how"] == "joined"), None)
        f = tmp / f"robot{r}.tum"
        if first is None or not f.exists():
            continue
        tr = read_tum(f)
        t_join = t_start + first["joined_s"]
        after = tr[tr[:, 0] >= t_join]
        sel = after[after[:, 0] <= after[0, 0] + JOIN_CHECK_S] if len(after) else after
        if len(sel):
            truth = mrclam.interp_pose(data.robots[int(r)].groundtruth, sel[:, 0])
            out[r] = round(float(np.hypot(*(sel[:, 1:3] - truth[:, :2]).T).max()), 3)
    return out


def summary(rs: list[dict]) -> dict:
    robots = sorted(rs[0]["robots"])
    per_robot = {}
    for r in robots:
        vals = [x["robots"][r]["rmse_position_m"] for x in rs if x["robots"][r]["samples"]]
        per_robot[r] = round(statistics.median(vals), 3) if vals else None
    joins = []
    join_s: dict[str, list[float]] = {}  # robot -> each run's time to join (s)
    for x in rs:
        for r, js in x.get("joins", {}).items():
            first = next((j for j in js if j["how"] == "joined"), None)
            if first:
                joins.append(first["time_to_join_s"])
                join_s.setdefault(str(r), []).append(round(first["time_to_join_s"], 1))
    steps = statistics.median(x["steps"] for x in rs)
    # A held (lost, being re-found) robot has no estimate: its samples are missing, not scored.
    tracked = min(
        min(v["samples"] for v in x["robots"].values())
        / max(max(v["samples"] for v in x["robots"].values()), 1)
        for x in rs
    )
    wall = statistics.median(x["wall_s"] for x in rs)
    return {
        "rmse_position_m": statistics.median(x["rmse_position_m"] for x in rs),
        "per_robot_m": per_robot,
        "worst_robot_m": statistics.median(x["max_robot_rmse_position_m"] for x in rs),
        "nees_mean": statistics.median(x["nees_mean"] for x in rs),
        "rmse_landmark_m": statistics.median(x["rmse_landmark_m"] for x in rs),
        "never_joined": statistics.median(len(x["never_joined"]) for x in rs),
        "max_time_to_join_s": max(joins) if joins else None,
        "join_s_per_robot": dict(sorted(join_s.items())),
        "worst_join_error_m": max(
            (e for x in rs for e in x.get("join_error_m", {}).values()), default=None
        ),
        "us_per_event": 1e6 * wall / max(steps, 1),
        "realtime_factor": statistics.median(x["realtime_factor"] for x in rs),
        "runs": len(rs),
        "min_tracked_fraction": round(tracked, 3),
        "per_run_rmse_position_m": [round(x["rmse_position_m"], 3) for x in rs],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=None, help="seconds of data (all: 900)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--cases", help="comma-separated case names (default: all)")
    ap.add_argument("--case", action="append", help="one case name (repeatable; for names "
                    "with a comma, e.g. 'mrclam surveyed, unknown starts')")  # fmt: skip
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cases = a.case or (a.cases.split(",") if a.cases else list(CASES))
    jobs = [
        (case, est, seed, a.duration, a.particles)
        for case in cases for est in ESTIMATORS
        for seed in range(1 if est == "ekf-slam" else a.seeds)
    ]  # fmt: skip
    results: dict[tuple[str, str], list[dict]] = {}
    with ProcessPoolExecutor(2) as pool:
        futures = [pool.submit(one, j) for j in jobs]
        for fut in as_completed(futures):
            case, est, res = fut.result()
            results.setdefault((case, est), []).append(res)
            if not a.json:  # each run as it ends: a long bench leaves its partial results
                per = {k: round(v["rmse_position_m"], 3) for k, v in res["robots"].items()}
                n = {k: v["samples"] for k, v in res["robots"].items()}
                joined = {k: round(js[0]["time_to_join_s"], 1) for k, js in res["joins"].items()
                          if js and js[0]["how"] == "joined"}  # fmt: skip
                print(f"# {case} | {est}: {res['rmse_position_m']:.3f} m {per} samples {n} "
                      f"lost {res['counters'].get('lost', 0)} wall {res['wall_s']:.0f} s"
                      + (f" joined after (s) {dict(sorted(joined.items()))}" if joined else "")
                      + (f" error after join (m) {res['join_error_m']}" if "join_error_m" in res
                         else ""),
                      flush=True)  # fmt: skip
    rows = {f"{c} | {e}": summary(rs) for (c, e), rs in results.items()}
    if a.json:
        print(json.dumps(rows))
        return
    print(f"range-only, {a.duration or 'all'} s, {a.particles} particles, median of seeds")
    print(f"{'case | estimator':<48} {'pos m':>6} {'worst':>6} {'NEES':>6} {'map m':>6} "
          f"{'us/ev':>6} {'x RT':>5}  per robot")  # fmt: skip
    for label, m in rows.items():
        join = "" if m["never_joined"] == 0 else f"  never joined {m['never_joined']:g}"
        if m["max_time_to_join_s"] is not None:
            join += f"  join <= {m['max_time_to_join_s']:.0f} s (per robot {m['join_s_per_robot']})"
        if m["worst_join_error_m"] is not None:
            join += f"  error in {JOIN_CHECK_S:.0f} s after a join <= {m['worst_join_error_m']} m"
        print(
            f"{label:<48} {m['rmse_position_m']:>6.3f} {m['worst_robot_m']:>6.3f} "
            f"{m['nees_mean']:>6.1f} {m['rmse_landmark_m']:>6.3f} {m['us_per_event']:>6.0f} "
            f"{m['realtime_factor']:>5.0f}  {m['per_robot_m']}{join}"
            f"  tracked >= {m['min_tracked_fraction']:.0%} runs {m['per_run_rmse_position_m']}"
        )


if __name__ == "__main__":
    main()
