"""The map consider term (``gateway.estimator.map_consider``): the world-frame error a
landmark inherits from its observers' poses, heading included, against the truth."""

from __future__ import annotations

import random

import numpy as np
import pytest

from gateway.estimator.base import Obs
from gateway.estimator.map_consider import MapConsider, observer_cov, placement_var
from gateway.estimator.stream import StreamingEstimator
from gateway.worlds.arena import simulate_arena
from gateway.worlds.silence import FleetOutages
from gateway.worlds.sim import scenario_config


def test_a_placement_inherits_the_observers_heading_error_times_the_range() -> None:
    """An observer known to the millimetre but 0.02 rad unsure of its heading places a
    landmark 3 m ahead with 6 cm of error across the line of sight (per axis: half its
    square), and one 3 m to its left with the same error along x."""
    P = np.diag([1e-6, 1e-6, 0.02**2])
    ahead, left = placement_var(P, 0.0, np.array([3.0, 3.0]), np.array([0.0, np.pi / 2]))
    assert ahead == pytest.approx(0.5 * (2e-6 + (3.0 * 0.02) ** 2))
    assert left == pytest.approx(ahead)
    mc = MapConsider()
    r, r11, r22 = np.array([3.0]), np.array([0.01]), np.array([1e-4])
    for _ in range(50):  # the same observer every time: its heading error does not average
        mc.sighted(1, placement_var(P, 0.0, r, np.zeros(1)), [10], r, r11, r22)
    meas = 0.5 * (0.01 + 9.0 * 1e-4) / 50
    assert mc.landmark_var(10) == pytest.approx(float(ahead) + meas)


def test_the_observers_persistent_error_is_its_position_before_and_heading_after() -> None:
    prior_xy = np.array([[4e-4, 1e-5], [1e-5, 5e-4]])
    P = observer_cov(prior_xy, 0.015**2)
    np.testing.assert_array_equal(P[:2, :2], prior_xy)
    assert P[2, 2] == 0.015**2
    assert not P[:2, 2].any() and not P[2, :2].any()


def test_sightings_weigh_in_by_their_measurement_information() -> None:
    """A landmark seen once from 1 m by a sure observer and once from 4 m by an unsure one: the
    near sighting has the larger share in the EKF's mean, and in the inherited sigma."""
    mc = MapConsider()
    r11, r22 = np.array([0.01]), np.array([1e-4])
    mc.sighted(1, 0.01**2, [10], np.array([1.0]), r11, r22)
    mc.sighted(2, 0.10**2, [10], np.array([4.0]), r11, r22)
    w_near, w_far = 2.0 / (0.01 + 1e-4), 2.0 / (0.01 + 16e-4)
    sd = (w_near * 0.01 + w_far * 0.10) / (w_near + w_far)
    assert mc.landmark_var(10) == pytest.approx(sd**2 + 1.0 / (w_near + w_far))
    assert sd < 0.5 * (0.01 + 0.10)


def arena_landmark_nees(seed: int) -> float:
    """Five robots mapping the arena for 70 s: the mean over its landmarks of the NEES of
    x-y (served covariance, the consider term in it) against the true positions."""
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    evs, _, initial, landmarks = simulate_arena(5, seed, 70.0)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    for e in evs:
        est.push(e)
    est.flush()
    nees = []
    for lid, (m, P) in est.landmarks().items():
        e = m - np.asarray(landmarks[lid], float)
        nees.append(float(e @ np.linalg.solve(P, e)))
    return float(np.mean(nees))


def test_the_arena_map_is_not_over_confident_in_world_coordinates() -> None:
    """Seeds 0 and 1, whose maps the term without the heading made over-confident (mean NEES2
    3.0 and 15.5; a consistent map: 2). With the heading: 1.2 and 5.2 (seeds 0-5 1.2-5.2, mean
    2.3). The landmarks' errors share the map's offset, so one map's mean is far from a
    chi-square over 30 independent terms: the bound is a loose one."""
    per_seed = [arena_landmark_nees(seed) for seed in (0, 1)]
    assert np.mean(per_seed) < 4.5, per_seed


def test_merged_terms_keep_every_landmark_and_robot_the_first_term_winning_a_shared_one() -> None:
    a, b = MapConsider(), MapConsider()
    r, r11, r22 = np.array([2.0]), np.array([0.01]), np.array([1e-4])
    a.sighted(1, 0.02**2, [10], r, r11, r22)
    b.sighted(2, 0.05**2, [10], r, r11, r22)
    b.sighted(2, 0.05**2, [11], r, r11, r22)
    m = a.merged(b)
    assert m.landmark_var(10) == a.landmark_var(10)
    assert m.landmark_var(11) == b.landmark_var(11)
    assert m.robot_var == {1: a.robot_var[1], 2: b.robot_var[2]}


def test_a_landmark_seen_for_the_first_time_does_not_widen_the_robot() -> None:
    """A robot that has mapped one landmark sees a second one for the first time: the new
    landmark is only as good as this one sighting, and the robot's pose does not rest on it
    (it is not in the particles' map yet), so the robot's served sigma stays. (With the mean
    over every landmark of the frame, the new one's variance in it, it grew 2.5x.)"""
    cfg = scenario_config("mrclam-arena", particles=50, seed=0)
    est = StreamingEstimator(cfg, "pso-fastslam")
    est.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    t = 0.0
    for _ in range(40):
        t += 0.38
        est.odometry(1, t - 0.01, 0.0, 0.0)
        est.observe(1, t, [Obs(101, False, 2.0, 0.0)])
    est.flush()
    before = np.trace(est.estimate()[1].cov[:2, :2])
    est.observe(1, t + 0.38, [Obs(101, False, 2.0, 0.0), Obs(102, False, 3.0, 0.4)])
    est.flush()
    after = np.trace(est.estimate()[1].cov[:2, :2])
    assert 102 in est.landmarks()
    assert after < 1.1 * before, (after, before)


def test_a_frame_of_new_landmarks_only_leaves_the_robots_term() -> None:
    mc = MapConsider()
    r, r11, r22 = np.array([2.0]), np.array([0.01]), np.array([1e-4])
    mc.sighted(1, 0.02**2, [10], r, r11, r22)
    mc.sighted(1, 0.02**2, [11], r, r11, r22, placed_by=np.array([False]))
    assert mc.robot_var[1] == mc.landmark_var(10)
    mc.sighted(1, 0.02**2, [10, 12], np.full(2, 2.0), np.full(2, 0.01), np.full(2, 1e-4),
               placed_by=np.array([True, False]))  # fmt: skip
    assert mc.robot_var[1] == mc.landmark_var(10)


def test_a_re_found_robots_sightings_average_out_and_a_new_landmark_keeps_them() -> None:
    """A sighting by a robot being re-found after a gap (``independent``): the part of its
    observer's variance beyond the landmark's persistent sigma goes with the measurement's (it
    averages out over the gaps), the part up to it is persistent; a landmark nothing else has
    placed takes all of it as persistent."""
    mc = MapConsider()
    r, r11, r22 = np.array([2.0]), np.array([0.01]), np.array([1e-4])
    for _ in range(20):
        mc.sighted(1, 0.02**2, [10], r, r11, r22)
    kept = mc.landmark_var(10)
    for _ in range(20):  # 20 re-finds at 0.3 m: each one's error is its own
        mc.sighted(1, 0.3**2, [10], r, r11, r22, independent=True)
    info = 2.0 / (0.01 + 4.0 * 1e-4)
    excess = 0.3**2 - 0.02**2
    assert mc.landmark_var(10) == pytest.approx(
        0.02**2 + 1.0 / (20 * info + 20 / (1 / info + excess))
    )
    assert mc.landmark_var(10) < kept
    mc.sighted(1, 0.3**2, [11], r, r11, r22, independent=True)
    assert mc.landmark_var(11) == pytest.approx(0.09 + 1.0 / info)


def landmark_sigma_after_outages(outages: int, seed: int = 0) -> float:
    """Five robots mapping the arena, silent 5.5 s at once ``outages`` times from 40 s on,
    1.5-9 s apart (as ``bench/faults.py``'s unplugs on the robots' clock), then 30 s more: the
    landmarks' consider sigma (m, RMS per axis) at the end (the same span without outages for
    0)."""
    rng = random.Random(seed)
    t, quiet = 40.0, []
    for _ in range(max(outages, 10)):
        t += rng.uniform(1.5, 9.0)
        quiet.append((t, t + 5.5))
        t += 5.5
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    evs, _, initial, _ = simulate_arena(5, seed, t + 30.0)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    radio = FleetOutages(quiet[:outages])
    for e in evs:
        if (seen := radio.passes(e)) is not None:
            est.push(seen)
    est.flush()
    mc = est.backend.consider
    return float(np.sqrt(np.mean([mc.landmark_var(lid) for lid in mc.index])))


def test_outages_do_not_widen_the_map_for_good() -> None:
    """Ten outages leave the map no further off than without them (offline arena, seeds
    0-11), so its consider sigma stays (seed 0: 0.047 m without, 0.052 m after): counted as
    persistent, the re-found robots' sightings (half the map's sighting information over the
    outages) widened it to 0.075 m, and every robot's served sigma with it long after the
    outages."""
    without, after = landmark_sigma_after_outages(0), landmark_sigma_after_outages(10)
    assert after < 1.15 * without, (after, without)
