"""Issue 23: the estimator feed starts without waiting for its kernels, and reports the pose
latency's parts (reorder hold, frame -> estimate, estimate -> published) separately."""

from __future__ import annotations

import contextlib
import json
import math
import socket
import time

import numpy as np
import pytest

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import AddRobot, EstimatorEvent, Observations, Odometry
from gateway.estimator.reorder import ReorderBuffer
from gateway.fake.coordinator import control
from gateway.runtime.feed import EstimatorFeed, ReleaseClock
from gateway.worlds.world import parse_world
from tests.conftest import feed_on_a_fake_clock, wait_for


def _events(robots: int, steps: int, dt: float = 0.1) -> list[tuple[float, EstimatorEvent]]:
    """(arrival, event): robots at x = robot, odometry every ``dt``, one landmark sighting
    every 5th step."""
    out: list[tuple[float, EstimatorEvent]] = [
        (0.0, AddRobot(0.0, r, (float(r), 0.0, 0.0))) for r in range(1, robots + 1)
    ]
    for k in range(1, steps):
        t = k * dt
        for r in range(1, robots + 1):
            out.append((t, Odometry(t, r, 0.1, 0.0)))
            if k % 5 == 0:
                out.append((t, Observations(t, r, (Obs(7, False, 3.0, 0.2),))))
    return out


def test_events_queued_while_the_kernels_load_are_processed_once_ready() -> None:
    published: list[dict] = []
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 10**6, published.extend)
    assert feed.phase == "compiling" and feed.current_poses() == [] and feed.landmark_map() == []
    for arrival, ev in _events(2, 20):
        assert feed.put(ev, arrival)
    ready: list[str] = []
    feed.on_ready = lambda: ready.append(feed.phase)
    feed.start()
    try:
        wait_for(lambda: feed.ready and feed.depth() == 0 and feed.counters["processed"] > 0, 60)
        wait_for(lambda: feed.counters["processed"] == len(_events(2, 20)), 30)
    finally:
        feed.stop()
    assert ready == ["compiling"]  # on_ready ran before the first event, still compiling
    assert {p["robot"] for p in published} == {1, 2}
    assert feed.est.counters.observations == 2 * 3


def test_latency_parts_reorder_hold_estimate_and_published_are_separate() -> None:
    """A fake clock: frames arrive every 0.1 s with a 0.3 s reorder window and 5 Hz
    publishing. The hold is the window (a frame waits for the frame 0.3 s later), the
    estimate follows its release at once (the clock does not move while processing), and
    publishing waits at most the 0.2 s gap."""
    now = [0.0]
    feed = EstimatorFeed(
        FilterConfig(particles=20),
        "pso-fastslam",
        10**6,
        lambda p: None,
        publish_hz=5.0,
        reorder_window_s=0.3,
        clock=lambda: now[0],
    )
    for arrival, ev in _events(3, 60):
        now[0] = arrival
        feed.put(ev, arrival)
        feed.process_pending()
    lat = feed.counters.latency_json()
    parts = ("reorder_hold", "frame_to_estimate", "estimate_to_published")
    hold, est, pub = (lat[k] for k in parts)
    assert hold["samples"] > 100 and est["samples"] == hold["samples"]
    assert 290.0 <= hold["p50_ms"] <= 310.0 and hold["p99_ms"] <= 410.0
    assert est["p99_ms"] == 0.0
    assert pub["samples"] > 0 and pub["p99_ms"] <= 200.0 + 1e-6
    whole = lat["frame_to_published"]
    assert whole["p50_ms"] >= hold["p50_ms"]


def test_status_latency_has_every_part_before_any_frame() -> None:
    feed = EstimatorFeed(FilterConfig(particles=10), "pso-fastslam", 16, lambda p: None)
    lat = feed.counters.latency_json()
    assert set(lat) == {
        "reorder_hold", "frame_to_estimate", "estimate_to_published", "frame_to_published"
    }  # fmt: skip
    assert all(v == {"samples": 0, "p50_ms": 0.0, "p99_ms": 0.0} for v in lat.values())


def _kernel_inputs(rng) -> dict[str, tuple]:
    """Arguments of every ahead-of-time kernel (N=16 particles, K=3 targets), with some arrays
    strided (not contiguous) as callers may pass them."""
    n, k = 16, 3
    pose = rng.normal(0, 1, (n, 3))
    mu = rng.normal(2, 1, (n, k, 2))
    p11, p12, p22 = (np.full((n, k), 0.02), np.full((n, k), 0.001), np.full((n, k), 0.03))
    z = np.column_stack([rng.uniform(1, 3, k), rng.uniform(-1, 1, k)])
    r11, r22 = np.full(k, 0.01), np.full(k, 0.0004)
    sigma = np.tile(np.diag([0.01, 0.02, 0.005]), (n, 1, 1))
    prec = np.linalg.inv(sigma)
    eps = rng.standard_normal((n, 3))
    wide = rng.normal(0, 1, (n, 6))[:, ::2]  # a strided (n, 3) view
    segs = np.column_stack([np.full(5, 0.1), rng.uniform(0, 0.5, 5), rng.uniform(-1, 1, 5)])
    m = tuple(float(v) for v in rng.uniform(0.01, 0.2, 10))
    lm_P = np.tile(np.diag([0.05, 0.05]), (n, 4, 1, 1))
    return {
        "loglik": (wide, mu, p11, p12, p22, z, r11, r22, 9.0),
        "mean_nis": (pose, mu, p11, p12, p22, z, r11, r22),
        "prior_sample": (pose, sigma, eps),
        "log_posterior": (wide, pose, prec, mu, p11, p12, p22, z, r11, r22, 9.0),
        "laplace_sample": (pose, sigma, prec, wide, mu, p11, p12, p22, z, r11, r22, 9.0, 2, eps),
        "update_landmarks": (pose, rng.normal(2, 1, (n, 4, 2)), lm_P, np.array([0, 2, 3]),
                             z, r11, r22, 9.0),
        "path_moments": (segs, 0.1, 0.001, 0.1, 0.001),
        "motion_in_frames": (pose, m, 0.0001),
        "propagate": (pose.copy(), sigma.copy(), m, 0.0001),
        "condition_on_sighting": (pose.copy(), sigma.copy(), wide, 2.0, 0.3, 0.01, 0.001,
                                  1e-8, 9.0),
        "swarm_move": (pose.copy(), eps.copy(), wide, pose[0].copy(), rng.random((n, 3)),
                       rng.random((n, 3)), 0.7, 1.5, 1.5, np.full((n, 3), 0.3)),
        "swarm_best": (wide, rng.normal(0, 1, n), pose.copy(), rng.normal(0, 1, n)),
        "pose_mixture": (np.full(n, 1.0 / n), wide, sigma, np.empty(3), np.empty((3, 3))),
        "gather_targets": (rng.normal(2, 1, (n, 4, 2)), lm_P, np.array([3, 0, 2])),
        "consider_sighted": (np.full(4, 0.1), np.full(4, 2.0), np.full(4, 50.0),
                             np.array([1, 3, 1]), rng.uniform(0, 0.01, k), z[:, 0], r11, r22,
                             np.array([True, False, True]), True),
        "placement_var": (sigma[0], 0.4, z[:, 0], z[:, 1]),
        "follow_lineage": (rng.integers(0, n, (4, n)), 1, 4, wide, sigma),
    }  # fmt: skip


def _flat(result: object) -> np.ndarray:
    """A kernel's result (an array, a scalar, a tuple of them, or None) as one flat array."""
    if result is None:
        return np.zeros(0)
    parts = result if isinstance(result, tuple) else (result,)
    return np.concatenate([np.ravel(np.asarray(x, float)) for x in parts])


def test_ahead_of_time_kernels_match_the_jit_ones() -> None:
    """The library ``zigloc warm-up`` builds (``make install`` does) computes what numba's JIT
    computes from the same source, in-place updates included."""
    import copy

    import pytest

    from gateway.estimator import aot, kernels

    lib = aot.load()
    if lib is None:
        pytest.skip("no ahead-of-time library built (zigloc warm-up)")
    assert set(aot.SIGNATURES) <= set(dir(lib))
    for name, args in _kernel_inputs(np.random.default_rng(4)).items():
        a_args, j_args = copy.deepcopy(args), copy.deepcopy(args)
        got, want = getattr(lib, name)(*a_args), getattr(kernels, name)(*j_args)
        np.testing.assert_allclose(_flat(got), _flat(want), rtol=1e-12, atol=1e-12, err_msg=name)
        for a, j in zip(a_args, j_args, strict=True):  # in-place results
            if isinstance(a, np.ndarray):
                np.testing.assert_allclose(a, j, rtol=1e-12, atol=1e-12, err_msg=name)


def _range_kernel_inputs(rng: np.random.Generator) -> dict[str, tuple]:
    """Arguments of every range-only kernel (``aot.RANGE_SIGNATURES``): K=3 readings, one in
    log space, of B=2-mode targets in N=12 particles; one mode unused; strided poses."""
    n, k, b = 12, 3, 2
    pose = rng.normal(0, 1, (n, 3))
    wide = rng.normal(0, 1, (n, 6))[:, ::2]  # a strided (n, 3) view
    mu = rng.normal(2, 1, (n, k, b, 2))
    p11, p12, p22 = np.full((n, k, b), 0.05), np.full((n, k, b), 0.002), np.full((n, k, b), 0.04)
    lw = np.full((n, k, b), np.log(0.5))
    lw[:, 0, 1] = -np.inf
    z, var = np.array([2.0, 1.5, np.log(2.5)]), np.array([0.01, 0.02, 0.09])
    space = np.array([0, 0, 1], dtype=np.int64)
    rob = np.array([1.0, 4.0, 0.0, 0.6])  # Student-t, 4 dof; bearing scale held at 0.6 rad
    kb = np.array([-0.4, 0.0, 0.0])  # a bearing-dependent scale on the first reading
    sigma = np.tile(np.diag([0.01, 0.02, 0.005]), (n, 1, 1))
    prec = np.linalg.inv(sigma)
    eps = rng.standard_normal((n, 3))
    lm_mu, lm_P = rng.normal(2, 1, (n, 4, 2)), np.tile(np.diag([0.05, 0.05]), (n, 4, 1, 1))
    ring_mu, ring_P = rng.normal(2, 1, (n, 6, 2)), np.tile(np.diag([0.3, 0.01]), (n, 6, 1, 1))
    ring_lw = np.full((n, 6), -np.log(6))
    targets = (mu, p11, p12, p22, lw, z, var, space, kb)
    return {
        "loglik": (wide, *targets, rob),
        "mean_nis": (pose, *targets, 0.6),
        "log_posterior": (wide, pose, prec, *targets, rob),
        "laplace_sample": (pose, sigma, prec, wide, *targets, rob, 2, eps),
        "update_slots": (pose, lm_mu, lm_P, np.array([0, 2, 3]), z, var, space, kb, rob),
        "update_ring": (pose, ring_mu, ring_P, ring_lw, 2.0, 0.01, 0, -0.4, rob, 9.0),
        "condition_on_range": (pose.copy(), sigma.copy(), wide, 2.0, 0.01, 0, -0.4, rob, 1e-6),
    }


def test_ahead_of_time_range_kernels_match_the_jit_ones() -> None:
    """The range-only kernels are in the library too (``range_<name>``) and compute what
    numba's JIT computes, in-place updates included."""
    import copy

    from gateway.estimator import aot, compiled_range, kernels_range

    lib = aot.load()
    if lib is None:
        pytest.skip("no ahead-of-time library built (zigloc warm-up)")
    assert {aot.RANGE_PREFIX + n for n in aot.RANGE_SIGNATURES} <= set(dir(lib))
    assert compiled_range.loglik is getattr(lib, aot.RANGE_PREFIX + "loglik")
    for name, args in _range_kernel_inputs(np.random.default_rng(5)).items():
        a_args, j_args = copy.deepcopy(args), copy.deepcopy(args)
        got = getattr(lib, aot.RANGE_PREFIX + name)(*a_args)
        want = getattr(kernels_range, name)(*j_args)
        np.testing.assert_allclose(_flat(got), _flat(want), rtol=1e-12, atol=1e-12, err_msg=name)
        for a, j in zip(a_args, j_args, strict=True):  # in-place results
            if isinstance(a, np.ndarray):
                np.testing.assert_allclose(a, j, rtol=1e-12, atol=1e-12, err_msg=name)


def _run_feed(events: list[tuple[float, EstimatorEvent]], merge_backlog: int, chunk: int) -> tuple:
    feed, now = feed_on_a_fake_clock(30)
    feed.merge_backlog = merge_backlog
    feed.newest_first_s = math.inf  # behind, but never deeper: odometry merged exactly
    for k, (arrival, ev) in enumerate(events):
        now[0] = arrival
        feed.put(ev, arrival)
        if k % chunk == chunk - 1:
            feed.process_pending()
    feed.process_pending()
    feed.flush()
    return feed, feed.est.estimate()


def test_merged_odometry_gives_the_same_estimates_as_one_event_per_command() -> None:
    """Behind (big batches), each robot's queued commands become one run: the motion is
    applied exactly as command by command (zero-order hold), so the estimates are equal."""
    events = _events(3, 80)
    one_by_one, want = _run_feed(events, merge_backlog=10**9, chunk=1)
    merged, got = _run_feed(events, merge_backlog=16, chunk=200)
    assert merged.counters["merged_odometry"] > 100
    assert one_by_one.counters["merged_odometry"] == 0
    assert merged.est.counters.odometry == one_by_one.est.counters.odometry == 3 * 79
    assert merged.est.counters.observations == one_by_one.est.counters.observations
    for rid, e in want.items():
        np.testing.assert_allclose(got[rid].mean, e.mean, atol=1e-9)
        np.testing.assert_allclose(got[rid].cov, e.cov, atol=1e-12)


def test_a_long_batch_publishes_its_first_poses_before_its_last_event_is_applied() -> None:
    """A batch of 200 events taken at once (the estimator behind), on a clock that moves 1 ms
    each time it is read: poses go out every ``PUBLISH_EVERY_S`` of work, not once at the end,
    and each frame is estimated once, as in one piece."""
    from gateway.runtime.feed import PUBLISH_EVERY_S

    ticks = [0.0]

    def clock() -> float:
        ticks[0] += 0.001
        return ticks[0]

    at_publish: list[int] = []
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 10**6,
                         lambda p: at_publish.append(feed.counters["processed"]), clock=clock,
                         reorder_window_s=0.3)  # fmt: skip
    feed.merge_backlog = 10**9  # one event per command: a long batch
    events = _events(2, 80)
    for arrival, ev in events:
        feed.put(ev, arrival)
    feed.process_pending()
    assert feed.counters["processed"] == len(events) > 150
    assert len(at_publish) > 3 and at_publish[0] < len(events) / 2, at_publish
    assert PUBLISH_EVERY_S <= 0.01
    assert feed.counters["published"] >= len(at_publish)


def test_a_full_queue_merges_odometry_and_drops_no_observation() -> None:
    """238 events into a queue of 96 with no worker: merged, every one fits (2 adds, 38
    observations, and each robot's commands between two of its observations as one run)."""
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 96, lambda p: None)
    events = _events(2, 100)  # 2 adds, 198 commands, 38 observations
    assert all(feed.put(ev, arrival) for arrival, ev in events)
    c = feed.counters
    assert c["dropped_observations"] == 0 and c["dropped_odometry"] == 0
    assert c["merged_odometry"] > 100 and feed.depth() <= 96
    feed.process_pending()
    assert feed.est.counters.odometry == 2 * 99
    assert feed.est.counters.observations == 2 * 19


def test_groups_stay_apart_until_an_observation_links_them_then_merge() -> None:
    from gateway.estimator.groups import GroupedBackend
    from gateway.estimator.stream import _single_backend

    for name in ("pso-fastslam", "ekf-slam"):
        cfg = FilterConfig(particles=50, independent_groups=True)
        be = GroupedBackend(cfg, lambda c, n=name: _single_backend(n, c))
        be.add_robot(1, 0.0, np.zeros(3), np.diag([1e-4, 1e-4, 1e-4]))
        be.add_robot(2, 0.0, np.array([50.0, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-4]))
        be.update(1, 0.0, [Obs(10, False, 2.0, 0.0)])  # landmark 10 near robot 1
        be.update(2, 0.0, [Obs(20, False, 2.0, 0.0)])  # landmark 20 near robot 2
        assert be.group_sizes() == [1, 1] and be.merges == 0, name
        before = be.robot_estimates([1, 2])
        # Robot 2 sees robot 1's landmark: the groups merge before the observation is fused.
        be.update(2, 0.0, [Obs(10, False, 48.0, np.pi)])
        assert be.group_sizes() == [2] and be.merges == 1, name
        assert set(be.landmarks()) == {10, 20}, name
        after = be.robot_estimates([1, 2])
        for r in (1, 2):
            d = np.linalg.norm(after[r].mean[:2] - before[r].mean[:2])
            assert d < 0.1, (name, r, d)  # consistent observation: both stay put


def test_ekf_merge_stacks_the_states_block_diagonally() -> None:
    from gateway.estimator.ekfslam import EkfSlamBackend
    from gateway.estimator.groups import merge_ekf_states

    cfg = FilterConfig()
    a, b = EkfSlamBackend(cfg), EkfSlamBackend(cfg)
    a.add_robot(1, 0.0, np.zeros(3), np.eye(3) * 0.01)
    a.update(1, 0.0, [Obs(10, False, 2.0, 0.0)])
    b.add_robot(2, 0.0, np.array([5.0, 0.0, 0.0]), np.eye(3) * 0.02)
    b.update(2, 0.0, [Obs(20, False, 1.0, 0.0)])
    xa, Pa, xb, Pb = a.x.copy(), a.P.copy(), b.x.copy(), b.P.copy()
    merge_ekf_states(a, b)
    n = xa.size
    np.testing.assert_array_equal(a.x, np.concatenate([xa, xb]))
    np.testing.assert_array_equal(a.P[:n, :n], Pa)
    np.testing.assert_array_equal(a.P[n:, n:], Pb)
    assert not a.P[:n, n:].any()
    assert a.robot_index == {1: 0, 2: n} and a.lm_index[20] == n + b.lm_index[20]
    np.testing.assert_allclose(a.robot_estimate(2, 0.0).mean, b.robot_estimate(2, 0.0).mean)


def test_a_command_run_is_released_in_time_order_with_the_events_between_its_commands() -> None:
    """A run whose commands straddle another event is split there: its commands before the
    event in one piece, the event, then the rest (the reorder buffer splits the run)."""
    from gateway.estimator.reorder import ReorderBuffer
    from gateway.estimator.stream import CommandRun, Released, _parts, _priority, _split

    buf: ReorderBuffer[Released] = ReorderBuffer(2.0, _priority, _split, _parts)
    run = CommandRun(0.0, 1, ((0.0, 0.1, 0.0), (0.5, 0.2, 0.0), (1.5, 0.3, 0.0)))
    released = []
    for event in (run, Observations(1.0, 1, ()), Odometry(3.0, 2, 0.0, 0.0)):
        released += buf.push(event) or []
    released += buf.flush()

    def pieces(e: Released) -> tuple[str, tuple[float, ...]]:
        if isinstance(e, CommandRun):
            return "run", tuple(c[0] for c in e.commands[e.start : e.end()])
        return type(e).__name__, (e.t,)

    assert [pieces(e) for e in released] == [
        ("run", (0.0, 0.5)), ("Observations", (1.0,)), ("run", (1.5,)), ("Odometry", (3.0,)),
    ]  # fmt: skip
    assert buf.oldest_held_time() == float("inf")


def test_the_estimator_runs_without_numba_when_the_library_is_built() -> None:
    """With the ahead-of-time library, importing the estimator and running a filter step,
    range-only readings included, imports neither numba nor LLVM."""
    import subprocess
    import sys

    from gateway.estimator import compiled

    if compiled.SOURCE != "aot":
        pytest.skip("no ahead-of-time library built here (zigloc warm-up)")
    code = (
        "import sys\n"
        "from gateway.estimator.stream import StreamingEstimator\n"
        "from gateway.estimator.fastslam import warm_up\n"
        "import gateway.estimator.fastslam_range, gateway.estimator.range_map\n"
        "warm_up(ranges=True)\n"
        "StreamingEstimator().add_robot(1, 0.0, (0.0, 0.0, 0.0))\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_clock_releases_a_held_event_its_window_after_its_due_time() -> None:
    """``ReorderBuffer.advance``: with no later event, the clock releases an event once it is
    the window past the event's due time, not before; it never moves the horizon back, and an
    event due before the clock's horizon is released at once (the stream counts it late)."""
    buf: ReorderBuffer[Odometry] = ReorderBuffer(0.3, lambda e: 0)
    first = Odometry(1.0, 1, 0.1, 0.0)
    assert buf.push(first, 1.0) == [] and buf.next_release() == pytest.approx(1.3)
    assert buf.advance(1.25) == []
    assert buf.advance(1.3) == [first] and buf.next_release() == math.inf
    assert buf.push(Odometry(1.2, 2, 0.1, 0.0), 1.31) == []  # due 1.2: after what was released
    assert buf.advance(1.0) == []  # a clock behind the horizon changes nothing
    late = Odometry(0.9, 3, 0.1, 0.0)
    assert buf.push(late, 1.32) == [late]
    # The window in gateway seconds as well as in event seconds (replays at clock_scale):
    for scale in (0.5, 1.0, 8.0):
        at = ReleaseClock.wall(5.0, scale, 0.3)
        assert ReleaseClock.horizon(at, scale, 0.3) == pytest.approx(5.0)
        assert at >= 0.3 + (5.0 - 0.3) / scale - 1e-12  # never under the window in wall s


def test_the_last_frames_of_a_world_are_published_a_window_after_they_were_sent(rig) -> None:
    """Through the fake coordinator and the daemon: when every robot falls silent (the world
    ends), its last frame still leaves the reorder buffer its window after it was sent, and
    a WATCH client gets the pose of its newest sample; no later frame pushes it out. Before
    the buffer had a clock, those frames stayed held until a later frame arrived: never."""
    seconds, robots = 4.0, 6
    world = parse_world(f"areas:{robots}", duration=seconds)
    last: dict[int, tuple[float, float]] = {}  # robot -> (newest data time, its frame's send)
    for p in world.packets:
        m = p.message
        times = [m.t + s.dt for s in m.samples] if hasattr(m, "samples") else [m.t]
        if (
            type(m).__name__ in ("Odometry", "Observations")
            and max(times) >= last.get(p.robot, (-1.0, 0.0))[0]
        ):
            last[p.robot] = (max(times), p.t)
    cfg = rig.tmp / "z.toml"
    cfg.write_text(
        '[estimator]\nprofile = "generic"\nreorder_window_s = 0.3\n'
        "[estimator.filter]\nparticles = 20\n[state]\njournal = false\n"
    )
    rig.start_fake("--world", f"areas:{robots}", "--duration", str(seconds))
    rig.start_daemon(config=cfg)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(rig.sock))
    s.sendall(b'{"class": "WATCH", "rate": 1000}\n')
    s.settimeout(0.2)
    poses: list[tuple[float, int, float]] = []  # (arrival monotonic s, robot, robot_time)
    buf = b""
    wait_for(lambda: control(rig.ctl, "truth")["t"] is not None, 60, "world start")
    offset = time.monotonic() - control(rig.ctl, "truth")["t"]  # monotonic - world time
    end = time.monotonic() + seconds + 3.0
    while time.monotonic() < end:
        with contextlib.suppress(TimeoutError):
            buf += s.recv(1 << 16)
        *lines, buf = buf.split(b"\n")
        now = time.monotonic()
        for line in lines:
            o = json.loads(line)
            if o.get("class") == "POSE" and o.get("robot_time") is not None:
                poses.append((now, o["robot"], o["robot_time"]))
    s.close()
    assert control(rig.ctl, "stats")["finished"]
    for r, (t_last, sent) in last.items():
        got = [a for a, rid, rt in poses if rid == r and abs(rt - t_last) < 0.002]
        assert got, f"robot {r}: no pose of its last sample ({t_last:.3f} s) came out"
        # sent at world time ``sent``: the window (0.3 s) and the slack of a loaded machine
        assert got[0] - offset - sent <= 0.3 + 0.5, (r, got[0] - offset - sent)


def test_a_full_odometry_batch_is_sent_with_the_sample_that_filled_it() -> None:
    """The fake's worlds: a message of ``ODOM_BATCH`` samples goes out at its newest sample's
    time, in time order with every other packet (the fake sends packets in list order, the
    bench measures from their times). It went out with the next sample instead, a sample
    period after the time it carried: at 10 Hz, 100 ms late, and the robot's clock offset
    learned from it 100 ms too large until its first observation."""
    from gateway.worlds.robots import ODOM_BATCH

    packets = parse_world("areas:40", duration=6.0).packets
    times = [p.t for p in packets if p.t < 5.0]  # the world's end flushes what is pending
    assert times == sorted(times), "packets out of time order"
    full = [p for p in packets if len(getattr(p.message, "samples", ())) == ODOM_BATCH]
    assert len(full) > 100
    for p in full:
        newest = p.message.t + p.message.samples[-1].dt
        assert abs(p.t - newest) < 0.002, (p.robot, p.t, newest)


def test_unread_counts_the_bytes_waiting_on_the_port_and_none_once_it_closed() -> None:
    """``RadioClient.unread`` (the reorder clock's word comes only when it is 0) on a real
    socket: bytes sent while the transport does not read are counted; none once closed."""
    import asyncio

    from gateway.radio.base import RadioClient

    class Sink(RadioClient):
        def _received(self, data: bytes) -> None:
            pass

    async def go() -> tuple[int | None, int | None, int | None]:
        a, b = socket.socketpair()
        client = Sink()
        transport, _ = await asyncio.get_running_loop().create_unix_connection(
            lambda: client, sock=a
        )
        idle = client.unread()
        transport.pause_reading()
        b.sendall(b"\xfe\x03\x45\xc0\x00\x00\x86")
        await asyncio.sleep(0.05)
        waiting = client.unread()
        transport.close()
        await asyncio.sleep(0.01)
        b.close()
        return idle, waiting, client.unread()

    assert asyncio.run(go()) == (0, 7, 0)


def _started_feed() -> EstimatorFeed:
    """A PSO-FastSLAM feed (0.3 s window, 20 particles) whose worker has loaded its kernels."""
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 10**4, lambda p: None,
                         reorder_window_s=0.3)  # fmt: skip
    feed.start()
    wait_for(lambda: feed.ready, 120, "kernels loaded")
    return feed


def test_frames_put_while_the_clock_runs_wake_the_worker_once_per_gathering() -> None:
    """With the reorder clock running (the loop says up to when the radio is read), a put does
    not wake the worker: the loop's word does, once the oldest queued frame has waited
    ``GATHER_S``. 41 frames put 1 ms apart, the word after each: a few wake-ups, not one per
    frame; every frame is applied."""
    from gateway.runtime.feed import GATHER_S

    feed = _started_feed()
    taken: list[int] = []
    process = feed._process
    feed._process = lambda batch, *a: (taken.append(len(batch)), process(batch, *a))[1]
    try:
        feed.release.read_through(time.monotonic())  # a read said it: the clock runs
        t0 = time.monotonic()
        events = [AddRobot(t0, 1, (0.0, 0.0, 0.0))]  # frames timed as they arrive
        events += [Odometry(t0 + 0.001 * k, 1, 0.1, 0.0) for k in range(1, 41)]
        for ev in events:
            feed.put(ev, time.monotonic())
            feed.release.read_through(time.monotonic())
            time.sleep(0.001)
        span = time.monotonic() - t0
        wait_for(lambda: feed.counters["processed"] == len(events), 10, "every frame applied")
    finally:
        feed.stop()
    assert sum(taken) == len(events)
    assert len(taken) <= span / GATHER_S + 3, (len(taken), span, taken)


def test_the_read_through_tick_sleeps_while_nothing_is_held_or_queued() -> None:
    """The loop's tick (``read_through_loop``) says the word only when the clock needs it: no
    word while the feed holds and queues nothing (it used to say one every 10 ms); a queued
    frame gets one at its gathering deadline, its release one its window later, then none."""
    import asyncio

    from gateway.config import DaemonConfig
    from gateway.core.bus import StateBus
    from gateway.runtime.feed import GATHER_S
    from gateway.runtime.link import READ_TICK_S, RadioLink, read_through_loop

    feed = _started_feed()
    words: list[float] = []

    def word(now: float) -> None:
        words.append(now)
        feed.release.read_through(now)

    async def go() -> tuple[int, float]:
        link = RadioLink(DaemonConfig(), None, StateBus(), lambda b: None, lambda s: None)
        link.read_through = word
        link.next_word = lambda now: feed.release.next_word(now, READ_TICK_S)
        feed.release.on_queued = link.word_wanted
        wait_for(lambda: feed.release.idle, 30, "the worker waiting")  # (busy: ticks run)
        tick = asyncio.create_task(read_through_loop(link))
        await asyncio.sleep(0.3)
        idle = len(words)
        feed.release.read_through(time.monotonic())  # a read said it: the clock runs
        t0 = time.monotonic()
        feed.put(AddRobot(t0, 1, (0.0, 0.0, 0.0)), t0)  # frames timed as they arrive
        feed.put(Odometry(t0, 1, 0.1, 0.0), t0)
        await asyncio.sleep(1.0)
        tick.cancel()
        return idle, t0

    try:
        idle, t0 = asyncio.run(go())
        published = feed.counters["published"]
    finally:
        feed.stop()
    after = [w - t0 for w in words]
    assert idle == 0, f"{idle} words said in 0.3 s with nothing held or queued"
    assert after and GATHER_S - 0.002 <= after[0] <= 0.2, after
    assert 0.3 <= after[-1] <= 0.7, after  # the release: the window after the frame
    assert len(after) <= 20, after  # not one every 10 ms for the second
    assert published >= 1
