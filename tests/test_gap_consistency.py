"""Served sigma after radio outages: every robot of the demo world loses the radio for 7 s at
once (the fake coordinator unplugged), three times; after each outage the estimate must not
be over-confident: each robot's mean NEES of x-y (2x2 covariance, dof 2) over the samples after
the outages at most the 95 % chi-square bound of a consistent estimate's mean over as many
independent samples as the series is worth (``bench/faults.py`` measures the same through
the daemon, 20 unplugs)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gateway.estimator.base import Obs
from gateway.estimator.metrics import effective_samples, nees_band
from gateway.estimator.stream import StreamingEstimator
from gateway.worlds.arena import simulate_arena
from gateway.worlds.sim import scenario_config

OUTAGES = (15.0, 27.0, 39.0)  # s after the start, all robots at once
OUTAGE_S = 7.0
WORLD_S = 50.0
ROBOTS = 3


def mean_nees_after_outages(estimator: str, seed: int = 0) -> dict[int, tuple[float, float]]:
    """Per robot: (mean NEES of x-y after the first outage, the band's upper bound)."""
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    evs, truth, initial, landmarks = simulate_arena(ROBOTS, seed, WORLD_S)
    est = StreamingEstimator(cfg, estimator)
    est.set_surveyed_map(
        {k: (np.asarray(m, float), np.eye(2) * 1e-4) for k, m in landmarks.items()}
    )
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    t_start = min(t for t, _ in initial.values())
    quiet = [(t_start + a, t_start + a + OUTAGE_S) for a in OUTAGES]
    silenced: set[int] = set()
    nees: dict[int, list[float]] = {rid: [] for rid in initial}
    next_sample = t_start
    for e in evs:
        if e.t >= next_sample:
            next_sample += 0.5
            for rid, r in est.estimate().items():
                if r.t < quiet[0][1] or any(a <= r.t < b for a, b in quiet):
                    continue  # before the first outage ended, or a pose held over an outage
                tr = truth[rid]
                err = np.array([r.mean[0] - np.interp(r.t, tr[:, 0], tr[:, 1]),
                                r.mean[1] - np.interp(r.t, tr[:, 0], tr[:, 2])])  # fmt: skip
                nees[rid].append(float(err @ np.linalg.solve(r.cov[:2, :2], err)))
        if any(a <= e.t < b for a, b in quiet):
            silenced.add(e.robot)  # the radio drops it
            continue
        if e.robot in silenced:  # the first message after the loss, command or frame
            silenced.discard(e.robot)
            e = replace(e, after_loss=True)
        est.push(e)
    out = {}
    for rid, v in nees.items():
        x = np.array(v)
        out[rid] = (float(x.mean()), nees_band(effective_samples(x), 2)[1])
    return out


def test_ekf_slam_sigma_covers_the_error_after_radio_outages() -> None:
    per_robot = mean_nees_after_outages("ekf-slam")
    assert all(m <= hi for m, hi in per_robot.values()), per_robot


def test_pso_fastslam_sigma_covers_the_error_after_radio_outages() -> None:
    per_robot = mean_nees_after_outages("pso-fastslam")
    assert all(m <= hi for m, hi in per_robot.values()), per_robot


@pytest.mark.parametrize("estimator", ["pso-fastslam", "ekf-slam"])
def test_a_frame_first_after_an_outage_sees_the_gap_spread(estimator: str) -> None:
    """After an outage the first message can be an observation frame: it is applied with the
    gap's spread already on the pose (not the held command's motion noise alone), and the
    command that follows does not spread the pose a second time."""
    cfg = scenario_config("mrclam-arena", particles=40, seed=0)
    est = StreamingEstimator(cfg, estimator)
    est.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    est.odometry(1, 0.0, 0.0, 0.0)
    est.odometry(1, 1.0, 0.0, 0.0)
    # 6 s of silence, then a frame of a landmark never seen (it cannot narrow the pose).
    est.observe(1, 7.0, [Obs(50, False, 1.0, 0.0)], after_loss=True)
    est.flush()
    spread = cfg.motion.max_speed_m_s * 6.0 / 2  # the gap's position sigma, m
    sd = np.sqrt(np.diag(est.estimate()[1].cov)[:2])
    assert est.counters.gaps == 1
    assert (sd > 0.9 * spread).all(), (sd, spread)
    est.odometry(1, 7.1, 0.0, 0.0, after_loss=True)
    est.flush()
    assert est.counters.gaps == 1
    sd_after = np.sqrt(np.diag(est.estimate()[1].cov)[:2])
    assert (sd_after < 1.1 * sd).all(), (sd_after, sd)
