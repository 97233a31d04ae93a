"""Joining from ranges, one robot at a time: how often the search joins, how fast, and whether
it ever joins at a wrong pose.

Each MRCLAM7 robot alone (no other robot, so no robot-robot ranges), its bearings dropped, the
surveyed landmarks, EKF-SLAM as the back end, held without a start pose from many start times
(every ``--step`` s) and fed up to ``--window`` s of its own data. For every join: the time from
its first reading, the search's pose at its newest anchor against Vicon there ("search"), and
the back end's estimate after the held events were replayed ("after replay"). A join more than
0.5 m or 0.35 rad off is counted as wrong. This is harder than the fleet case
(``bench/range_only.py``): there a robot also ranges the robots that have joined.

Run: ``.venv/bin/python bench/range_join.py [--step 120] [--window 120] [--field-of-view 0.6]
[--no-confirm]``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()
WRONG_M, WRONG_RAD = 0.5, 0.35  # a join this far off is wrong


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--step", type=float, default=120.0, help="s between start times")
    ap.add_argument("--window", type=float, default=120.0, help="s of data after each start")
    ap.add_argument(
        "--no-confirm",
        action="store_true",
        help="join.confirm_ranges off: join on the first search that finds a pose",
    )
    a = ap.parse_args()

    from gateway.datasets import mrclam
    from gateway.estimator import finding, joining
    from gateway.estimator.config import mrclam_config
    from gateway.estimator.events import Odometry, Ranges
    from gateway.estimator.stream import StreamingEstimator
    from gateway.tools.evaluate import KNOWN_MAP_SIGMA_FLOOR_M

    data = mrclam.load(MRCLAM, None, None)
    events = mrclam.events(data, range_only=True)
    floor = KNOWN_MAP_SIGMA_FLOOR_M
    surveyed = {
        lid: (xy, np.diag(np.maximum(data.landmark_sigma[lid], floor) ** 2))
        for lid, xy in data.landmarks.items()
    }
    t_start = data.start_time
    cfg = mrclam_config()
    if a.field_of_view is not None:
        fov = {"field_of_view_rad": a.field_of_view}
        cfg = cfg.model_copy(update={"range_sensor": cfg.range_sensor.model_copy(update=fov)})
    if a.no_confirm:
        cfg = cfg.model_copy(update={"join": cfg.join.model_copy(update={"confirm_ranges": False})})
    found: dict[int, tuple[float, float, float, float]] = {}
    release = finding.Finder._release

    def watched(self, robot, h, f) -> None:  # the finder's release, its join checked first
        if not isinstance(f, joining.Found) or robot in found or f.pose_ref is None:
            release(self, robot, h, f)
            return
        g = mrclam.interp_pose(data.robots[robot].groundtruth, np.array([f.t_ref]))[0]
        d = float(np.hypot(*(f.pose_ref[:2] - g[:2])))
        dth = float(joining.wrap(f.pose_ref[2] - g[2]))
        release(self, robot, h, f)
        t = self.tracks[robot].t
        e = self.backend.robot_estimate(robot, t)
        gt = mrclam.interp_pose(data.robots[robot].groundtruth, np.array([t]))[0]
        after = float(np.hypot(*(e.mean[:2] - gt[:2])))
        found[robot] = (h.t - (h.first_observation or h.t0), d, dth, after)

    finding.Finder._release = watched
    rows = []
    for rid in sorted(data.robots):
        mine = [e for e in events if e.robot == rid]
        for t0 in np.arange(t_start + 10.0, t_start + 900.0 - a.window, a.step):
            found.clear()
            est = StreamingEstimator(cfg, "ekf-slam")
            est.set_surveyed_map(surveyed)
            first = next(e for e in mine if e.t >= t0 and isinstance(e, Odometry))
            est.add_robot(rid, first.t, None)
            for e in mine:
                if e.t < first.t or e.t > t0 + a.window:
                    continue
                if isinstance(e, Ranges):
                    items = tuple(o for o in e.items if not o.is_robot and o.subject in surveyed)
                    if not items:
                        continue
                    e = replace(e, items=items)
                est.push(e)
                if rid in found:
                    break
            j = found.get(rid)
            rows.append(j)
            what = "never" if j is None else (
                f"after {j[0]:.1f} s, search {j[1]:.2f} m {j[2]:+.2f} rad, "
                f"after replay {j[3]:.2f} m"
            )  # fmt: skip
            print(f"robot {rid} from {t0 - t_start:.0f} s: {what}", flush=True)
    js = [j for j in rows if j is not None]
    wrong = [j for j in js if j[1] > WRONG_M or abs(j[2]) > WRONG_RAD]
    print(f"starts {len(rows)}, joined {len(js)}, within 60 s {sum(j[0] <= 60 for j in js)}")
    if js:
        print(f"median time to join {np.median([j[0] for j in js]):.1f} s; worst search error "
              f"{max(j[1] for j in js):.2f} m, {max(abs(j[2]) for j in js):.2f} rad; worst "
              f"after replay {max(j[3] for j in js):.2f} m; wrong joins {len(wrong)}")  # fmt: skip


if __name__ == "__main__":
    main()
