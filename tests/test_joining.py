"""The join search's pieces on their own: pose algebra (properties), the held path, and the
search on constructed cases whose answer is known (one pose, two mirror poses, a ring)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.estimator.config import FilterConfig, JoinConfig, MotionNoise
from gateway.estimator.held import HeldRobot
from gateway.estimator.joining import (
    Anchor,
    Found,
    HeldPath,
    Kept,
    SeenAt,
    SeesLandmark,
    Waiting,
    compose,
    confirms,
    inverse,
    locate,
    relative_path,
    resolve,
    search,
)
from gateway.estimator.models import wrap

coord = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
pose = st.tuples(coord, coord, angle).map(np.array)


def _same_pose(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> None:
    np.testing.assert_allclose(a[:2], b[:2], atol=tol)
    assert abs(float(wrap(a[2] - b[2]))) < tol


@given(pose, pose)
def test_compose_then_inverse_is_the_identity(a: np.ndarray, b: np.ndarray) -> None:
    _same_pose(compose(compose(a, b), inverse(b)), a, 1e-8)
    _same_pose(compose(b, inverse(b)), np.zeros(3), 1e-8)
    _same_pose(inverse(inverse(b)), b, 1e-8)


@given(pose, pose, pose)
def test_compose_is_associative(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    _same_pose(compose(compose(a, b), c), compose(a, compose(b, c)), 1e-8)


@given(pose, st.lists(pose, min_size=2, max_size=5).map(np.array))
def test_compose_broadcasts_row_by_row(a: np.ndarray, bs: np.ndarray) -> None:
    rows = compose(np.broadcast_to(a, bs.shape), bs)
    for row, b in zip(rows, bs, strict=True):
        _same_pose(row, compose(a, b))


commands = st.lists(
    st.tuples(st.floats(0.01, 20), st.floats(-1, 1), st.floats(-1, 1)), max_size=6
).map(lambda cs: sorted(cs))


@settings(max_examples=60)
@given(commands, st.floats(-1, 1), st.floats(-1, 1), st.floats(0.1, 10), st.floats(0.1, 10))
def test_relative_path_splits_at_any_instant(
    cmds: list[tuple[float, float, float]], v0: float, w0: float, d1: float, d2: float
) -> None:
    """The path to t2 is the path to t1 followed by the path from t1 (with the command holding
    at t1); heading drift adds up the same way."""
    motion = MotionNoise()
    t1, t2 = d1, d1 + d2
    rel, _, th_var = relative_path(0.0, v0, w0, cmds, np.array([t1, t2]), motion)
    before = [c for c in cmds if c[0] <= t1]
    v1, w1 = (before[-1][1], before[-1][2]) if before else (v0, w0)
    later = [c for c in cmds if c[0] > t1]
    rel2, _, th_var2 = relative_path(t1, v1, w1, later, np.array([t2]), motion)
    _same_pose(rel[1], compose(rel[0], rel2[0]), 1e-7)
    assert th_var[1] == pytest.approx(th_var[0] + th_var2[0], rel=1e-9, abs=1e-12)


@given(st.floats(-1, 1), st.floats(0.1, 30))
def test_a_straight_path_is_its_speed_times_time(v: float, t: float) -> None:
    rel, pos_var, th_var = relative_path(0.0, v, 0.0, [], np.array([0.0, t]), MotionNoise())
    _same_pose(rel[0], np.zeros(3))
    np.testing.assert_allclose(rel[1], [v * t, 0.0, 0.0], atol=1e-9)
    assert pos_var[0] == 0.0 and th_var[0] == 0.0 and pos_var[1] > 0 and th_var[1] > 0


# --- the search on constructed cases -----------------------------------------------------
R11, R22 = 0.05**2, 0.02**2  # sighting noise: m^2, rad^2
BEARINGLESS = 1e6  # a range-only anchor's bearing variance
X0 = np.array([2.0, 2.0, 0.3])  # the held robot's true pose at t0
PATH = HeldPath(0.0, 0.2, 0.0)  # straight at 0.2 m/s
TIMES = np.arange(0.0, 10.0, 0.5)
LINE = {0: np.array([0.0, 0.0]), 1: np.array([4.0, 0.0]), 2: np.array([8.0, 0.0])}
OFF_LINE = {**LINE, 3: np.array([3.0, 6.0])}


def _known(points: dict[int, np.ndarray]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {k: (p, np.eye(2) * 1e-6) for k, p in points.items()}


def _sightings(
    points: dict[int, np.ndarray], path: HeldPath, times: np.ndarray, bearing: bool,
    kb: float = 0.0, cmax: float = math.pi,
) -> list[Anchor]:  # fmt: skip
    """Exact sightings of every point at every time from the true path (ranges only when not
    ``bearing``; a range-only sensor with a bearing-dependent scale measures
    ``r (1 + kb min(|c|, cmax)^2)`` at the point's bearing ``c``)."""
    rel = path.at(times, MotionNoise()).rel
    out: list[Anchor] = []
    for t, r in zip(times, rel, strict=True):
        p = compose(X0, r)
        for lid, lm in points.items():
            d = lm - p[:2]
            c = float(wrap(math.atan2(d[1], d[0]) - p[2]))
            b = c if bearing else 0.0
            rng = float(np.hypot(*d)) * (1.0 + kb * min(abs(c), cmax) ** 2)
            extra = {"kb": kb, "cmax": cmax} if kb else {}
            out.append(SeesLandmark(float(t), lid, (rng, b), R11,
                                    R22 if bearing else BEARINGLESS, **extra))  # fmt: skip
    return out


def _search(points: dict[int, np.ndarray], anchors: list[Anchor], seed: int = 1):
    times = np.array([a.t for a in anchors])
    path = PATH.at(times, MotionNoise())
    return search(anchors, _known(points), path, JoinConfig(), np.random.default_rng(seed))


def _near(a: np.ndarray, b: np.ndarray, m: float = 0.1, rad: float = 0.1) -> bool:
    return bool(np.hypot(*(a[:2] - b[:2])) < m and abs(float(wrap(a[2] - b[2]))) < rad)


def test_ranges_to_points_on_a_line_leave_two_mirror_poses() -> None:
    """A straight path ranging three collinear points: the pose and its mirror image across
    the line explain the ranges equally; the search keeps both and does not join."""
    res = _search(LINE, _sightings(LINE, PATH, TIMES, bearing=False))
    mirror = np.array([X0[0], -X0[1], -X0[2]])
    assert not res.ok and res.reason.startswith("ambiguous")
    assert len(res.modes) >= 2
    best_two = [m.pose for m in res.modes[:2]]
    assert any(_near(p, X0) for p in best_two) and any(_near(p, mirror) for p in best_two)
    assert abs(res.modes[0].cost - res.modes[1].cost) < 1.0


def test_a_point_off_the_line_tells_the_mirror_poses_apart() -> None:
    res = _search(OFF_LINE, _sightings(OFF_LINE, PATH, TIMES, bearing=False))
    assert res.ok and res.reason == "joined"
    assert res.best is not None and _near(res.best.pose, X0, 0.05, 0.05)
    assert all(m.cost - res.best.cost >= JoinConfig().margin for m in res.modes[1:])


KB, CMAX = -0.45, 0.6  # a camera's depth: ranges short off its axis, held beyond 0.6 rad
TURNING = HeldPath(0.0, 0.2, 0.15)


def test_a_bearing_dependent_range_is_taken_at_each_candidates_own_bearing() -> None:
    """Ranges whose scale depends on the target's bearing (a camera's depth, 5-15 % short
    off axis): the search predicts each at the bearing its candidate pose gives, so exact
    readings put the start pose where it is; the same readings taken as plain ranges (the
    term ignored) leave it off."""
    anchors = _sightings(OFF_LINE, TURNING, TIMES, bearing=False, kb=KB, cmax=CMAX)
    times = np.array([a.t for a in anchors])
    known, path = _known(OFF_LINE), TURNING.at(times, MotionNoise())
    res = search(anchors, known, path, JoinConfig(), np.random.default_rng(1))
    assert res.ok and res.best is not None and _near(res.best.pose, X0, 0.02, 0.02)
    assert res.best.cost < 1e-3  # the true pose explains every reading exactly
    plain = [dataclasses.replace(a, kb=0.0) for a in anchors if isinstance(a, SeesLandmark)]
    off = search(list(plain), known, path, JoinConfig(), np.random.default_rng(1))
    assert off.best is not None and not _near(off.best.pose, X0, 0.1, 0.1)


def test_a_bearing_dependent_range_keeps_the_mirror_of_a_straight_path() -> None:
    """The term sees the bearing squared, the same on both sides of the anchors' line: a
    straight path ranging collinear points still leaves the pose and its mirror image, and
    the search does not join."""
    res = _search(LINE, _sightings(LINE, PATH, TIMES, bearing=False, kb=KB, cmax=CMAX))
    mirror = np.array([X0[0], -X0[1], -X0[2]])
    assert not res.ok and res.reason.startswith("ambiguous")
    best_two = [m.pose for m in res.modes[:2]]
    assert any(_near(p, X0) for p in best_two) and any(_near(p, mirror) for p in best_two)


def test_a_range_taken_within_a_field_of_view_rules_out_poses_facing_away() -> None:
    """A sensor that ranges only within its field of view (a camera, +-0.6 rad): a candidate
    pose that puts the ranged target behind it explains the reading badly (NIS above the
    gate); facing it, or with a sensor that ranges all round, the heading is free."""
    lm = {0: np.array([3.0, 0.0])}
    facing, away = np.array([[0.0, 0.0, 0.1]]), np.array([[0.0, 0.0, 0.1 + math.pi]])
    path = HeldPath(0.0, 0.0, 0.0).at(np.array([0.0]), MotionNoise()).rebased(0)
    gate = JoinConfig().gate_nis
    for fov, far in ((0.6, True), (math.pi, False)):
        a = [SeesLandmark(0.0, 0, (3.0, 0.0), R11, BEARINGLESS, fov=fov)]
        pb = resolve(a, _known(lm), path, gate)
        assert float(pb.nis(facing)[0, 0]) < 1e-6
        assert (float(pb.nis(away)[0, 0]) > gate) is far


def test_a_pose_found_from_ranges_joins_only_when_a_later_search_finds_it_again() -> None:
    """One search's answer from ranges is held back (a wrong mode can explain one window of
    ranges: a misread landmark id, a ring the swarm missed the true pose on); the next search,
    with newer ranges, that lands on the same pose carried along the path joins it. Sightings
    with a bearing join at once, as before; ``confirm_ranges = false`` does too."""
    ranges = _sightings(OFF_LINE, TURNING, TIMES, bearing=False)
    known, cfg = _known(OFF_LINE), FilterConfig()
    held = HeldRobot(t0=0.0, v0=TURNING.v0, w0=TURNING.w0, anchors=ranges[:40])
    first = held.locate(known, cfg, np.random.default_rng(4))
    assert isinstance(first, Waiting) and first.reason.startswith("found once from ranges")
    held.anchors = ranges
    second = held.locate(known, cfg, np.random.default_rng(5))
    assert isinstance(second, Found) and _near(second.pose0, X0, 0.05, 0.05)
    sightings = HeldRobot(t0=0.0, v0=TURNING.v0, w0=TURNING.w0,
                          anchors=_sightings(OFF_LINE, TURNING, TIMES, bearing=True))  # fmt: skip
    assert isinstance(sightings.locate(known, cfg, np.random.default_rng(4)), Found)
    off = cfg.model_copy(update={"join": JoinConfig(confirm_ranges=False)})
    once = HeldRobot(t0=0.0, v0=TURNING.v0, w0=TURNING.w0, anchors=ranges[:40])
    assert isinstance(once.locate(known, off, np.random.default_rng(4)), Found)


def test_a_later_search_elsewhere_does_not_confirm_the_earlier_pose() -> None:
    """:func:`confirms` carries the earlier pose along the held path to the later search's
    newest anchor: the same pose agrees, one a metre or 0.5 rad away does not."""
    path = TURNING.at(np.array([4.0, 9.0]), MotionNoise()).rel
    at4, at9 = compose(X0, path[0]), compose(X0, path[1])
    cov = np.diag([0.01, 0.01, 0.001])

    def found(t: float, pose: np.ndarray) -> Found:
        return Found(X0, cov, 0.1, t, pose, cov, True)

    jc = JoinConfig()
    assert confirms(found(4.0, at4), (9.0, at9, cov), TURNING, MotionNoise(), jc)
    for shift in ([1.0, 0.0, 0.0], [0.0, 0.0, 0.5]):
        moved = found(4.0, at4 + np.array(shift))
        assert not confirms(moved, (9.0, at9, cov), TURNING, MotionNoise(), jc)


def test_one_landmark_seen_from_one_place_is_a_ring_of_poses() -> None:
    """A robot that does not move and sees one landmark: every pose on the ring around it
    (at the range, facing at the bearing) explains the sightings; the search does not join,
    and what it found lies on that ring."""
    still = HeldPath(0.0, 0.0, 0.0)
    one = {0: np.array([1.0, -1.0])}
    anchors = _sightings(one, still, TIMES, bearing=True)
    times = np.array([a.t for a in anchors])
    res = search(anchors, _known(one), still.at(times, MotionNoise()), JoinConfig(),
                 np.random.default_rng(2))  # fmt: skip
    assert not res.ok
    r, b = anchors[0].z if isinstance(anchors[0], SeesLandmark) else (0.0, 0.0)
    for m in res.modes:
        d = one[0] - m.pose[:2]
        assert float(np.hypot(*d)) == pytest.approx(r, abs=0.05)
        assert float(wrap(math.atan2(d[1], d[0]) - m.pose[2] - b)) == pytest.approx(0, abs=0.05)
    spread = np.ptp([math.atan2(*(m.pose[:2] - one[0])[::-1]) for m in res.modes])
    assert len(res.modes) >= 2 and spread > 1.0  # modes around the ring, not one place


def test_too_few_anchors_wait_for_more() -> None:
    anchors = _sightings(OFF_LINE, PATH, TIMES[:1], bearing=False)[:3]
    res = _search(OFF_LINE, anchors)
    assert not res.ok and res.reason.startswith("waiting") and res.modes == []


# --- locate: the one call ----------------------------------------------------------------
def test_locate_finds_the_start_pose_keeps_an_agreeing_prediction_and_waits() -> None:
    cfg = FilterConfig()
    anchors = _sightings(OFF_LINE, PATH, TIMES, bearing=True)
    known = _known(OFF_LINE)
    found = locate(PATH, anchors, known, cfg, np.random.default_rng(3))
    assert isinstance(found, Found) and _near(found.pose0, X0, 0.05, 0.05)
    assert found.cov0.shape == (3, 3) and 0 < found.sigma_m < cfg.join.max_sigma_m
    prior = (X0 + np.array([0.05, 0.0, 0.0]), np.eye(3) * 0.01)
    assert isinstance(locate(PATH, anchors, known, cfg, np.random.default_rng(3), prior), Kept)
    far = (X0 + np.array([3.0, 0.0, 0.0]), np.eye(3) * 0.01)
    moved = locate(PATH, anchors, known, cfg, np.random.default_rng(3), far)
    assert isinstance(moved, Found) and _near(moved.pose0, X0, 0.05, 0.05)
    waiting = locate(PATH, anchors[:2], known, cfg, np.random.default_rng(3))
    assert isinstance(waiting, Waiting) and waiting.reason.startswith("waiting")


def test_locate_uses_a_tracked_robots_fix_of_the_held_robot() -> None:
    """Sightings of the held robot by a localized robot (its position at four instants) and
    two landmark sightings: together they pin the start pose down."""
    rel = PATH.at(TIMES, MotionNoise()).rel
    fixes: list[Anchor] = [
        SeenAt(float(t), compose(X0, r)[:2].copy(), np.eye(2) * 0.02**2)
        for t, r in zip(TIMES[::5], rel[::5], strict=True)
    ]
    anchors = sorted(fixes + _sightings({3: OFF_LINE[3]}, PATH, TIMES[::5], bearing=True),
                     key=lambda a: a.t)  # fmt: skip
    found = locate(PATH, anchors, _known(OFF_LINE), FilterConfig(), np.random.default_rng(4))
    assert isinstance(found, Found) and _near(found.pose0, X0, 0.1, 0.1)
