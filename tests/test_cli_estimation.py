"""``zigloc eval``, ``zigloc sim`` and ``zigloc table1`` as processes: JSON keys, TUM files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from gateway.datasets import mrclam
from gateway.tools.tum import read_tum
from tests.conftest import MRCLAM, ROOT

KEYS = {"rmse_position_m", "rmse_heading_rad", "rmse_landmark_m", "nees_mean", "steps", "wall_s"}


def zigloc(*args: str) -> dict:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        check=True,
    )
    return json.loads(p.stdout)


def test_eval_mrclam_json_and_tum_trajectories(tmp_path: Path) -> None:
    out = zigloc(
        "eval",
        "mrclam",
        str(MRCLAM),
        "--estimator",
        "ekf-slam",
        "--duration",
        "30",
        "--json",
        "--trajectory-dir",
        str(tmp_path),
    )
    assert KEYS | {"realtime_factor", "robots"} <= set(out)
    assert set(out["robots"]) == {"1", "2", "3", "4", "5"}
    data = mrclam.load(MRCLAM, duration=30)
    for rid in range(1, 6):
        rows = (tmp_path / f"robot{rid}.tum").read_text().splitlines()
        assert all(len(r.split()) == 8 for r in rows)
        tr = read_tum(tmp_path / f"robot{rid}.tum")
        assert tr[0, 0] >= data.start_time - 1 and np.all(np.diff(tr[:, 0]) > 0)  # data set clock
        assert np.all(np.abs(tr[:, 3]) <= np.pi + 1e-9)
        gt = mrclam.interp_pose(data.robots[rid].groundtruth, tr[:, 0])
        assert np.sqrt(np.mean(np.hypot(*(tr[:, 1:3] - gt[:, :2]).T) ** 2)) < 0.5


def test_eval_mrclam_known_map_localizes_against_the_survey() -> None:
    args = ["eval", "mrclam", str(MRCLAM), "--duration", "60", "--json", "--particles", "30"]
    slam = zigloc(*args)
    known = zigloc(*args, "--known-map")
    alone = zigloc(*args, "--known-map", "--no-fusion", "--estimator", "ekf-slam")
    assert known["landmarks_estimated"] == 15 and known["rmse_landmark_m"] < 0.01
    assert slam["rmse_landmark_m"] > 5 * known["rmse_landmark_m"]
    assert known["rmse_position_m"] < 0.3 and alone["rmse_position_m"] < 0.3


def test_sim_and_table1_json() -> None:
    out = zigloc(
        "sim",
        "--scenario",
        "paper-small-noise",
        "--estimator",
        "fastslam",
        "--duration",
        "20",
        "--particles",
        "30",
        "--json",
    )
    assert set(out) >= KEYS and out["steps"] > 800
    t1 = zigloc("table1", "--trials", "2", "--json")
    assert len(t1["cells"]) == 16
    assert {c["particles"] for c in t1["cells"]} == {20, 30, 40, 50}
