"""Issue 23: an odometry message's samples are one event (a run) from the pipeline through the
reorder buffer into the estimator, with the estimates of one event per sample; and an event
stamped after it arrived is held the reorder window from its arrival."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import AddRobot, Observations, Odometry, OdometryRun
from gateway.estimator.reorder import ReorderBuffer
from gateway.estimator.stream import StreamingEstimator
from tests.conftest import feed_on_a_fake_clock

Message = tuple[float, int, object]  # (arrival s, robot, run of commands or observations)


def _messages(robots: int, seconds: float, seed: int = 1) -> list[Message]:
    """Robots at their own clock phases: odometry at 10 Hz sent 10 samples a message (the
    command changing every sample), landmark sightings every second (the pending samples sent
    first), each message arriving 0-60 ms after it was sent (so arrivals interleave robots)."""
    rng = np.random.default_rng(seed)
    out: list[Message] = []
    for r in range(1, robots + 1):
        phase, pending = float(rng.uniform(0, 0.1)), []
        for k in range(int(seconds * 10)):
            t = phase + 0.1 * k
            pending.append((t, 0.2 + 0.1 * rng.random(), float(rng.uniform(-0.3, 0.3))))
            if len(pending) == 10 or k % 10 == 5:
                out.append((t + rng.uniform(0, 0.06), r, tuple(pending)))
                pending = []
            if k % 10 == 5:
                obs = (Obs(7, False, 3.0 + 0.1 * r, 0.3), Obs(8, False, 4.0, -0.5))
                out.append((t + rng.uniform(0, 0.06), r, Observations(t, r, obs)))
    return sorted(out, key=lambda m: m[0])


def _estimates(est: StreamingEstimator) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    est.flush()
    return {r: (e.mean, e.cov) for r, e in est.estimate().items()}


@pytest.mark.parametrize(
    ("name", "delay"), [("pso-fastslam", 0.0), ("pso-fastslam", 0.2), ("ekf-slam", 0.0)]
)
def test_a_run_gives_the_estimates_of_its_commands_one_by_one(name: str, delay: float) -> None:
    """The same messages, each message's samples as one run or as one command each, with a
    0.3 s reorder window and interleaved arrivals: bit-identical estimates and counters."""
    cfg = FilterConfig(particles=40, seed=3)
    motion = cfg.motion.model_copy(update={"command_delay_s": delay})
    cfg = cfg.model_copy(update={"motion": motion})
    runs, singles = (StreamingEstimator(cfg, name, reorder_window_s=0.3) for _ in range(2))
    for est in (runs, singles):
        for r in (1, 2, 3):
            est.add_robot(r, 0.0, (float(r), 0.0, 0.0))
    messages = _messages(3, 12.0)
    for arrival, r, m in messages:
        if isinstance(m, Observations):
            runs.push(m, arrival)
            singles.push(m, arrival)
            continue
        runs.push(OdometryRun(r, m), arrival)
        for t, v, w in m:
            singles.push(Odometry(t, r, v, w), arrival)
        # released at the same moments: a run moves the horizon as its commands one by one do
        assert runs.oldest_held_time() == singles.oldest_held_time()
        assert runs.counters == singles.counters
    got, want = _estimates(runs), _estimates(singles)
    assert set(got) == set(want) == {1, 2, 3}
    for r in want:
        np.testing.assert_array_equal(got[r][0], want[r][0])
        np.testing.assert_array_equal(got[r][1], want[r][1])
    assert runs.counters == singles.counters
    commands = sum(len(m) for _, _, m in messages if isinstance(m, tuple))
    assert runs.counters.odometry == commands > 300 and runs.counters.late == 0


def _in_order(t: float, robot: int) -> Odometry:
    return Odometry(t, robot, 0.0, 0.0)


def test_an_event_stamped_after_its_arrival_is_held_the_window_from_its_arrival() -> None:
    """Robot 2's clock offset puts its event 0.5 s after its arrival: it is released 0.3 s
    after it arrived (not 0.8 s), and it does not release robot 1's events early."""
    buf: ReorderBuffer[Odometry] = ReorderBuffer(0.3, lambda e: 0)
    assert buf.push(_in_order(10.0, 1), 10.0) == []
    assert buf.push(_in_order(10.5, 2), 10.05) == []  # stamped 0.45 s after its arrival
    assert buf.push(_in_order(10.1, 1), 10.1) == []  # the future stamp moved no horizon
    released = buf.push(_in_order(10.36, 1), 10.36)
    assert [(e.robot, e.t) for e in released] == [(1, 10.0), (2, 10.5)]  # due 10.0, 10.05
    assert buf.oldest_held_time() == 10.1
    assert buf.push(_in_order(10.3, 3), None) == []  # no arrival given: due at its own time
    released = buf.push(_in_order(10.65, 1), 10.65)
    assert [(e.robot, e.t) for e in released] == [(1, 10.1), (3, 10.3)]


def test_a_robot_whose_clock_offset_is_too_large_is_held_the_window_not_longer() -> None:
    """Through the feed on a fake clock: robots 1 and 2 send a frame every 0.1 s, robot 3 one
    a second, stamped 0.5 s after it arrives (its offset learned from a delayed first message,
    as when a fleet's hellos queue on a saturated UART). Every frame waits the 0.3 s window in
    the reorder buffer, give or take a frame: robot 3's are not held until the others' stamps
    pass theirs (0.8 s), and robot 1's and 2's are not released early by robot 3's stamps."""
    feed, now = feed_on_a_fake_clock(20)
    for r in (1, 2, 3):
        feed.put(AddRobot(0.0, r, (float(r), 0.0, 0.0)), 0.0)
    for k in range(1, 80):
        for r in (1, 2, 3):
            if r == 3 and k % 10:
                continue
            arrival = 0.1 * k + 0.01 * r
            now[0] = arrival
            feed.put(Odometry(arrival + (0.5 if r == 3 else 0.0), r, 0.1, 0.0), arrival)
            feed.process_pending()
    held = np.asarray(feed.counters.parts_ms["reorder_hold"])[3:]  # after the 3 hellos
    assert held.size > 150
    assert held.min() >= 290.0 and held.max() <= 410.0, (held.min(), held.max())


def test_a_robot_stamped_ahead_keeps_its_order_with_a_command_delay() -> None:
    """Robot 1's stamps are 0.5 s ahead of its arrivals and its commands apply 0.2 s late (the
    MRCLAM profile's delay): its sightings, sent just after its commands, are still released
    after them (one lead for every kind of event), so no command is late."""
    cfg = FilterConfig()
    cfg = cfg.model_copy(update={"motion": cfg.motion.model_copy(update={"command_delay_s": 0.2})})
    est = StreamingEstimator(cfg, "ekf-slam", reorder_window_s=0.3)
    est.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    for s in range(8):
        cmds = tuple((s + 0.1 * k, 0.2, 0.1) for k in range(10))
        est.push(OdometryRun(1, cmds), s + 0.9 - 0.5)
        est.push(Observations(s + 0.95, 1, (Obs(7, False, 3.0, 0.2),)), s + 0.95 - 0.5)
    est.flush()
    assert est.counters.late == 0 and est.counters.odometry == 80
    assert est.counters.observations == 8


LANDMARKS = {7: (4.0, 3.0), 8: (6.0, -2.0), 9: (10.0, 2.0), 10: (2.0, -3.0)}


def _surveyed_world(robots: int, seconds: float, seed: int = 0) -> tuple[list, dict]:
    """(arrival, event) of robots driving past ``LANDMARKS`` (start poses given): odometry at
    10 Hz (0.01 noise), range/bearing sightings of the landmarks within 8 m every 0.5 s (5 cm,
    0.02 rad noise), each arriving at its own time; and each robot's true end position (m)."""
    rng = np.random.default_rng(seed)
    out: list[tuple[float, object]] = []
    truth = {}
    for r in range(1, robots + 1):
        x, y, th, v, w = 0.0, r - 1.5, 0.0, 0.3, 0.0
        out.append((0.0, AddRobot(0.0, r, (x, y, th))))
        for k in range(1, int(seconds * 10)):
            t = 0.1 * k
            x, y, th = x + 0.03 * np.cos(th), y + 0.03 * np.sin(th), th + 0.1 * w
            w = 0.15 * np.sin(0.3 * t + r)
            out.append((t, Odometry(t, r, v + rng.normal(0, 0.01), w + rng.normal(0, 0.01))))
            if k % 5:
                continue
            obs = []
            for lid, (lx, ly) in LANDMARKS.items():
                d, b = np.hypot(lx - x, ly - y), np.arctan2(ly - y, lx - x) - th
                b = (b + rng.normal(0, 0.02) + np.pi) % (2 * np.pi) - np.pi
                if d < 8:
                    obs.append(Obs(lid, False, d + rng.normal(0, 0.05), float(b)))
            out.append((t, Observations(t, r, tuple(obs))))
        truth[r] = np.array([x, y])
    return sorted(out, key=lambda q: q[0]), truth


def _behind_feed(queue: int, events: list, newest_first_s: float):
    """A feed (PSO-FastSLAM x 50, the surveyed landmarks) given every event at once and run
    half a second after the last arrived: a backlog as long as the world."""
    from gateway.runtime.feed import EstimatorFeed

    now = [0.0]
    feed = EstimatorFeed(FilterConfig(particles=50, seed=2), "pso-fastslam", queue,
                         lambda p: None, clock=lambda: now[0], reorder_window_s=0.3)  # fmt: skip
    feed.est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in LANDMARKS.items()})
    feed.newest_first_s = newest_first_s
    for arrival, ev in events:
        now[0] = arrival
        assert feed.put(ev, arrival)
    now[0] += 0.5
    feed.process_pending()
    feed.flush()
    return feed


def test_a_backlog_deeper_than_the_late_tolerance_applies_newest_first_and_loses_nothing() -> None:
    """14 s of three robots queued at once (nearly three times the 5 s late tolerance), newest
    observations first (the feed's ``newest_first_s``; off by default, a full queue does it):
    each robot's odometry is merged across its observations; per span of at most 0.8 x the
    tolerance its newest sighting is applied at its time and the older ones after it, late
    and aged. Every sighting and command is applied (none too late), in a third of the events
    that merging consecutive odometry alone leaves, and every robot ends near the truth."""
    events, truth = _surveyed_world(3, 14.0)
    sightings = sum(isinstance(ev, Observations) for _, ev in events)
    exact = _behind_feed(10**6, events, math.inf)  # behind, not deeper: consecutive merged
    feed = _behind_feed(10**6, events, 1.0)
    c, ec = feed.counters, feed.est.counters
    assert c["dropped_observations"] == c["dropped_odometry"] == 0
    assert ec.observations == sightings == exact.est.counters.observations
    assert ec.odometry == exact.est.counters.odometry == 3 * 139 and ec.late == 0
    # one sighting per robot and span applied at its time, the others late: 3 spans each
    assert c["newest_first"] == ec.late_applied == sightings - 3 * 3
    assert exact.counters["newest_first"] == exact.est.counters.late_applied == 0
    assert c["processed"] * 1.5 < exact.counters["processed"]
    for r, xy in truth.items():
        assert np.hypot(*(feed.est.estimate()[r].mean[:2] - xy)) < 0.3, r


def test_a_full_queue_merges_odometry_across_observations_before_dropping_one() -> None:
    """The same 14 s into a queue of 128 events with no worker: merging each robot's
    consecutive odometry leaves 81 sightings and a run between each two (more than the
    queue); merged across its sightings it fits, and none is dropped."""
    events, _ = _surveyed_world(3, 14.0)
    feed = _behind_feed(128, events, math.inf)
    c, ec = feed.counters, feed.est.counters
    assert c["dropped_observations"] == c["dropped_odometry"] == 0 and c["max_queue_depth"] <= 128
    assert c["newest_first"] > 40 and ec.late == 0 and ec.late_applied == c["newest_first"]
    assert ec.observations == sum(isinstance(ev, Observations) for _, ev in events)
    assert ec.odometry == 3 * 139


def test_newest_first_keeps_commands_in_order_and_what_must_keep_its_place_in_it() -> None:
    """``backlog.newest_first`` on one robot's queue: its commands keep their order, cut into
    one run per span (at most ``tolerance`` s back from its newest sighting), each followed by
    the span's sightings newest first; a hello and a sighting of another robot stay where they
    were and end the robot's segment, and a command after a radio loss starts a new one; a
    sighting taken during a message's commands cuts its run there."""
    from gateway.runtime.backlog import newest_first

    def odo(t0: float, after_loss: bool = False) -> tuple[OdometryRun, float]:
        return OdometryRun(1, tuple((t0 + 0.1 * k, 0.2, 0.0) for k in range(10)), after_loss), t0

    def sight(t: float, subject: int = 7, robot: bool = False) -> tuple[Observations, float]:
        return Observations(t, 1, (Obs(subject, robot, 2.0, 0.1),)), t

    queue = [odo(0.0), sight(0.95), odo(1.0), sight(1.5), odo(2.0), sight(2.95), odo(3.0)]
    queue += [sight(3.5, 2, robot=True), odo(4.0), sight(4.5), (AddRobot(5.0, 1, None), 5.0)]
    queue += [odo(5.0, after_loss=True), sight(5.95), odo(6.0), sight(6.5)]
    out, merged = newest_first(queue, tolerance=1.0)
    kinds = [
        ("run", ev.commands[0][0], ev.t, ev.after_loss)
        if isinstance(ev, OdometryRun)
        else (type(ev).__name__, ev.t)
        for ev, _ in out
    ]
    a = pytest.approx
    assert kinds == [
        # spans [0.95, 1.5] and [2.95] (1.5 is more than 1 s before 2.95), oldest first
        ("run", 0.0, a(1.5), False), ("Observations", 1.5), ("Observations", 0.95),
        ("run", a(1.6), a(2.9), False), ("Observations", 2.95),
        ("run", 3.0, a(3.9), False),
        ("Observations", 3.5),  # a sighting of robot 2: in its place, the segment ends
        ("run", 4.0, a(4.5), False), ("Observations", 4.5), ("run", a(4.6), a(4.9), False),
        ("AddRobot", 5.0),
        ("run", 5.0, a(6.5), True), ("Observations", 6.5), ("Observations", 5.95),
        ("run", a(6.6), a(6.9), False),
    ]  # fmt: skip
    cmds = [c for ev, _ in out if isinstance(ev, OdometryRun) for c in ev.commands]
    assert cmds == [c for ev, _ in queue if isinstance(ev, OdometryRun) for c in ev.commands]
    assert merged == 4 - 3  # the first segment's; the 4.0 s run is cut at its sighting
