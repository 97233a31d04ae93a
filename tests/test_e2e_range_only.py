"""Range-only robots through the whole radio path: the fake coordinator sends ranges messages
(SPEC.md 3.6) in AF_INCOMING_MSG frames (ZNP) or ``+RX`` lines (AT) over a pty, into the real
daemon; poses are read back from its socket.

- MRCLAM7 with the bearings dropped, against the surveyed anchors, scored against Vicon and
  against ``zigloc eval mrclam --range-only`` on the same data: the pipeline loses nothing.
- The RSSI world over the AT dialect: every robot gets a fix from RSSI ranges alone.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from gateway.datasets import mrclam
from gateway.datasets.survey import format_survey
from gateway.tools.evaluate import SAMPLE_PERIOD_S
from tests.conftest import MRCLAM, ROOT, Rig, control, wait_for, watch_until_drained

DURATION_S = 120.0
SPEED = 4.0
# Deterministic, as in test_e2e_mrclam.py: a lost or mangled message shows in EKF-SLAM's
# output, while a particle filter's realisation moves with timing alone.
ESTIMATOR = "ekf-slam"


def watch_poses(rig: Rig, duration_s: float, speed: float) -> dict[int, list[tuple]]:
    """Every POSE with a fix (mode 3) until the daemon has worked through the world: robot ->
    rows of (robot time s, x m, y m)."""
    poses: dict[int, list[tuple[float, float, float]]] = {}

    def take(obj: dict) -> None:
        if obj.get("class") == "POSE" and obj.get("mode") == 3 and "robot_time" in obj:
            poses.setdefault(obj["robot"], []).append((obj["robot_time"], obj["x"], obj["y"]))

    watch_until_drained(rig, duration_s / speed + 60, take)
    return poses


def test_mrclam_range_only_through_the_radio_matches_offline_eval(rig: Rig) -> None:
    data = mrclam.load(MRCLAM, duration=DURATION_S)
    survey = rig.tmp / "anchors.csv"
    sig = {k: np.diag(np.maximum(data.landmark_sigma[k], 0.001) ** 2) for k in data.landmarks}
    survey.write_text(format_survey({k: (v, sig[k]) for k, v in data.landmarks.items()}))
    cfg = rig.tmp / "zigloc.toml"
    # Lost detection off in both: a robot declared lost is re-found by a search whose outcome
    # turns on the exact order of the robots' events (arrival order, through the radio), which
    # would blur what this test checks, that the pipeline hands the estimator the same data.
    cfg.write_text(
        '[estimator]\nprofile = "mrclam"\nreorder_window_s = 1.0\n'
        "[estimator.filter.tracking]\nlost_frames = 100000\n"
        f'[map]\nlandmarks = "{survey}"\n'
    )
    rig.start_fake(
        "--world", f"mrclam:{MRCLAM}", "--range-only",
        "--duration", str(DURATION_S), "--speed", str(SPEED),
    )  # fmt: skip
    rig.start_daemon("--clock-scale", str(SPEED), "--estimator", ESTIMATOR, config=cfg)
    poses = watch_poses(rig, DURATION_S, SPEED)
    fake = control(rig.ctl, "stats", timeout=30.0)
    # The last frames may still be on their way through the pty on a loaded machine.
    status = wait_for(
        lambda: (
            (s := rig.request("STATUS"))["counters"]["registry"]["messages"] >= fake["sent"] and s
        ),
        30,
        "every message received",
    )
    reg = status["counters"]["registry"]
    assert reg["messages"] == fake["sent"] and reg["lost"] == 0 and reg["invalid"] == 0
    assert reg["by_type"]["ranges"] > 500 and "observations" not in reg["by_type"]
    feed = status["counters"]["feed"]
    assert feed["dropped_observations"] == 0 and feed["rejected"] == 0
    assert status["counters"]["estimator"]["late"] == 0

    grid = np.arange(data.start_time, data.start_time + DURATION_S, SAMPLE_PERIOD_S)
    radio = {}
    for rid, rows in poses.items():
        a = np.array(sorted(rows))
        t = a[:, 0] + data.start_time  # robot clock zero = the world's epoch
        idx = np.searchsorted(t, grid, side="right") - 1  # eval's grid, the latest estimate
        idx = np.unique(idx[idx >= 0])
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, t[idx])
        err = np.hypot(a[idx, 1] - truth[:, 0], a[idx, 2] - truth[:, 1])
        radio[rid] = float(np.sqrt(np.mean(err**2)))
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "eval", "mrclam", str(MRCLAM), "--range-only",
         "--known-map", "--estimator", ESTIMATOR, "--duration", str(DURATION_S), "--json",
         "--config", str(cfg)],  # the daemon's estimator settings
        capture_output=True, text=True, cwd=ROOT, check=True, timeout=600,
    )  # fmt: skip
    offline = {int(k): v["rmse_position_m"] for k, v in json.loads(p.stdout)["robots"].items()}
    assert set(radio) == {1, 2, 3, 4, 5}
    for rid, rmse in radio.items():
        assert rmse < 1.0, (rid, rmse)
        assert abs(rmse - offline[rid]) <= 0.10 * offline[rid], (rid, rmse, offline[rid])


def test_rssi_world_over_the_at_dialect_gives_every_robot_a_fix(rig: Rig) -> None:
    """A site with nothing but ZigBee radios: robots range to anchor nodes and each other by
    RSSI (every item carries its RSSI), through an AT-mode coordinator."""
    duration, speed = 60.0, 4.0
    rig.start_fake(
        "--world", "rssi", "--protocol", "at", "--duration", str(duration), "--speed", str(speed)
    )
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text('[radio]\nprotocol = "at"\n[estimator]\nreorder_window_s = 1.0\n')
    rig.start_daemon("--clock-scale", str(speed), "--estimator", "pso-fastslam", config=cfg)
    poses = watch_poses(rig, duration, speed)
    reg = rig.request("STATUS")["counters"]["registry"]
    assert reg["by_type"]["ranges"] > 100 and reg["invalid"] == 0
    assert set(poses) == {1, 2, 3, 4, 5}
