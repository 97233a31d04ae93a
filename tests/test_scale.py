"""Issue 23: the estimator feed starts without waiting for its kernels, and reports the pose
latency's parts (reorder hold, frame -> estimate, estimate -> published) separately."""

from __future__ import annotations

from gateway.core.pipeline import FeedEvent
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.runtime.feed import EstimatorFeed
from tests.conftest import wait_for


def _events(robots: int, steps: int, dt: float = 0.1) -> list[tuple[float, FeedEvent]]:
    """(arrival offset, event): robots at x = robot, odometry every ``dt``, one landmark
    sighting every 5th step."""
    out = [(0.0, FeedEvent("add", r, 0.0, 0.0, pose=(float(r), 0.0, 0.0))) for r in range(robots)]
    for k in range(1, steps):
        t = k * dt
        for r in range(robots):
            out.append((t, FeedEvent("odometry", r, t, t, v=0.1, w=0.0)))
            if k % 5 == 0:
                out.append((t, FeedEvent("observe", r, t, t, obs=(Obs(7, False, 3.0, 0.2),))))
    return out


def test_events_queued_while_the_kernels_load_are_processed_once_ready() -> None:
    published: list[dict] = []
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 10**6, published.extend)
    assert feed.phase == "compiling" and feed.current_poses() == [] and feed.landmark_map() == []
    for _, ev in _events(2, 20):
        assert feed.put(ev)
    ready: list[str] = []
    feed.on_ready = lambda: ready.append(feed.phase)
    feed.start()
    try:
        wait_for(lambda: feed.ready and feed.depth() == 0 and feed.counters["processed"] > 0, 60)
        wait_for(lambda: feed.counters["processed"] == len(_events(2, 20)), 30)
    finally:
        feed.stop()
    assert ready == ["compiling"]  # on_ready ran before the first event, still compiling
    assert {p["robot"] for p in published} == {0, 1}
    assert feed.est.counters.observations == 2 * 3


def test_latency_parts_reorder_hold_estimate_and_published_are_separate() -> None:
    """A fake clock: frames arrive every 0.1 s with a 0.3 s reorder window and 5 Hz
    publishing. The hold is the window (a frame waits for the frame 0.3 s later), the
    estimate follows its release at once (the clock does not move while processing), and
    publishing waits at most the 0.2 s gap."""
    now = [0.0]
    feed = EstimatorFeed(
        FilterConfig(particles=20, reorder_window_s=0.3),
        "pso-fastslam",
        10**6,
        lambda p: None,
        publish_hz=5.0,
        clock=lambda: now[0],
    )
    for arrival, ev in _events(3, 60):
        now[0] = arrival
        feed.put(ev)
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
