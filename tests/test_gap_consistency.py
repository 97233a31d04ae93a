"""Served sigma after radio outages: every robot of the demo world loses the radio for 7 s at
once (the fake coordinator unplugged), three times; after each outage the estimate must not
be over-confident: each robot's mean NEES of x-y (2x2 covariance, dof 2) over the samples after
the outages at most the 95 % chi-square bound of a consistent estimate's mean over as many
independent samples as the series is worth (``nees_effective_samples`` of the whitened
errors; ``bench/faults.py`` measures the same through the daemon, 20 unplugs)."""

from __future__ import annotations

import random
from dataclasses import replace

import numpy as np
import pytest

from gateway.estimator.base import Obs
from gateway.estimator.gap_floor import GapPosterior
from gateway.estimator.metrics import nees_band, nees_effective_samples
from gateway.estimator.stream import StreamingEstimator
from gateway.worlds.arena import simulate_arena
from gateway.worlds.silence import FleetOutages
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
    radio = FleetOutages(quiet)
    whitened: dict[int, list[np.ndarray]] = {rid: [] for rid in initial}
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
                whitened[rid].append(np.linalg.solve(np.linalg.cholesky(r.cov[:2, :2]), err))
        if (seen := radio.passes(e)) is not None:
            est.push(seen)
    out = {}
    for rid, v in whitened.items():
        z = np.array(v)
        out[rid] = (float((z * z).sum(1).mean()), nees_band(nees_effective_samples(z), 2)[1])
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


def mean_nees_during_outages(seed: int, window_s: float | None = None) -> dict[int, float]:
    """Five robots mapping the arena (no surveyed map), all silent 5.5 s at once ten times,
    1.5-9 s apart (as ``bench/faults.py``'s unplugs, on the robots' clock): per robot, the
    mean NEES of x-y over the poses served between the outages, every 1.5 s."""
    rng = random.Random(seed)
    t, quiet = 40.0, []
    for _ in range(10):
        t += rng.uniform(1.5, 9.0)
        quiet.append((t, t + 5.5))
        t += 5.5
    cfg = scenario_config("mrclam-arena", particles=100, seed=seed)
    if window_s is not None:
        cfg = cfg.model_copy(update={"gap_posterior_window_s": window_s})
    evs, truth, initial, _ = simulate_arena(5, seed, t)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    radio = FleetOutages(quiet)
    nees: dict[int, list[float]] = {rid: [] for rid in initial}
    next_sample = quiet[0][0]
    for e in evs:
        if e.t >= next_sample:
            next_sample += 1.5
            for rid, r in est.estimate().items():
                if any(a <= r.t < b for a, b in quiet):
                    continue
                tr = truth[rid]
                err = np.array([r.mean[0] - np.interp(r.t, tr[:, 0], tr[:, 1]),
                                r.mean[1] - np.interp(r.t, tr[:, 0], tr[:, 2])])  # fmt: skip
                nees[rid].append(float(err @ np.linalg.solve(r.cov[:2, :2], err)))
        if (seen := radio.passes(e)) is not None:
            est.push(seen)
    return {rid: float(np.mean(v)) for rid, v in nees.items()}


def test_pso_fastslam_sigma_between_repeated_outages_follows_the_gap_posterior() -> None:
    """Between outages the joint particle set has degenerated on the robots' wide post-gap
    posteriors, sometimes on the wrong part of a landmark's ring; the served covariance
    covers each robot's post-gap Gaussian (``gap_floor.GapPosterior``, an EKF with its own
    mean) about the served mean, and a robot re-found against the map carries the map's own
    world-frame error, which the map consider term covers (``map_consider``: the heading
    error times the range in it). Mean NEES2 per robot, seed 0 (a consistent estimate: 2):
    over the five 6.2 with neither, 3.9 with the Gaussian at the particles' mean, 2.7 with the
    consider term too (robot 5 at 5.5), 1.8 with the Gaussian's own mean and the re-found
    robots' sightings as independent errors in the consider term (1.1-2.2; seeds 1-3: 1.7-1.9,
    at most 2.6 per robot)."""
    per_robot = mean_nees_during_outages(0)
    assert np.mean(list(per_robot.values())) < 2.5, per_robot
    assert max(per_robot.values()) < 3.5, per_robot


def test_the_served_sigma_covers_the_distance_to_the_post_gap_ekf() -> None:
    """The particles settled 0.3 m from where the post-gap Gaussian's own EKF update puts the
    robot (one landmark seen from the truth, at the origin): the Gaussian's mean moves to
    the measurement, and the served covariance about the particles' mean covers the distance
    between them, until the two agree."""
    g = GapPosterior(np.zeros(3), np.diag([0.3**2, 0.3**2, 0.05**2]), 0.0)
    lm = np.array([[2.0, 0.0]])
    for _ in range(5):  # the truth: 0.2 m along x, heading 0
        g.observe(lm, np.full((1, 2, 2), 1e-4), np.array([[1.8, 0.0]]), np.array([1e-4]),
                  np.array([1e-4]), 50.0)  # fmt: skip
    assert g.mean[0] == pytest.approx(0.2, abs=0.02)
    particles = np.array([-0.1, 0.0, 0.0])  # the particles' mean, 0.3 m from the EKF's
    C = np.diag([0.02**2, 0.02**2, 0.01**2])
    served = C + g.uncovered(C, particles)
    assert served[0, 0] >= (g.mean[0] - particles[0]) ** 2
    assert not g.uncovered(g.cov, g.mean).any()  # the same Gaussian: nothing uncovered


def served_after_a_gap(
    window: float, serve: bool
) -> tuple[list[dict], StreamingEstimator, list[dict[int, np.ndarray]]]:
    """Two arena robots silent 6 s at once (10-16 s), the map consider term off: the served
    estimates 16-29 s, the estimator, and each robot's particle poses at each of them."""
    cfg = scenario_config("mrclam-arena", particles=40, seed=1).model_copy(
        update={"gap_posterior_window_s": window, "map_consider": False,
                "serve_gap_posterior": serve, "gap_posterior_fade_s": 4.0}
    )  # fmt: skip
    evs, _, initial, _ = simulate_arena(2, 1, 30.0)
    est = StreamingEstimator(cfg, "pso-fastslam")
    for rid, (t0, pose) in initial.items():
        est.add_robot(rid, t0, pose)
    served, particles = [], []
    for e in evs:
        if 10.0 <= e.t < 16.0:
            continue  # both robots silent 6 s
        est.push(replace(e, after_loss=True) if 16.0 <= e.t < 16.1 else e)
        if 16.0 <= e.t < 29.0:
            est.flush()
            served.append(est.estimate())
            poses = est.backend.poses  # type: ignore[attr-defined]
            particles.append({r: poses[r].xbar.copy() for r in initial})
    assert est.counters.gaps == 2
    return served, est, particles


def test_the_gap_posterior_changes_served_covariances_only() -> None:
    """The same events with and without the post-gap Gaussian, not served itself: the same
    means (no particle, weight or draw depends on it), and, the map consider term off (the
    window also makes a re-found robot's sightings independent errors in it), served
    covariances that are never smaller."""
    runs = {window: served_after_a_gap(window, False)[0] for window in (10.0, 0.0)}
    for on, off in zip(runs[10.0], runs[0.0], strict=True):
        for rid in on:
            np.testing.assert_array_equal(on[rid].mean, off[rid].mean)
            assert np.linalg.eigvalsh(on[rid].cov - off[rid].cov).min() > -1e-12
    grew = [np.trace(on[r].cov) > np.trace(off[r].cov) + 1e-9
            for on, off in zip(runs[10.0], runs[0.0], strict=True) for r in on]  # fmt: skip
    assert any(grew)


def test_serving_the_gap_posterior_changes_served_poses_only() -> None:
    """The post-gap Gaussian served (its own mean) against not at all: every particle the
    same, the served means different inside the window, and once the window (10 s, its last
    4 s a fade) is over the served estimate is the particles' own again."""
    on, _, parts_on = served_after_a_gap(10.0, True)
    off, _, parts_off = served_after_a_gap(0.0, False)
    for a, b in zip(parts_on, parts_off, strict=True):
        for rid in a:
            np.testing.assert_array_equal(a[rid], b[rid])
    moved = [np.abs(a[r].mean - b[r].mean).max() for a, b in zip(on, off, strict=True) for r in a]
    assert max(moved) > 1e-3
    after = [(a, b) for a, b in zip(on, off, strict=True) if min(r.t for r in a.values()) > 27.0]
    assert after
    for a, b in after:
        for rid in a:
            np.testing.assert_array_equal(a[rid].mean, b[rid].mean)
            np.testing.assert_array_equal(a[rid].cov, b[rid].cov)


def test_the_served_gap_posterior_fades_into_the_particles_estimate() -> None:
    """``GapPosterior.served``: at alpha 1 the EKF's mean with its covariance where that
    covers the particles' Gaussian about it and that second moment where not, at 0 the
    particles' estimate, and in between a mean on the segment whose covariance covers both
    ends (no jump at the hand-over)."""
    g = GapPosterior(np.array([0.2, 0.0, 0.0]), np.diag([0.01**2, 0.04**2, 0.02**2]), 0.0)
    m, C = np.array([-0.1, 0.0, 0.0]), np.diag([0.02**2, 0.02**2, 0.01**2])
    mean1, cov1 = g.served(m, C, 1.0)
    np.testing.assert_allclose(mean1, g.mean)
    np.testing.assert_allclose(cov1, np.diag([0.02**2 + 0.3**2, 0.04**2, 0.02**2]), atol=1e-15)
    mean0, cov0 = g.served(m, C, 0.0)
    np.testing.assert_allclose(mean0, m)
    np.testing.assert_allclose(cov0, C)
    for alpha in (0.25, 0.5, 0.75):
        mean, cov = g.served(m, C, alpha)
        assert mean[0] == pytest.approx(-0.1 + alpha * 0.3)
        for end in (g.mean, m):  # each end's mean within the served covariance's cover
            e = end - mean
            assert cov[0, 0] >= e[0] ** 2 * min(alpha, 1 - alpha)
    a, b = g.served(m, C, 1e-6), g.served(m, C, 0.0)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    np.testing.assert_allclose(a[1], b[1], atol=1e-6)
