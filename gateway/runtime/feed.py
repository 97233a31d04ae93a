"""The estimator feed: robot messages -> estimator events, run on a worker thread.

The serial loop never waits for the estimator: events go into a bounded queue.

When the estimator falls behind (a batch of more than ``MERGE_BACKLOG`` queued events, or a
full queue), each robot's consecutive queued odometry commands are merged into one event
(:class:`OdometryRun`): under the zero-order hold the commands are applied exactly as before,
one prediction segment each, only the per-event work is saved (``merged_odometry`` counts the
odometry events merged into an earlier one; an odometry message's samples arrive as one run).
A queue still full after that has its newest observations first (``gateway.runtime.backlog``):
each robot's odometry merged across its observations too, the older ones applied late within
the late tolerance (``newest_first`` counts them). Only when the queue is full of what cannot
be merged is anything dropped: the oldest *observation* first (losing a correction only loses
information, the filter stays consistent), then the new event. Drops are counted by kind;
``depth`` and ``backlog_s`` (the oldest queued event's age) say how far behind the estimator
is.

The worker publishes poses (at most ``publish_hz`` per robot) through a callback, and measures
frame-arrival -> pose-published latency.

The reorder buffer's clock: the event loop tells the feed up to when the radio's input is read
(``ReleaseClock.read_through``); the worker releases by that clock what the reorder window
held, so a frame leaves the buffer its window after its due time even when no later frame
arrives to push the buffer's horizon past it (with no clock, only later frames release it).
With a clock and a window, the event loop also decides when the worker wakes: a put does not
wake it (a frame is held the window anyway); the loop's word does, once the clock releases
something or the oldest queued event has waited ``GATHER_S`` (one wake-up for the
frames of that time, not one per frame: fewer GIL hand-offs between the loop and the worker).

Start-up: the estimator (numpy, numba's compiled kernels, LLVM) is built on first use of
:attr:`EstimatorFeed.est`. The daemon lets its worker thread do that (``start``): the worker
imports and loads the kernels (``phase`` ``compiling``; seconds from numba's on-disk cache, a
minute on a board whose cache is empty), then ``ready``; meanwhile the event loop answers
clients and ``put`` queues events, which are processed once the kernels are loaded.
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from gateway.api.schema import landmark_object, no_fix_pose_object, pose_object
from gateway.core.counters import Counters, Histogram
from gateway.estimator.base import EstimatorError
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import EstimatorEvent, Observations, Odometry, OdometryRun, Ranges
from gateway.runtime.backlog import Queued, merge_odometry, newest_first, placed_late

if TYPE_CHECKING:
    from gateway.estimator.stream import StreamingEstimator

log = structlog.get_logger("zigloc.estimator")

LATENCY_SAMPLES = 20000
MERGE_BACKLOG = 256  # a batch longer than this (events) has its odometry merged
# A batch whose oldest event waited longer than this (s) has its newest observations first
# (``backlog.newest_first``). Off: measured, it costs more CPU than it saves and loses
# accuracy (README, "Graceful overload"); only a full queue does so, before dropping anything.
NEWEST_FIRST_BACKLOG_S = math.inf
# Spans of observations reach back this fraction of the late tolerance: room for a robot
# moved ahead of its run by another robot's sighting of it.
NEWEST_FIRST_REACH = 0.8
PUBLISH_EVERY_S = 0.005  # a batch's poses go out after at most this much work (s) each
# The clock wakes the worker this long (s) after a release is due: the loop's word then takes
# the frames queued meanwhile with it (one wake-up, not two). Longer gathers more per wake-up,
# up to this much later. With a wake-up per put (fifth session): 4 ms +20 % CPU over no
# clock, 15 ms +10 %. With the loop's word waking the worker: 15 ms and 10 ms cost the same CPU
# within this machine's noise, 10 ms keeps the p99 beyond the hold at 27-42 ms (15 ms: 35-123).
CLOCK_WAKE_GRAIN_S = 0.010
# With the clock, a queued event waits at most this long (s, wall) for the worker to take it:
# well inside the window, so only a frame that is late already (released when pushed) waits.
GATHER_S = CLOCK_WAKE_GRAIN_S


FEED_COUNTERS = (
    "snapshot_rejected",
    "queued",
    "processed",
    "dropped_observations",
    "dropped_odometry",
    "merged_odometry",
    "newest_first",
    "rejected",
    "max_queue_depth",
    "published",
)


def drained(feed: dict[str, Any]) -> bool:
    """From the feed's counters (STATUS ``counters.feed``): the queue is empty and every event
    queued was applied, merged into an earlier odometry run, or dropped."""
    gone = feed["merged_odometry"] + feed["dropped_observations"] + feed["dropped_odometry"]
    return feed["depth"] == 0 and feed["processed"] + gone >= feed["queued"]


LATENCY_PARTS = ("reorder_hold", "frame_to_estimate", "estimate_to_published")


class FeedCounters(Counters):
    """The feed's counters, and the last ``LATENCY_SAMPLES`` latencies (ms) of each part.

    A robot frame's way to a published pose, in gateway wall time:

    * ``reorder_hold``: from the frame's arrival until a later frame released it from the
      reorder buffer (``reorder_window_s``, by design);
    * ``frame_to_estimate``: from that release (the releasing frame's arrival) until the
      estimator had applied it: queueing behind other events, and the estimator's work;
    * ``estimate_to_published``: from that estimate until the robot's pose went out (the
      ``publish_hz`` rate limit holds a robot's next pose back).

    ``latency_ms`` is the whole way (arrival -> published) of each robot's newest frame.
    """

    def __init__(self) -> None:
        super().__init__(FEED_COUNTERS)
        self.latency_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.latency_hist = Histogram()  # seconds, for the metrics endpoint
        self.parts_ms = {k: deque(maxlen=LATENCY_SAMPLES) for k in LATENCY_PARTS}
        self.parts_hist = {k: Histogram() for k in LATENCY_PARTS}

    def observe(self, part: str, seconds: float) -> None:
        self.parts_ms[part].append(seconds * 1000.0)
        self.parts_hist[part].observe(seconds)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self)
        if self.latency_ms:
            lat = np.asarray(self.latency_ms)
            out["latency_p50_ms"] = round(float(np.percentile(lat, 50)), 3)
            out["latency_p99_ms"] = round(float(np.percentile(lat, 99)), 3)
        return out

    def latency_json(self) -> dict[str, dict[str, float | int]]:
        """Each part's and the whole way's p50/p99 (ms) over the last samples; 0 ms while
        there are none (``samples`` 0)."""
        out = {}
        for name, samples in (*self.parts_ms.items(), ("frame_to_published", self.latency_ms)):
            lat = np.asarray(samples) if samples else np.zeros(1)
            out[name] = {
                "samples": len(samples),
                "p50_ms": round(float(np.percentile(lat, 50)), 3),
                "p99_ms": round(float(np.percentile(lat, 99)), 3),
            }
        return out


class BufferedFrames:
    """Frames in the estimator's reorder buffer, until the estimator has applied them: a heap
    of (due time of the frame's newest event as the estimator holds it, arrival, robot)."""

    def __init__(self) -> None:
        self.heap: list[tuple[float, float, int]] = []

    def add(self, due: float, arrival: float, robot: int) -> None:
        heapq.heappush(self.heap, (due, arrival, robot))

    def release(
        self,
        oldest_held: float,
        trigger: float,
        out: list[tuple[int, float, float]],
        clock: tuple[float, float] | None = None,
    ) -> None:
        """Append (robot, arrival, end of its hold) for every frame due before ``oldest_held``
        (the estimator has applied it). ``trigger``, the arrival of the frame whose event
        released it, ends its reorder hold; released by the clock (``clock``: the window s, the
        clock scale), the hold ends at the frame's deadline if ``trigger`` (the clock's word)
        is later: the worker was behind, and that wait is frame -> estimate."""
        heap = self.heap
        while heap and heap[0][0] < oldest_held:
            due, arrival, rid = heapq.heappop(heap)
            end = (
                trigger
                if clock is None
                else min(trigger, ReleaseClock.wall(due + clock[0], clock[1], clock[0]))
            )
            out.append((rid, arrival, end))


class ReleaseClock:
    """The reorder buffer's clock on the worker: ``through`` (gateway monotonic s, set by the
    event loop) is a time before which every frame that reached the gateway was put; the
    worker releases what the window held until then (``StreamingEstimator.flush(now)``).

    The window (s) is kept in event seconds and in gateway seconds both: a replay at
    ``clock_scale`` > 1 (fleet s per gateway s) shrinks the window's wall time, while the
    gateway's own jitter is in wall seconds."""

    def __init__(self, cv: threading.Condition, window_s: float = 0.0) -> None:
        self.cv = cv  # the worker waits on it
        self.through = -math.inf  # gateway s (event loop); -inf: no clock, frames release
        self.used = -math.inf  # gateway s: the newest ``through`` the worker released by
        self.due_at = math.inf  # gateway s: when the clock releases the oldest held event
        self.idle = False  # the worker waits on ``cv`` (else it checks ``due`` before waiting)
        # with no window nothing is held: every put wakes the worker (0)
        self.gather_s = GATHER_S if window_s > 0 else 0.0
        self.queued_at = math.inf  # monotonic s: the oldest event queued, not taken (inf: none)
        self.on_queued: Callable[[], None] = lambda: None  # the loop's tick: a new deadline

    @property
    def drives(self) -> bool:
        """The loop's word wakes the worker (a clock is running and events are gathered)."""
        return self.gather_s > 0 and self.through > -math.inf

    def put(self) -> None:
        """An event was put (the event loop, ``cv`` held): with no clock driving, the worker
        is woken; else the first one queued starts the gathering deadline, and the loop's tick
        is told."""
        if not self.drives:
            self.cv.notify()
        elif self.queued_at == math.inf:
            self.queued_at = time.monotonic()
            self.on_queued()

    def read_through(self, now: float) -> None:
        """Every frame that reached the gateway before ``now`` (monotonic s) was put (the
        event loop's word, ``runtime.link.read_through_loop``). Wakes the worker when that
        releases its oldest held event, or when the oldest queued event has waited its
        ``gather_s``."""
        self.through = now
        if self.idle and (self.due() or now >= self.queued_at + self.gather_s):
            with self.cv:
                self.cv.notify()  # a no-op when the worker is busy: it checks ``due`` next

    def next_word(self, now: float, busy_tick: float) -> float:
        """When (monotonic s) the loop must next say ``read_through`` for the worker: at the
        clock's next release or the queued events' deadline; in ``busy_tick`` s while the
        worker works (it sets its next release when done); inf: nothing is held or queued."""
        if not self.idle:
            return now + busy_tick
        return min(self.due_at + CLOCK_WAKE_GRAIN_S, self.queued_at + self.gather_s)

    def advance(self, est: StreamingEstimator, scale: float, through: float) -> bool:
        """Release from ``est`` what its window held until ``through`` (gateway s) if that
        is newer than the last used (True); note when the clock releases next."""
        window = est.buffer.window
        moved = through > self.used
        if moved:
            self.used = through
            est.flush(self.horizon(through, scale, window))
        self.due_at = self.wall(est.buffer.next_release(), scale, window)
        return moved

    @staticmethod
    def horizon(through: float, scale: float, window: float) -> float:
        """``through`` (gateway s) on the events' time axis, less the window's excess in
        gateway seconds over event seconds."""
        return min(scale * through, scale * (through - window) + window)

    @staticmethod
    def wall(next_release: float, scale: float, window: float) -> float:
        """The gateway time (s) whose :meth:`horizon` reaches ``next_release`` (events' axis)."""
        return max((next_release - window) / scale + window, next_release / scale)

    def due(self) -> bool:
        """The worker has something to release by a ``through`` it has not used yet."""
        return self.through >= self.due_at + CLOCK_WAKE_GRAIN_S and self.through > self.used

    def take_now(self, queued: int, backlog: int) -> bool:
        """Whether the worker takes its queue (``queued`` events) now: the clock releases
        something, or events are queued and either every put wakes it (no clock), or the
        oldest has waited ``gather_s``, or more than a merge's ``backlog`` is queued."""
        if self.due():
            return True
        if not queued:
            return False
        gathered = time.monotonic() >= self.queued_at + self.gather_s
        return not self.drives or gathered or queued > backlog

    def wait_s(self, longest: float, queued: bool) -> float:
        """How long (s, at most ``longest``) the worker waits for a word: with events queued,
        until their deadline (the loop's word is due then too; this is the fallback)."""
        if not queued:
            return longest
        return min(longest, max(self.queued_at + self.gather_s - time.monotonic(), 0.0))


class EstimatorFeed:
    def __init__(
        self,
        config: FilterConfig,
        estimator: str,
        queue_size: int,
        publish: Callable[[list[dict[str, Any]]], None],
        publish_hz: float = 20.0,
        clock: Callable[[], float] = time.monotonic,
        surveyed: dict[int, Any] | None = None,
        reorder_window_s: float = 0.0,
    ) -> None:
        self._config, self._surveyed = config, surveyed
        self._reorder_window_s = reorder_window_s
        self._est: StreamingEstimator | None = None
        self._build_lock = threading.Lock()
        self.phase = "compiling"  # "ready" once the worker has loaded the estimator's kernels
        self.on_ready: Callable[[], None] = lambda: None  # run on the worker before any event
        self.name = estimator
        self.queue: deque[Queued] = deque()
        self.queue_size = queue_size
        self.merge_backlog = MERGE_BACKLOG
        self.newest_first_s = NEWEST_FIRST_BACKLOG_S
        self.moved: set[int] = set()  # queued observations (id) placed after newer commands
        self._queued_at_merge = -queue_size  # counters["queued"] at the last merge in put
        self.cv = threading.Condition()
        self.publish = publish
        self.min_publish_gap = 1.0 / publish_hz
        self.last_published: dict[int, float] = {}
        # robot -> (arrival, estimate time) of its newest applied, unpublished event
        self._held: dict[int, tuple[float, float]] = {}
        self._in_buffer = BufferedFrames()
        self.release = ReleaseClock(self.cv, reorder_window_s)
        self._command_delay_s = config.motion.command_delay_s
        self.counters = FeedCounters()
        self.heartbeat = time.monotonic()
        self.clock = clock
        self.poses: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="zigloc-estimator", daemon=True)
        self.fleet_now: Callable[[], float] = lambda: 0.0
        # Fleet seconds per gateway second: an arrival (gateway monotonic s) on the events'
        # time axis, for the reorder buffer (the pipeline's clock_scale).
        self.clock_scale = 1.0
        self.robot_time: Callable[[int, float], float | None] = lambda rid, t: None
        self.robot_restarts: Callable[[int], int] = lambda rid: 0  # reboots seen on its clock

    @property
    def est(self) -> StreamingEstimator:
        """The streaming estimator, built (numba imported) on first use."""
        if self._est is None:
            with self._build_lock:
                if self._est is None:
                    from gateway.estimator.stream import StreamingEstimator

                    est = StreamingEstimator(self._config, self.name, self._reorder_window_s)
                    if self._surveyed:  # every pose in the surveyed map's frame
                        est.set_surveyed_map(self._surveyed)
                    self._est = est
        return self._est

    @property
    def built(self) -> bool:
        """The estimator exists (what it holds may be read, written or restored)."""
        return self._est is not None

    @property
    def lock(self) -> threading.Lock:
        """Held while the estimator is changed or read (the worker holds it per batch)."""
        return self._lock

    @property
    def ready(self) -> bool:
        """The estimator is built and its kernels are loaded."""
        return self.phase == "ready"

    def start(self) -> None:
        """Start the worker: it loads the estimator (``phase`` ``compiling``), runs
        ``on_ready``, then processes what was queued meanwhile and what follows."""
        self._thread.start()

    def stop(self) -> None:
        with self.cv:
            self._stop = True
            self.cv.notify()
        self._thread.join(timeout=5)

    # --- producer side (event loop) ------------------------------------------------------
    def put(self, event: EstimatorEvent | OdometryRun, arrival: float) -> bool:
        """Queue ``event`` that arrived at ``arrival`` (gateway monotonic s); False: dropped."""
        with self.cv:
            # Merge odometry before dropping anything (again only after a tenth of the queue's
            # size came in since, so that a queue full of the unmergeable costs no O(n) a put).
            fresh = self.counters["queued"] - self._queued_at_merge >= self.queue_size // 10
            if len(self.queue) >= self.queue_size and fresh:
                self.queue = deque(_compacted(self, list(self.queue), deeper=False))
                self._queued_at_merge = self.counters["queued"]
            full = len(self.queue) >= self.queue_size
            if full and not _make_room(self.queue, event, self.counters, self.moved):
                return False
            self.queue.append((event, arrival))
            self.counters["queued"] += 1
            c = self.counters
            c["max_queue_depth"] = max(c["max_queue_depth"], len(self.queue))
            self.release.put()  # wakes the worker, or leaves that to the loop's word
        return True

    def depth(self) -> int:
        return len(self.queue)

    def backlog_s(self) -> float:
        """Age (s) of the oldest event waiting for the estimator; 0 when none waits."""
        q = self.queue
        return round(max(0.0, self.clock() - q[0][1]), 3) if q else 0.0

    # --- worker --------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            _load(self)
        except Exception:  # the daemon keeps answering; STATUS says the estimator failed
            self.phase = "failed"
            log.exception("estimator_load_failed")
            return
        while True:
            with self.cv:
                self.release.idle = True  # before ``due`` is checked: no word is missed
                _wait_for_work(self)
                self.release.idle = False
                if self._stop:
                    return
                batch = list(self.queue)
                self.queue.clear()
                self.release.queued_at = math.inf
                through = self.release.through  # every frame put before it is in the batch
                self._busy = True
            try:
                self._process(batch, through)
            except Exception:  # the worker must survive any single bad batch
                log.exception("estimator_batch_failed", events=len(batch))
            finally:
                self._busy = False
                self.heartbeat = time.monotonic()

    def _process(self, batch: list[Queued], through: float = -math.inf) -> None:
        """Apply ``batch``, release what the window held until ``through`` (gateway s); publish
        after every ``PUBLISH_EVERY_S`` of work: a long batch does not hold its first poses."""
        if len(batch) > self.merge_backlog:  # behind: one event per robot's queued commands
            batch = _compacted(self, batch, self.clock() - batch[0][1] > self.newest_first_s)
        _count_moved(self, batch)
        start = 0
        while True:
            with self._lock:
                start = self._apply_some(batch, start)
                if start == len(batch):  # the clock last: every event put before it is in
                    self._advance(through)
                out = self._publish_due()
            if out:
                self.counters["published"] += len(out)
                self.publish(out)
            if start == len(batch):
                return

    def _apply_some(self, batch: list[Queued], start: int) -> int:
        """Apply ``batch[start:]`` until ``PUBLISH_EVERY_S`` of work has passed (at least one
        event), record the latencies of the frames released, mark their robots to publish;
        returns the index of the first event not applied."""
        released: list[tuple[int, float, float]] = []  # (robot, arrival, releasing arrival)
        scale, d = self.clock_scale, self._command_delay_s
        until = self.clock() + PUBLISH_EVERY_S
        k = start
        while k < len(batch):
            ev, arrival = batch[k]
            arrived = arrival * scale  # on the events' time axis
            k += 1
            nxt = batch[k] if k < len(batch) else None
            # A frame's events are put one after the other: it is estimated once its newest,
            # last, one is released from the reorder buffer at its due time (its time, delay
            # included, or its arrival plus the delay if earlier).
            last_of_frame = nxt is None or nxt[0].robot != ev.robot or nxt[1] != arrival
            if self._apply(ev, arrived) and last_of_frame:
                odometry = isinstance(ev, Odometry | OdometryRun)
                t = min(ev.t + (d if odometry else 0.0), arrived + d)
                self._in_buffer.add(t, arrival, ev.robot)
            self._in_buffer.release(self.est.oldest_held_time(), arrival, released)
            self.counters["processed"] += 1
            if last_of_frame and self.clock() >= until:
                break
        self._released(released)
        return k

    def _advance(self, through: float) -> None:
        """Release what the window held until ``through`` (gateway s), latencies recorded."""
        if self.release.advance(self.est, self.clock_scale, through):
            released: list[tuple[int, float, float]] = []
            clock = (self.est.buffer.window, self.clock_scale)
            self._in_buffer.release(self.est.oldest_held_time(), through, released, clock)
            self._released(released)

    def _released(self, released: list[tuple[int, float, float]]) -> None:
        """Latencies of the frames ``released`` (robot, arrival, hold end; s); mark to publish."""
        done = self.clock()
        for rid, arrival, trigger in released:  # the newest applied arrival per robot
            self.counters.observe("reorder_hold", max(trigger - arrival, 0.0))
            self.counters.observe("frame_to_estimate", max(done - trigger, 0.0))
            if self.est.has_robot(rid):
                prev = self._held.get(rid)
                self._held[rid] = (max(prev[0], arrival) if prev else arrival, done)

    def _pose(self, e: Any, fleet_now: float) -> dict[str, Any]:
        rid = e.robot
        return pose_object(
            e, fleet_now, robot_time=self.robot_time(rid, e.t), restarts=self.robot_restarts(rid)
        )

    def _apply(self, ev: EstimatorEvent | OdometryRun, arrived: float) -> bool:
        """Give ``ev``, which arrived at ``arrived`` (fleet s), to the estimator; False if it
        was rejected (counted, logged)."""
        try:
            self.est.push(ev, arrived)
        except EstimatorError as exc:
            self.counters["rejected"] += 1
            log.warning("event_rejected", robot=ev.robot, kind=type(ev).__name__, reason=str(exc))
            return False
        return True

    def _publish_due(self) -> list[dict[str, Any]]:
        """The poses of robots with an applied, unpublished event whose ``publish_hz`` gap
        has passed (one pass over the particles for all of them), latencies recorded."""
        now = self.clock()
        due = [
            rid
            for rid in self._held
            if now - self.last_published.get(rid, -math.inf) >= self.min_publish_gap
        ]
        out: list[dict[str, Any]] = []
        if not due:
            return out
        ests = self.est.estimate(robots=due)
        fleet_now = self.fleet_now()
        for rid, e in ests.items():
            self.last_published[rid] = now
            p = self._pose(e, fleet_now)
            self.poses[rid] = p
            out.append(p)
        held = self.est.joining_status()
        for rid in due:
            if rid in held:
                self.last_published[rid] = now
                p = _no_fix(rid, held[rid], fleet_now)
                self.poses[rid] = p
                out.append(p)
        done = self.clock()
        for rid in [*ests, *(r for r in due if r in held)]:
            arrival, estimated = self._held.pop(rid)
            self.counters.observe("estimate_to_published", max(done - estimated, 0.0))
            lat_s = done - arrival
            self.counters.latency_ms.append(lat_s * 1000.0)
            self.counters.latency_hist.observe(lat_s)
        for rid in [r for r in due if r in self._held]:  # neither tracked nor held any more
            del self._held[rid]
        return out

    # --- queries (any thread) ------------------------------------------------------------
    def current_poses(self) -> list[dict[str, Any]]:
        """Every robot's pose: mode 3 with the estimate, mode 1 while it is being searched."""
        if self._est is None:
            return []
        with self._lock:
            ests = self.est.estimate()
            now = self.fleet_now()
            out = [self._pose(e, now) for e in ests.values()]
            out += [_no_fix(r, s, now) for r, s in self.est.joining_status().items()]
        return sorted(out, key=lambda p: p["robot"])

    def landmark_map(self) -> list[dict[str, Any]]:
        if self._est is None:
            return []
        with self._lock:
            lms = self.est.landmarks()
            surveyed = self.est.surveyed
        return [landmark_object(k, m, c, k in surveyed) for k, (m, c) in sorted(lms.items())]

    def process_pending(self) -> None:
        """Process what is queued on the caller's thread (offline replays; no worker)."""
        with self.cv:
            batch = list(self.queue)
            self.queue.clear()
        if batch:
            self._process(batch)

    def flush(self) -> None:
        with self._lock:
            self.est.flush()
            self._in_buffer.heap.clear()


def _wait_for_work(feed: EstimatorFeed) -> None:
    """With ``feed.cv`` held: wait until the worker has work (``ReleaseClock.take_now``) or is
    stopped, or its held (rate-limited) poses may go out (their gap passed, no event needed)."""
    rel = feed.release
    while not feed._stop and not rel.take_now(len(feed.queue), feed.merge_backlog):
        wait = feed.min_publish_gap if feed._held else 1.0
        feed.cv.wait(timeout=rel.wait_s(wait, bool(feed.queue)))
        feed.heartbeat = time.monotonic()
        if feed._held and not feed.queue:
            break


def _compacted(feed: EstimatorFeed, events: list[Queued], deeper: bool) -> list[Queued]:
    """``events`` with each robot's consecutive odometry merged (exact), and, ``deeper``
    behind or still more than the queue holds, its newest observations first (odometry
    merged across them, the older ones late within the tolerance); counted."""
    out, merged = merge_odometry(events)
    # (in ``put``: not room for the tenth of the queue that comes before the next merge)
    if deeper or len(out) > feed.queue_size - feed.queue_size // 10:
        reach, d = NEWEST_FIRST_REACH * feed._config.late_tolerance_s, feed._command_delay_s
        out, more = newest_first(out, reach, d)
        merged += more
        late = placed_late(out, d)  # those the feed placed late (not those that came so)
        with feed.cv:
            feed.moved = (feed.moved & late) | (late - placed_late(events, d))
    feed.counters["merged_odometry"] += merged
    return out


def _count_moved(feed: EstimatorFeed, batch: list[Queued]) -> None:
    """Count the observations of ``batch`` that the feed placed after newer commands of their
    robot (``newest_first``), now that they are applied."""
    if not feed.moved:
        return
    with feed.cv:
        applied = {id(ev) for ev, _ in batch} & feed.moved
        feed.moved -= applied
        feed.counters["newest_first"] += len(applied)


def _make_room(
    queue: deque[Queued], event: EstimatorEvent | OdometryRun, c: Counters, moved: set[int]
) -> bool:
    """A full ``queue``: drop its oldest observation (True: room for ``event``), else drop
    ``event`` (False); counted by kind."""
    victim = next((i for i, q in enumerate(queue) if _correction(q[0])), None)
    if victim is not None:
        moved.discard(id(queue[victim][0]))
        del queue[victim]
        c["dropped_observations"] += 1
        return True
    c["dropped_observations" if _correction(event) else "dropped_odometry"] += 1
    return False


def _correction(event: EstimatorEvent | OdometryRun) -> bool:
    """Observations lose only information when dropped; commands and hellos are kept longer."""
    return isinstance(event, Observations | Ranges)


def _no_fix(robot: int, status: dict[str, Any], fleet_now: float) -> dict[str, Any]:
    return no_fix_pose_object(
        robot, status["t"], fleet_now, status["reason"], status["anchors"], status["rejoin"]
    )


def _load(feed: EstimatorFeed) -> None:
    """Build the estimator and load its kernels on the worker (``phase`` then ``ready``)."""
    from gateway.estimator.warm import warm_up

    t0 = time.monotonic()
    feed.est  # noqa: B018 - builds the estimator (imports numba)
    warm_s = warm_up()
    feed.on_ready()
    feed.phase = "ready"
    feed.heartbeat = time.monotonic()
    from gateway.estimator import compiled

    log.info(
        "estimator_kernels_ready",
        kernels=compiled.SOURCE,  # "aot": the library zigloc warm-up built; "jit": numba
        seconds=round(time.monotonic() - t0, 2),
        warm_up_s=round(warm_s, 2),
        queued=len(feed.queue),
    )
