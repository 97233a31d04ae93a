"""Range-only readings in every back end, on a small simulated world (short and seeded)."""

import math

import numpy as np
import pytest

from gateway.estimator.base import EstimatorError, RangeObs
from gateway.estimator.config import (
    FilterConfig,
    MotionNoise,
    RangeSensor,
    TrackingConfig,
    mrclam_config,
)
from gateway.estimator.ranging import PathLoss
from gateway.estimator.stream import StreamingEstimator
from gateway.estimator.triangulation import triangulate

ANCHORS = {10: (0.0, 0.0), 11: (6.0, 0.0), 12: (6.0, 5.0), 13: (0.0, 5.0)}
BACKENDS = ("pso-fastslam", "fastslam", "ekf-slam")
K2_HELD_RAD = 1.0


def circle(t: float) -> np.ndarray:
    """The true pose on a 1.5 m circle about (3, 2.5) at 0.3 m/s."""
    w = 0.2
    a = w * t
    return np.array([3.0 + 1.5 * math.sin(a), 2.5 - 1.5 * math.cos(a), a])


def run(
    estimator: str, seconds: float = 40.0, surveyed: bool = True, rssi: PathLoss | None = None,
    outlier_every: int = 0, robust: str = "student-t", seed: int = 0, k2: float = 0.0,
    model_k2: float | None = None, lost_frames: int = 8, start_off_m: float = 0.0,
) -> tuple[StreamingEstimator, float]:  # fmt: skip
    """Drive the circle, ranging to every anchor at 5 Hz (sigma 0.05 m); final position error.

    ``k2``: the sensor's range scale changes by ``k2`` per rad^2 of the anchor's bearing (held
    at :data:`K2_HELD_RAD`); the estimator models ``model_k2`` (default: the same)."""
    rs = RangeSensor(
        sigma_range_m=0.05, robust=robust, rssi=rssi or PathLoss(),
        range_scale_per_rad2=k2 if model_k2 is None else model_k2,
        range_scale_max_bearing_rad=K2_HELD_RAD,
    )  # fmt: skip
    track = TrackingConfig(lost_frames=lost_frames)
    cfg = FilterConfig(particles=60, seed=seed, range_sensor=rs, tracking=track)
    est = StreamingEstimator(cfg, estimator)
    if surveyed:
        est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in ANCHORS.items()})
    est.add_robot(1, 0.0, circle(0.0) + np.array([start_off_m, 0.0, 0.0]))
    rng = np.random.default_rng(seed)
    n = 0
    for k in range(1, int(seconds * 10) + 1):
        t = k * 0.1
        est.odometry(1, t - 0.1, 0.3 + rng.normal(0, 0.01), 0.2 + rng.normal(0, 0.02))
        if k % 2:
            continue
        p = circle(t)
        items = []
        for aid, xy in ANCHORS.items():
            d = math.hypot(xy[0] - p[0], xy[1] - p[1])
            n += 1
            if rssi is not None:
                r = float(rssi.sample_rssi(d, rng))
                items.append(RangeObs(aid, False, float(rssi.range_from_rssi(r)), rssi=r))
            else:
                bad = outlier_every and n % outlier_every == 0
                c = math.atan2(xy[1] - p[1], xy[0] - p[0]) - p[2]
                c = min(abs(math.atan2(math.sin(c), math.cos(c))), K2_HELD_RAD)
                d *= 1.0 + k2 * c * c
                items.append(RangeObs(aid, False, d + rng.normal(0, 0.05) + (3.0 if bad else 0)))
        est.ranges(1, t, items)
    est.flush()
    e = est.estimate().get(1)
    if e is None:  # held: the robot was judged lost
        return est, math.inf
    return est, float(np.hypot(*(e.mean[:2] - circle(e.t)[:2])))


@pytest.mark.parametrize("estimator", BACKENDS)
def test_localizes_against_surveyed_anchors(estimator: str) -> None:
    _, err = run(estimator)
    assert err < 0.15


@pytest.mark.parametrize("estimator", BACKENDS)
def test_maps_anchors_seen_by_range_alone(estimator: str) -> None:
    """One robot maps four anchors from ranges alone. The map's frame is held only by the
    start pose, so a run's map can sit rotated about it (0.4-0.9 m at the anchors in a third
    of the particle filters' runs): judged on the median over five seeds."""
    worst, errs = [], []
    for seed in range(5):
        est, err = run(estimator, seconds=60.0, surveyed=False, seed=seed)
        lms = est.landmarks()
        assert set(lms) == set(ANCHORS)  # every ring collapsed / every landmark triangulated
        worst.append(max(np.hypot(*(m - ANCHORS[aid])) for aid, (m, _) in lms.items()))
        errs.append(err)
    assert np.median(worst) < 0.5, worst
    assert np.median(errs) < 0.5, errs


@pytest.mark.parametrize("estimator", BACKENDS)
def test_a_bearing_dependent_range_scale_is_taken_at_the_predicted_bearing(estimator: str) -> None:
    """A sensor whose range shrinks off its axis (a camera's depth: -0.3 per rad^2, up to 30 %
    short): modelled at each hypothesis' bearing the fix stays good; ignored, it does not
    (lost detection off, so the unmodelled run is scored rather than held and searched)."""
    _, modelled = run(estimator, seconds=20.0, k2=-0.3, lost_frames=10**6)
    _, ignored = run(estimator, seconds=20.0, k2=-0.3, model_k2=0.0, lost_frames=10**6)
    assert modelled < 0.15
    assert ignored > 2.0 * modelled


def test_the_bearing_term_makes_ranges_tell_the_heading() -> None:
    """With a bearing-dependent scale a range depends on the observer's heading: the
    likelihood of a reading peaks at the headings whose predicted bearing explains it (and
    its mirror), and its heading Jacobian matches finite differences."""
    from gateway.estimator import kernels_range

    n = 181
    heading = np.linspace(-1.5, 1.5, n)
    pose = np.column_stack([np.zeros(n), np.zeros(n), heading])
    mu = np.tile([4.0, 0.0], (n, 1, 1, 1))  # the anchor 4 m ahead along x
    p = np.full((n, 1, 1), 1e-8)
    lw = np.zeros((n, 1, 1))
    kb, bearing = -0.4, 0.5  # true heading -0.5 rad: the anchor at bearing +0.5
    z = np.array([4.0 * (1.0 + kb * bearing**2)])
    args = (mu, p, 0 * p, p, lw, z, np.array([0.01**2]), np.zeros(1, dtype=np.int64))
    rob = np.array([0.0, 1e9, 0.0, 1.2])
    ll = kernels_range.loglik(pose, *args, np.array([kb]), rob)
    best = np.sort(np.abs(heading[np.argsort(ll)[-2:]]))
    assert best == pytest.approx([bearing, bearing], abs=0.02)
    flat = kernels_range.loglik(pose, *args, np.zeros(1), rob)
    assert np.ptp(flat) == 0.0  # without the term the heading does not matter
    m = kernels_range._mode
    for th in (-0.7, -0.2, 0.3):
        _, _, _, _, ht = m(0.0, 0.0, th, 4.0, 0.0, 0.0, 0.0, 0.0, z[0], 0.01, 0, kb, 1.2)
        e = 1e-6
        lo = m(0.0, 0.0, th - e, 4.0, 0.0, 0.0, 0.0, 0.0, z[0], 0.01, 0, kb, 1.2)[0]
        hi = m(0.0, 0.0, th + e, 4.0, 0.0, 0.0, 0.0, 0.0, z[0], 0.01, 0, kb, 1.2)[0]
        assert ht == pytest.approx(-(hi - lo) / (2 * e), rel=1e-5)  # innovation = z - h


@pytest.mark.parametrize("estimator", ("pso-fastslam", "ekf-slam"))
def test_a_robot_lost_on_ranges_is_spread_in_place_not_held(estimator: str) -> None:
    """Started 1.2 m off (a drifted estimate), its ranges disagree for the lost frames: the
    robot is spread and watched, not held for a search, and the ranges pull it back."""
    est, err = run(estimator, seconds=20.0, start_off_m=1.2)
    assert est.counters.relocalizations >= 1 and est.counters.lost == 0
    assert est.counters.held_dropped == 0
    assert err < 0.15


def test_ring_is_multimodal_until_seen_from_elsewhere() -> None:
    from gateway.estimator.fastslam import ParticleBackend

    be = ParticleBackend(FilterConfig(particles=20))
    be.add_robot(1, 0.0, np.zeros(3), np.eye(3) * 1e-6)
    be.update_ranges(1, 0.0, [RangeObs(50, False, 4.0)])
    ring = be.rings.rings[50]
    r = np.hypot(ring.mu[..., 0], ring.mu[..., 1])
    assert r == pytest.approx(np.full_like(r, 4.0), abs=0.01)
    assert ring.lw.shape[1] >= 16 and 50 not in be.landmarks()  # a ring, not a landmark yet


@pytest.mark.parametrize("estimator", ("pso-fastslam", "ekf-slam"))
def test_robust_likelihood_shrugs_off_outliers(estimator: str) -> None:
    _, robust = run(estimator, outlier_every=7)
    assert robust < 0.2


def test_rssi_readings_are_weighed_in_log_range() -> None:
    pl = PathLoss(p0_dbm=-40.0, exponent=2.0, sigma_db=2.0)
    _, err = run("pso-fastslam", rssi=pl)
    assert err < 0.5


def test_triangulation_needs_a_baseline_off_the_line() -> None:
    p = np.array([2.0, 3.0])
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    C = np.tile(np.eye(2) * 1e-4, (4, 1, 1))
    r = np.hypot(*(p - line).T)
    assert triangulate(line, C, r, np.full(4, 0.01), 0.5) is None  # mirror (2, -3) as good
    turned = np.vstack([line, [[3.0, 1.5]]])
    C5 = np.tile(np.eye(2) * 1e-4, (5, 1, 1))
    fix = triangulate(turned, C5, np.hypot(*(p - turned).T), np.full(5, 0.01), 0.5)
    assert fix is not None and fix.point == pytest.approx(p, abs=1e-6)


@pytest.mark.parametrize(
    ("reading", "message"),
    [
        (RangeObs(10, False, -1.0), "not in 0-"),
        (RangeObs(10, False, 1e6), "not in 0-"),
        (RangeObs(10, False, float("nan")), "not in 0-"),
        (RangeObs(10, False, 2.0, sigma=0.0), "sigma"),
        (RangeObs(10, False, 2.0, rssi=500.0), "RSSI"),
        (RangeObs(99, False, 2.0), "not in the surveyed map"),
    ],
)
def test_bad_range_is_refused_and_changes_nothing(reading: RangeObs, message: str) -> None:
    est, _ = run("pso-fastslam", seconds=2.0)
    before = est.estimate(1)[1]
    good = RangeObs(11, False, 3.0)
    with pytest.raises(EstimatorError, match=message):
        est.ranges(1, 2.1, [good, reading])
    est.flush()
    after = est.estimate(1)[1]
    assert np.array_equal(before.mean, after.mean) and after.updates == before.updates
    assert est.counters.invalid == 1


def test_robot_robot_ranges_fuse_in_every_backend() -> None:
    for name in BACKENDS:
        cfg = FilterConfig(particles=40, range_sensor=RangeSensor(sigma_range_m=0.05))
        est = StreamingEstimator(cfg, name)
        est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in ANCHORS.items()})
        est.add_robot(1, 0.0, (1.0, 1.0, 0.0))
        # Robot 2 starts 0.5 m off its belief and ranges only to robot 1 (parked) and anchor 10.
        est.add_robot(2, 0.0, (4.0, 1.0, 0.0), np.diag([0.5, 0.5, 0.01]))
        true2 = np.array([4.5, 1.0])
        for k in range(1, 30):
            t = 0.2 * k
            est.odometry(1, t - 0.2, 0.0, 0.0)
            est.odometry(2, t - 0.2, 0.0, 0.0)
            est.ranges(2, t, [RangeObs(1, True, float(np.hypot(*(true2 - [1.0, 1.0]))))])
            est.ranges(2, t + 0.1, [RangeObs(13, False, float(np.hypot(*(true2 - [0.0, 5.0]))))])
        est.flush()
        e = est.estimate(2)[2]
        assert np.hypot(*(e.mean[:2] - true2)) < 0.25, name  # from 0.5 m off


def test_joins_from_ranges_without_a_start_pose() -> None:
    """No start pose: held, searched from range anchors (rings), joined once it has moved."""
    rs = RangeSensor(sigma_range_m=0.05)
    cfg = FilterConfig(particles=40, range_sensor=rs)
    est = StreamingEstimator(cfg, "ekf-slam")
    est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in ANCHORS.items()})
    est.add_robot(1, 0.0, None)
    rng = np.random.default_rng(3)
    for k in range(1, 301):
        t = k * 0.1
        est.odometry(1, t - 0.1, 0.3, 0.2)
        if k % 2 == 0:
            p = circle(t)
            d = {a: math.hypot(xy[0] - p[0], xy[1] - p[1]) for a, xy in ANCHORS.items()}
            est.ranges(1, t, [RangeObs(a, False, r + rng.normal(0, 0.05)) for a, r in d.items()])
    est.flush()
    assert est.counters.joined == 1 and est.joins[-1].joined < 15.0
    e = est.estimate(1)[1]
    assert np.hypot(*(e.mean[:2] - circle(e.t)[:2])) < 0.2


CAMERA_K2, CAMERA_FOV_RAD = -0.45, 0.6  # MRCLAM's camera: depth, not range, within +-0.6 rad
WIDE = {10: (0.0, 0.0), 11: (9.6, 0.0), 12: (9.6, 8.0), 13: (0.0, 8.0)}


def slow_circle(t: float) -> np.ndarray:
    """The true pose on a 1.5 m circle about (4.8, 4.0) at 0.15 m/s (MRCLAM's pace)."""
    a = 0.1 * t
    return np.array([4.8 + 1.5 * math.sin(a), 4.0 - 1.5 * math.cos(a), a])


def camera_join(
    seed: int, anchors: dict[int, tuple[float, float]], pose_at, w: float, seconds: float = 60.0,
    fov: float = CAMERA_FOV_RAD, motion: MotionNoise | None = None,
) -> tuple[StreamingEstimator, float | None, float]:  # fmt: skip
    """A robot without a start pose ranging ``anchors`` with a camera-like sensor (range
    shortened off its axis, ``r (1 + k2 c^2)`` with ``c`` held at the camera's half field of
    view; sigma 0.01 + 0.02 r; it sees anchors within ``fov``) and MRCLAM's odometry noise
    (or ``motion``), PSO-FastSLAM: the stream, the data time it joined (None: never) and its
    position error just after the join (m)."""
    rs = RangeSensor(sigma_range_m=0.01, sigma_range_per_m=0.02, range_scale_per_rad2=CAMERA_K2,
                     range_scale_max_bearing_rad=CAMERA_FOV_RAD)  # fmt: skip
    cfg = FilterConfig(seed=seed, range_sensor=rs, motion=motion or mrclam_config().motion)
    est = StreamingEstimator(cfg, "pso-fastslam")
    est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in anchors.items()})
    est.add_robot(1, 0.0, None)
    rng = np.random.default_rng(seed)
    err = math.inf
    for k in range(1, int(seconds * 10) + 1):
        t = k * 0.1
        est.odometry(1, t - 0.1, 0.15 + rng.normal(0, 0.005), w + rng.normal(0, 0.01))
        if k % 3:
            continue
        p = pose_at(t)
        items = []
        for aid, xy in anchors.items():
            d = math.hypot(xy[0] - p[0], xy[1] - p[1])
            c = math.remainder(math.atan2(xy[1] - p[1], xy[0] - p[0]) - p[2], math.tau)
            if abs(c) <= fov:
                c = min(abs(c), CAMERA_FOV_RAD)
                r = d * (1 + CAMERA_K2 * c * c) + rng.normal(0, 0.01 + 0.02 * d)
                items.append(RangeObs(aid, False, r))
        if items:
            est.ranges(1, t, items)
        if est.joins and err == math.inf:
            e = est.estimate(1)[1]
            err = float(np.hypot(*(e.mean[:2] - pose_at(e.t)[:2])))
    return est, (est.joins[0].joined if est.joins else None), err


@pytest.mark.parametrize("seed", [0, 1])
def test_a_camera_like_range_joins_where_its_bearing_term_puts_the_robot(seed: int) -> None:
    """The join search takes a bearing-dependent range at the bearing each candidate start
    pose predicts (as the filters do), not at its mean over the field of view with the spread
    as noise: a robot that sees one or two anchors at a time while it turns joins within 40 s
    and where it is (before: 0.30-0.34 m off on these seeds, the term's mean biasing the fit)."""
    _, joined, err = camera_join(seed, WIDE, slow_circle, 0.1)
    assert joined is not None and joined < 40.0
    assert err < 0.2


def test_a_straight_path_past_two_anchors_is_never_joined_on_a_mirror() -> None:
    """A straight path along the line of two anchors: the pose and its mirror image across
    that line predict the same ranges (the bearing term sees c^2, the same on both sides),
    so the robot stays held however long it drives (the search finds both, "ambiguous"; a
    sensor that sees all round, its scale held beyond the half field of view)."""
    line = {10: (0.0, 0.0), 11: (8.0, 0.0)}

    def straight(t: float) -> np.ndarray:
        return np.array([1.0 + 0.15 * t, 1.5, 0.0])

    est, joined, _ = camera_join(0, line, straight, 0.0, fov=math.pi, motion=MotionNoise())
    assert joined is None and est.counters.joined == 0
    assert not str(est.joining_status()[1]["reason"]).startswith("joined")


def test_a_range_only_update_keeps_the_heading_as_a_gaussian_given_the_position() -> None:
    """PSO-FastSLAM draws the observer's position and keeps its heading as the proposal's
    Gaussian given that position (Rao-Blackwellised): with a range that does not depend on
    the heading, that is the prior's conditional, mean and variance, in every particle."""
    from gateway.estimator.fastslam import SIGMA_FLOOR, ParticleBackend

    be = ParticleBackend(FilterConfig(particles=20))
    S = np.array([[0.04, 0.0, 0.01], [0.0, 0.04, 0.02], [0.01, 0.02, 0.09]])
    be.add_robot(1, 0.0, np.zeros(3), S)
    be.seed_landmarks({10: (np.array([3.0, 0.0]), np.eye(2) * 1e-6)})
    be.update_ranges(1, 0.0, [RangeObs(10, False, 2.8)])
    rp = be.poses[1]
    Sf = S + SIGMA_FLOOR
    gain = Sf[2, :2] @ np.linalg.inv(Sf[:2, :2])
    assert rp.xbar[:, 2] == pytest.approx(rp.xbar[:, :2] @ gain, abs=1e-9)
    cond = 1.0 / np.linalg.inv(Sf)[2, 2]
    assert rp.sigma[:, 2, 2] == pytest.approx(np.full(20, cond), rel=1e-9)
    assert np.all(rp.sigma[:, :2, :] == 0.0) and np.all(rp.sigma[:, :, :2] == 0.0)


def test_a_range_only_robot_that_drifted_is_spread_less_than_a_moved_one() -> None:
    """Disagreeing range frames spread the pose by ``tracking.range_spread_sigma_*``; other
    frames (a robot maybe moved while silent) by ``relocalize_sigma_*``."""
    from gateway.estimator.tracks import TrackMonitor

    tc = TrackingConfig()
    mon = TrackMonitor(FilterConfig(tracking=tc))
    drifted = [tc.range_spread_sigma_m**2] * 2 + [tc.range_spread_sigma_rad**2]
    assert mon.spread(ranges=True) == pytest.approx(np.diag(drifted))
    moved = [tc.relocalize_sigma_m**2] * 2 + [tc.relocalize_sigma_rad**2]
    assert mon.spread() == pytest.approx(np.diag(moved))
    assert tc.range_spread_sigma_m < tc.relocalize_sigma_m
    single_gaussian = TrackMonitor(FilterConfig(tracking=tc), narrow_range_spread=False)
    assert single_gaussian.spread(ranges=True) == pytest.approx(np.diag(moved))
