"""Real robot data through the whole radio path: MRCLAM7 replayed by the fake coordinator as
firmware_spec messages in AF_INCOMING_MSG frames over a pty, into the daemon, poses read back
from its socket, scored against Vicon ground truth and against ``zigloc eval mrclam`` on the
same data: the pipeline must lose nothing on the way."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.datasets import mrclam
from gateway.tools.evaluate import SAMPLE_PERIOD_S, run_mrclam
from gateway.tools.tum import read_tum
from tests.conftest import MRCLAM, Rig, control, watch_until_drained

DURATION_S = 120.0
SPEED = 8.0
# The deterministic estimator makes this a sharp test of the pipeline: EKF-SLAM's output moves
# smoothly with its input, so a lost, duplicated, reordered or mangled message shows, while a
# particle filter's realisation changes with microsecond timing differences alone (run-to-run
# spread of PSO-FastSLAM per-robot RMSE over 120 s is 10-40 %; see bench/mrclam.py).
ESTIMATOR = "ekf-slam"


@pytest.mark.slow
def test_mrclam_through_the_radio_matches_offline_eval(rig: Rig) -> None:
    rig.start_fake(
        "--world", f"mrclam:{MRCLAM}", "--duration", str(DURATION_S), "--speed", str(SPEED)
    )
    cfg = rig.tmp / "zigloc.toml"  # the offline eval's estimator settings; a wider reorder
    cfg.write_text(
        '[estimator]\nprofile = "mrclam"\nreorder_window_s = 1.0\n'
    )  # hold absorbs scheduler jitter x8
    rig.start_daemon("--clock-scale", str(SPEED), "--estimator", ESTIMATOR, config=cfg)
    poses: dict[int, list[tuple[float, float, float]]] = {}

    def take(obj: dict) -> None:
        if obj.get("class") == "POSE" and "robot_time" in obj:
            poses.setdefault(obj["robot"], []).append((obj["robot_time"], obj["x"], obj["y"]))

    watch_until_drained(rig, DURATION_S / SPEED + 60, take)
    status = rig.request("STATUS")
    fake = control(rig.ctl, "stats")
    reg = status["counters"]["registry"]
    feed = status["counters"]["feed"]
    assert reg["messages"] == fake["sent"] and reg["lost"] == 0 and reg["duplicates"] == 0
    assert feed["dropped_observations"] == 0 and feed["dropped_odometry"] == 0
    assert status["counters"]["estimator"]["late"] == 0

    data = mrclam.load(MRCLAM, duration=DURATION_S)
    grid = np.arange(data.start_time, data.start_time + DURATION_S, SAMPLE_PERIOD_S)
    offline = run_mrclam(MRCLAM, ESTIMATOR, duration=DURATION_S, trajectory_dir=rig.tmp / "off")
    assert set(poses) == {1, 2, 3, 4, 5}
    for rid, rows in poses.items():
        a = np.array(sorted(rows))
        t = a[:, 0] + data.start_time  # robot clock zero = the world's epoch
        # Score like the offline eval: on its 0.5 s grid, the latest estimate at each point.
        idx = np.searchsorted(t, grid, side="right") - 1
        idx = np.unique(idx[idx >= 0])
        # The daemon publishes at most publish_hz (wall time) and once per batch it works
        # through, so on a busy machine its poses are sparser than the grid. Both sides are
        # scored at the same instants: each radio pose against the offline estimate sampled
        # nearest to it (within a quarter of the grid), each against the truth at its own time.
        off = read_tum(rig.tmp / "off" / f"robot{rid}.tum")
        j = np.clip(np.searchsorted(off[:, 0], t[idx]), 1, len(off) - 1)
        j = np.where(np.abs(off[j - 1, 0] - t[idx]) < np.abs(off[j, 0] - t[idx]), j - 1, j)
        near = np.abs(off[j, 0] - t[idx]) <= SAMPLE_PERIOD_S / 4
        idx, j = idx[near], j[near]
        assert len(idx) >= 0.25 * DURATION_S / SAMPLE_PERIOD_S, (rid, len(idx))
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, t[idx])
        radio = rms(np.hypot(a[idx, 1] - truth[:, 0], a[idx, 2] - truth[:, 1]))
        truth_off = mrclam.interp_pose(data.robots[rid].groundtruth, off[j, 0])
        ref = rms(np.hypot(off[j, 1] - truth_off[:, 0], off[j, 2] - truth_off[:, 1]))
        whole = offline["robots"][str(rid)]["rmse_position_m"]
        print(f"robot {rid}: radio {radio:.4f} m, offline at the same instants {ref:.4f} m "
              f"(whole run {whole:.4f} m), {len(idx)} instants")  # fmt: skip
        assert abs(radio - ref) <= 0.10 * ref, (rid, radio, ref, whole, len(idx))


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))
