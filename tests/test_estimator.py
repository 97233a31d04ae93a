"""The estimator: models, resampling, streaming semantics, consistency, baselines, data loader."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.datasets import mrclam
from gateway.estimator.base import EstimatorError, Obs
from gateway.estimator.config import FilterConfig, JoinConfig, MotionNoise, SensorNoise
from gateway.estimator.events import Observations
from gateway.estimator.fastslam import ParticleBackend, low_variance_indices
from gateway.estimator.models import integrate, wrap
from gateway.estimator.stream import StreamingEstimator
from gateway.tools.evaluate import run_sim
from tests.conftest import MRCLAM


def step_by_step(pose: np.ndarray, segs: np.ndarray, noise: MotionNoise):
    """Reference: one segment at a time with the textbook EKF prediction G P G^T + V M V^T."""
    x = pose.astype(float).copy()
    P = np.zeros((3, 3))
    for dt, v, w in segs:
        th = x[2] + w * dt / 2
        G = np.array([[1, 0, -v * dt * np.sin(th)], [0, 1, v * dt * np.cos(th)], [0, 0, 1]])
        V = np.array(
            [
                [np.cos(th), -0.5 * v * dt * np.sin(th)],
                [np.sin(th), 0.5 * v * dt * np.cos(th)],
                [0, 1],
            ]
        )
        M = np.diag(
            [(noise.alpha_v * v * v + noise.q_v) * dt, (noise.alpha_w * w * w + noise.q_w) * dt]
        )
        x = x + np.array([v * dt * np.cos(th), v * dt * np.sin(th), w * dt])
        P = G @ P @ G.T + V @ M @ V.T
    x[2] = wrap(x[2])
    return x, P


def test_batched_integration_matches_step_by_step() -> None:
    rng = np.random.default_rng(0)
    noise = MotionNoise(alpha_v=0.1, q_v=0.001, alpha_w=0.1, q_w=0.01)
    segs = np.column_stack([np.full(200, 0.01), rng.uniform(0, 0.3, 200), rng.uniform(-1, 1, 200)])
    pose = np.array([[1.0, -2.0, 3.0]])
    out, G, Q = integrate(pose, segs, noise)
    ref_x, ref_P = step_by_step(pose[0], segs, noise)
    np.testing.assert_allclose(out[0], ref_x, atol=1e-9)
    # The batched noise drops the half-step lever of the heading noise (second order in dt).
    np.testing.assert_allclose(Q[0], ref_P, rtol=0.02, atol=1e-7)
    # G carries an initial heading error into position with the chord as lever arm.
    chord = ref_x[:2] - pose[0, :2]
    np.testing.assert_allclose(G[0, :2, 2], [-chord[1], chord[0]], atol=1e-9)


def test_split_integration_equals_one_batch() -> None:
    rng = np.random.default_rng(1)
    noise = MotionNoise()
    segs = np.column_stack([np.full(50, 0.02), rng.uniform(0, 0.2, 50), rng.uniform(-1, 1, 50)])
    pose = rng.normal(size=(7, 3))
    S0 = np.tile(np.diag([0.01, 0.02, 0.003]), (7, 1, 1))
    x1, G1, Q1 = integrate(pose, segs, noise)
    xa, Ga, Qa = integrate(pose, segs[:20], noise)
    xb, Gb, Qb = integrate(xa, segs[20:], noise)
    np.testing.assert_allclose(x1, xb, atol=1e-12)
    one = G1 @ S0 @ G1.transpose(0, 2, 1) + Q1
    two = Gb @ (Ga @ S0 @ Ga.transpose(0, 2, 1) + Qa) @ Gb.transpose(0, 2, 1) + Qb
    np.testing.assert_allclose(one, two, atol=1e-12)


def test_low_variance_resampling_keeps_proportions_by_index() -> None:
    rng = np.random.default_rng(2)
    w = np.array([0.5, 0.5, 0.0, 0.0])
    idx = low_variance_indices(w, rng)
    assert sorted(idx.tolist()) == [0, 0, 1, 1]  # both halves survive (no aliasing)
    w = rng.dirichlet(np.ones(50))
    counts = np.bincount(low_variance_indices(w, rng), minlength=50)
    assert np.all(np.abs(counts - w * 50) <= 1.0)


def _est(estimator: str = "pso-fastslam", **kw) -> StreamingEstimator:
    cfg = FilterConfig(
        particles=50, sensor=SensorNoise(sigma_range_m=0.1, sigma_bearing_rad=0.02), **kw
    )
    e = StreamingEstimator(cfg, estimator)
    e.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    return e


def test_bad_values_are_rejected_and_leave_state_untouched() -> None:
    e = _est()
    e.odometry(1, 0.1, 0.1, 0.0)
    before = e.estimate()[1]
    with pytest.raises(EstimatorError, match="non-finite"):
        e.odometry(1, 0.2, float("nan"), 0.0)
    with pytest.raises(EstimatorError, match="range must be finite and >= 0"):
        e.observe(1, 0.2, [Obs(7, False, 1.0, 0.1), Obs(8, False, -1.0, 0.0)])
    with pytest.raises(EstimatorError, match="range must be finite"):
        e.observe(1, 0.2, [Obs(7, False, float("inf"), 0.0)])
    with pytest.raises(EstimatorError, match="bad initial pose"):
        e.add_robot(2, 0.0, (0.0, float("nan"), 0.0))
    after = e.estimate()[1]
    np.testing.assert_array_equal(before.mean, after.mean)
    np.testing.assert_array_equal(before.cov, after.cov)
    assert e.counters.invalid == 4  # every rejected call counts once, add_robot's too
    assert not e.has_robot(2)
    assert e.landmarks() == {}
    assert not e.has_robot(2)


def test_out_of_order_duplicates_gaps_and_new_robots() -> None:
    cfg = FilterConfig(particles=20)
    e = StreamingEstimator(cfg, "fastslam", reorder_window_s=0.5)
    e.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    e.odometry(1, 0.0, 1.0, 0.0)
    e.odometry(1, 0.2, 1.0, 0.0)
    e.odometry(1, 0.1, 1.0, 0.0)  # out of order, inside the window: sorted
    e.odometry(1, 0.2, 1.0, 0.0)  # duplicate
    e.odometry(1, 3.0, 0.0, 0.0)  # a 2.8 s gap: the command holds across it
    e.odometry(3, 3.0, 0.0, 0.0)  # a robot appearing late, no start pose: held, not guessed
    e.flush()
    assert e.counters.duplicates == 1 and e.counters.late == 0
    est = e.estimate()
    np.testing.assert_allclose(est[1].mean[:2], [3.0, 0.0], atol=1e-9)
    assert 3 not in est and e.has_robot(3)
    assert e.joining_status()[3]["anchors"] == 0
    e.odometry(1, 0.05, 1.0, 0.0)  # far behind what was released: late
    e.flush()
    assert e.counters.late == 1


def test_single_robot_localizes_and_maps_consistently_in_simulation() -> None:
    res = run_sim("paper-small-noise", "pso-fastslam", duration=30.0, particles=50)
    assert res["rmse_position_m"] < 1.0
    assert res["landmarks_estimated"] >= 5
    assert res["rmse_landmark_m"] < 1.5
    dr = run_sim("paper-small-noise", "dead-reckoning", duration=30.0)
    ekf = run_sim("paper-small-noise", "ekf-slam", duration=30.0)
    assert ekf["rmse_position_m"] < dr["rmse_position_m"]
    assert 0.5 < ekf["nees_mean"] < 6.0  # EKF-SLAM is consistent on its own model


def test_robot_robot_observation_updates_both_without_double_counting() -> None:
    """One sighting of a poorly known robot 2 by a well-known robot 1, in the joint particle set:
    robot 2's posterior is the linear-Gaussian answer (its fix is as tight as the measurement
    plus robot 1's uncertainty, no tighter: the observation is used once), and robot 1, which
    cannot learn from a robot it barely knows, keeps its own uncertainty."""
    cfg = FilterConfig(
        particles=400, sensor=SensorNoise(sigma_range_m=0.05, sigma_bearing_rad=0.01)
    )
    be = ParticleBackend(cfg)
    p1 = np.diag([1e-4, 1e-4, 1e-6])
    be.add_robot(1, 0.0, np.array([0.0, 0.0, 0.0]), p1)
    be.add_robot(2, 0.0, np.array([2.5, 0.3, 0.0]), np.diag([1.0, 1.0, 1e-6]))  # truth (2, 0)
    before = be.robot_estimate(2, 0.0)
    be.update(1, 0.0, [Obs(2, True, 2.0, 0.0)])
    after = be.robot_estimate(2, 0.0)
    assert np.hypot(*(after.mean[:2] - [2.0, 0.0])) < 0.1 * np.hypot(*(before.mean[:2] - [2, 0]))
    expected_xx = 0.05**2 + p1[0, 0]
    expected_yy = (2.0 * 0.01) ** 2 + p1[1, 1] + 2.0**2 * p1[2, 2]
    assert 0.8 * expected_xx < after.cov[0, 0] < 1.25 * expected_xx
    assert 0.8 * expected_yy < after.cov[1, 1] < 1.25 * expected_yy
    me = be.robot_estimate(1, 0.0)
    assert np.trace(me.cov[:2, :2]) > 0.7 * np.trace(p1[:2, :2])


def test_mrclam_loader_counts() -> None:
    d = mrclam.load(MRCLAM)
    counts = {r: (len(x.odometry), len(x.groundtruth)) for r, x in d.robots.items()}
    assert counts == {
        1: (58598, 58389),
        2: (60936, 56529),
        3: (55085, 53545),
        4: (62207, 63081),
        5: (59787, 58414),
    }
    assert d.unknown_barcodes == {1: 0, 2: 0, 3: 9, 4: 0, 5: 0}
    assert sum(len(x.measurements) for x in d.robots.values()) == 20282 - 9
    assert len(d.landmarks) == 15
    evs = mrclam.events(d)
    assert sum(isinstance(e, Observations) for e in evs) == 2032 + 2585 + 2717 + 1463 + 2767
    t0, pose = d.initial_pose(1)
    assert t0 == d.robots[1].odometry[0, 0] and np.all(np.isfinite(pose))


def _one_update(pso_enabled: bool, mode: str = "proposal", seed: int = 0):
    """One observation of 6 well-mapped landmarks by a robot whose prediction is 3 sigma off."""
    cfg = FilterConfig(
        particles=300, seed=seed, sensor=SensorNoise(sigma_range_m=0.05, sigma_bearing_rad=0.01)
    )
    cfg = cfg.model_copy(
        update={
            "pso": cfg.pso.model_copy(
                update={"enabled": pso_enabled, "mode": mode, "trigger_nis": 0.0}
            )
        }
    )
    be = ParticleBackend(cfg)
    truth = np.array([0.0, 0.0, 0.0])
    prior_mean = np.array([0.3, -0.3, 0.05])  # 3 sigma off in each coordinate
    prior_cov = np.diag([0.1**2, 0.1**2, 0.0167**2])
    be.add_robot(1, 0.0, prior_mean, prior_cov)
    ps = be.team
    lms = np.array([[3, 0], [0, 3], [-3, 0], [0, -3], [2, 2], [-2, 2]], float)
    for j, m in enumerate(lms):  # a well-known map in every particle
        slot = ps.slot(10 + j)
        ps.lm_mu[:, slot] = m
        ps.lm_P[:, slot] = np.eye(2) * 1e-6
    obs = []
    for j, m in enumerate(lms):
        d = m - truth[:2]
        obs.append(Obs(10 + j, False, float(np.hypot(*d)), float(np.arctan2(d[1], d[0]))))
    ps.logw = np.zeros(ps.n)
    be.config = cfg.model_copy(update={"resample_threshold": 1e-9})  # look before resampling
    stats = be.update(1, 0.0, obs)
    return be.robot_estimate(1, 0.0), stats


def test_pso_proposal_lifts_n_eff_and_stays_unbiased() -> None:
    """When the prediction misses the likelihood, FastSLAM 1.0 wastes its particles; the
    PSO-located, weight-corrected proposal keeps them useful and its estimate is correct."""
    _, fs = _one_update(False)
    pso_est, pso = _one_update(True)
    assert pso.n_eff > 5 * fs.n_eff
    assert pso.pso_iterations >= 1
    # The posterior is dominated by the 6 precise observations: the mean sits near the truth,
    # and the reported covariance covers the error (the weights were corrected, not ignored).
    err = pso_est.mean - np.zeros(3)
    assert np.hypot(err[0], err[1]) < 0.05
    nees = float(err @ np.linalg.inv(pso_est.cov) @ err)
    assert nees < 16.3  # chi2_3(0.999)


def test_move_only_ablation_is_overconfident_compared_with_corrected_proposal() -> None:
    spreads = {}
    for mode in ("move", "proposal"):
        est, _ = _one_update(True, mode)
        spreads[mode] = np.trace(est.cov[:2, :2])
    # Moving particles to the swarm's optimum without correction collapses the spread.
    assert spreads["move"] < spreads["proposal"]


@pytest.mark.parametrize("estimator", ["pso-fastslam", "fastslam", "ekf-slam"])
def test_extreme_but_valid_observations_keep_every_estimate_finite(estimator: str) -> None:
    """Ranges of 0, 1e-9 and 1e6 m, bearings of +-10 rad, wild commands: accepted (they are
    valid values) and the filter stays finite."""
    rng = np.random.default_rng(3)
    est = StreamingEstimator(FilterConfig(particles=30), estimator)
    est.add_robot(1, 0.0, (0, 0, 0))
    est.add_robot(2, 0.0, (1, 0, 0))
    t = 0.0
    for k in range(600):
        t += 0.05
        est.odometry(1, t, rng.normal(0, 1), rng.normal(0, 2))
        est.odometry(2, t, rng.normal(0, 1), rng.normal(0, 2))
        if k % 3 == 0:
            obs = []
            for _ in range(int(rng.integers(1, 5))):
                subject = int(rng.choice([2, 10, 11, 12]))
                r = float(rng.choice([0.0, 1e-9, rng.uniform(0, 20), 1e6]))
                obs.append(Obs(subject, subject == 2, r, float(rng.uniform(-10, 10))))
            est.observe(1, t, obs)
    for e in est.estimate().values():
        assert np.all(np.isfinite(e.mean)) and np.all(np.isfinite(e.cov))
    for m, P in est.landmarks().values():
        assert np.all(np.isfinite(m)) and np.all(np.isfinite(P))


def test_map_consider_term_adds_correlated_pose_and_averaged_measurement_variance() -> None:
    from gateway.estimator.fastslam import MapConsider

    mc = MapConsider()
    r, r11, r22 = np.array([2.0]), np.array([0.01]), np.array([0.0001])
    meas = 0.5 * (0.01 + 4.0 * 0.0001)
    for _ in range(100):  # the same observer accuracy every time: pose errors do not average
        mc.sighted(1, 0.03**2, [10], r, r11, r22)
    assert mc.landmark_var(10) == pytest.approx(0.03**2 + meas / 100)
    assert mc.robot_var[1] == pytest.approx(mc.landmark_var(10))
    assert mc.landmark_var(99) == 0.0


def test_map_consider_changes_reported_covariances_only() -> None:
    """The consider term is reporting: the same seed gives the same means with it on or off,
    and covariances that are larger by exactly the term."""
    outs = {}
    for on in (True, False):
        res = run_sim(
            "paper-small-noise", "pso-fastslam", duration=15.0, particles=30, map_consider=on
        )
        outs[on] = res
    est_on, est_off = outs[True]["_estimator"], outs[False]["_estimator"]
    a, b = est_on.estimate()[1], est_off.estimate()[1]
    np.testing.assert_allclose(a.mean, b.mean)
    extra = est_on.backend.consider.robot_var[1]
    assert extra > 0
    np.testing.assert_allclose(a.cov - b.cov, np.diag([extra, extra, 0.0]), atol=1e-12)
    assert outs[True]["nees_mean"] < outs[False]["nees_mean"]


def test_a_removed_filter_key_fails_naming_its_replacement() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="max_event_age_s was removed: use late_tolerance_s"):
        FilterConfig(max_event_age_s=5.0)
    with pytest.raises(ValidationError, match="no_such_key"):
        FilterConfig(no_such_key=1.0)
    moved = {
        "relocalize_nis": (FilterConfig, "tracking.relocalize_nis"),
        "reorder_window_s": (FilterConfig, r"\[estimator\] reorder_window_s"),
        "gap_s": (MotionNoise, "tracking.gap_s"),
        "lost_frames": (JoinConfig, "tracking.lost_frames"),
        "rejoin_gap_s": (JoinConfig, "tracking.rejoin_gap_s"),
    }
    for key, (section, instead) in moved.items():
        with pytest.raises(ValidationError, match=f"{key} was removed: use {instead}"):
            section(**{key: 1.0})


def test_a_moved_key_in_the_config_file_names_its_new_place(tmp_path) -> None:
    from gateway.config import ConfigError, load_config

    cfg = tmp_path / "zigloc.toml"
    cfg.write_text("[estimator.filter]\nreorder_window_s = 0.5\n")
    with pytest.raises(ConfigError, match=r"reorder_window_s was removed: use \[estimator\]"):
        load_config(cfg, env={})
    cfg.write_text("[estimator.filter.join]\nlost_frames = 4\n")
    with pytest.raises(ConfigError, match=r"lost_frames was removed: use tracking\.lost_frames"):
        load_config(cfg, env={})
    cfg.write_text(
        "[estimator]\nreorder_window_s = 0.5\n[estimator.filter.tracking]\nlost_frames = 4\n"
    )
    loaded = load_config(cfg, env={})
    assert loaded.estimator.reorder_window_s == 0.5
    assert loaded.estimator.filter_config().tracking.lost_frames == 4


def test_robots_a_resampling_did_not_touch_follow_it_as_if_copied_at_once(monkeypatch) -> None:
    """Robots left alone over many resamplings (more than a lineage keeps) hold the arrays
    one index copy per resampling gives, and a robot moved into another set (a group merge)
    follows that set's resamplings from then on."""
    from gateway.estimator import fastslam
    from gateway.estimator.groups import merge_particle_sets

    drawn: list[np.ndarray] = []
    draw = fastslam.low_variance_indices

    def recorded(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        drawn.append(draw(w, rng))
        return drawn[-1]

    monkeypatch.setattr(fastslam, "low_variance_indices", recorded)
    cfg = FilterConfig(particles=30, resample_threshold=1.0)  # every frame resamples

    def backend(rids: list[int]) -> ParticleBackend:
        be = ParticleBackend(cfg)
        for rid in rids:
            be.add_robot(rid, 0.0, np.array([rid, 0.0, 0.0]), np.eye(3) * 1e-3)
            be.diffuse(rid, np.eye(3) * 0.04)  # every particle its own pose
            be.poses[rid].roughen_until = -np.inf
        return be

    def frames(be: ParticleBackend, rid: int, count: int) -> None:
        for _ in range(count):
            be.predict(rid, 0.1, 0.2, 0.05)
            x, y, _ = be.robot_estimate(rid, 0.0).mean
            d = np.array([2.0, 1.0]) - (x, y)
            be.update(rid, 0.0, [Obs(100 + rid, False, float(np.hypot(*d)), 0.1)])

    a, b = backend([1, 2, 3]), backend([7, 8])
    start = {r: (be.poses[r].xbar.copy(), be.poses[r].sigma.copy()) for be in (a, b)
             for r in be.poses}  # fmt: skip
    drawn.clear()
    frames(a, 1, 80)
    assert len(drawn) > 64  # more than a lineage keeps (fastslam.LINEAGE_STEPS): it restarted
    xb, sg = start[2]
    for idx in drawn:
        xb, sg = xb[idx], sg[idx]
    np.testing.assert_array_equal(a.poses[2].xbar, xb)
    np.testing.assert_array_equal(a.poses[2].sigma, sg)
    drawn.clear()
    frames(b, 7, 5)
    x8, s8 = start[8]
    for idx in drawn:
        x8, s8 = x8[idx], s8[idx]
    np.testing.assert_array_equal(b.poses[8].xbar, x8)
    merge_particle_sets(a, b, np.random.default_rng(1))  # b's particles permuted into a's
    x8, s8 = a.poses[8].xbar.copy(), a.poses[8].sigma.copy()
    drawn.clear()
    frames(a, 1, 4)
    for idx in drawn:
        x8, s8 = x8[idx], s8[idx]
    np.testing.assert_array_equal(a.poses[8].xbar, x8)
    np.testing.assert_array_equal(a.poses[8].sigma, s8)
