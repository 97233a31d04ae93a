"""The Foxglove output: a subscriber of the state bus that feeds the live WebSocket server
(``[foxglove]``) and the rotating MCAP recorder (``[record]``), either or both.

On the event loop it only queues (and with no client subscribed and no recording, not even
that): the bus handler keeps the newest pose of each robot (latest wins: a newer one replaces
it until the next tick, counted as ``paced``) and queues sightings and faults (bounded: past
``queue`` the oldest drops, counted). Every 2 s the loop adds the links, every 5 s the
status (the registry lives on the loop), every 0.2 s the true poses where a simulator knows
them.

A worker thread ticks at ``pose_hz``. Each tick turns what is queued into messages
(``channels.ChannelBuilder``): one ``/tf``, one ``/robots/poses``, one ``/zigloc/estimates``,
one ``/scene/robots`` and one ``/scene/sightings`` with every robot in it, each built only if
a sink reads its topic (a client subscribed to it, or the recording). Every 2 s it reads
the map and the current poses (thread-safe through the estimator feed). Each message is
JSON-encoded once for both sinks, and neither blocks it (the SDK queues per client, the
recorder per disk).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.config import FoxgloveConfig, RecordConfig
from gateway.core.bus import (
    CoordinatorReset,
    DeviceChanged,
    InvalidMessage,
    PosesEstimated,
    RobotLeft,
    RobotSighted,
    StateBus,
)
from gateway.core.counters import Counters
from gateway.outputs.foxglove.channels import TOPICS, ChannelBuilder, Message, fault_log
from gateway.outputs.foxglove.live import WebSocketSink
from gateway.outputs.foxglove.recording import RotatingRecorder, name_thread

log = structlog.get_logger("zigloc.foxglove")

LINKS_PERIOD_S = 2.0  # the links (ROBOTS) this often
MAP_PERIOD_S = 2.0  # the map and the unsent current poses this often
STATUS_PERIOD_S = 5.0  # the STATUS counters this often
TRUTH_PERIOD_S = 0.2
IDLE_WAIT_S = 0.5  # the worker looks this often whether anything reads, while nothing does
OUTPUT_COUNTERS = ("messages", "ticks", "paced", "dropped", "build_errors", "snapshots",
                   "loop_cpu_us")  # fmt: skip
FIXED_TOPICS = [t for t in TOPICS if "<id>" not in t and "/raw/" not in t]


async def query_truth(path: str, at: float | None) -> dict[str, Any] | None:
    """Ask a fake coordinator's control socket for the true poses (``truth [T]``)."""
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_unix_connection(path), 1.0)
    except (OSError, TimeoutError):
        return None
    try:
        writer.write(f"truth {at:.3f}\n".encode() if at is not None else b"truth\n")
        reply = json.loads(await asyncio.wait_for(reader.readline(), 1.0))
        return schema.truth_object(reply.get("t"), reply.get("robots", {}))
    except (OSError, TimeoutError, ValueError):
        return None
    finally:
        writer.close()


class FoxgloveOutput:
    def __init__(
        self,
        fox: FoxgloveConfig | None,
        rec: RecordConfig | None,
        state: GatewayState,
        bus: StateBus,
        fleet_now: Callable[[], float],
    ) -> None:
        self.fox = fox
        self.state = state
        self.fleet_now = fleet_now
        self.ws = WebSocketSink(fox.listen, fox.allow_remote, fox.client_backlog) if fox else None
        self.recorder = RotatingRecorder(Path(rec.mcap), rec) if rec else None
        self.sinks: list[Any] = [s for s in (self.ws, self.recorder) if s is not None]
        self.tick_s = 1.0 / (fox.pose_hz if fox else 10.0)
        self.limit = fox.queue if fox else 1024
        self.latest: dict[int, dict[str, Any]] = {}  # robot -> its newest pose since the tick
        self.other: deque[dict[str, Any]] = deque()  # sightings, faults, state: in order
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.builder = ChannelBuilder(epoch_s=time.time() - fleet_now())
        self.counters = Counters(OUTPUT_COUNTERS)
        self._stop = False
        self._ticker: asyncio.Task[None] | None = None
        self._thread = threading.Thread(target=self._run, name="zigloc-foxglove", daemon=True)
        bus.subscribe(
            "foxglove", self._on_event, PosesEstimated, RobotSighted, InvalidMessage, RobotLeft,
            CoordinatorReset, DeviceChanged,
        )  # fmt: skip

    # --- lifecycle (event loop) ----------------------------------------------------------
    async def start(self) -> None:
        """Check the record directory, bind the server; ``OSError``/``RuntimeError`` (one
        line) when either cannot be done."""
        if self.recorder is not None:
            self.recorder.start()
        if self.ws is not None:
            try:
                self.ws.start()
            except Exception as exc:  # the SDK raises its own error types for a busy port
                raise OSError(f"foxglove.listen: {exc}") from None
            for topic in FIXED_TOPICS:  # advertised from the start, whatever has been seen
                self.ws.write_schema_only(topic, TOPICS[topic])
        self._thread.start()
        self._ticker = asyncio.create_task(self._tick(), name="foxglove-state")

    async def close(self) -> None:
        if self._ticker:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        self._stop = True
        self.wake.set()
        if self._thread.is_alive():
            await asyncio.to_thread(self._thread.join, 5)
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.stop)
        if self.ws is not None:
            await asyncio.to_thread(self.ws.stop)

    @property
    def url(self) -> str | None:
        return f"ws://{self.ws.address}" if self.ws is not None else None

    def active(self) -> bool:
        """Whether anything reads the messages: a subscribed client or a recording."""
        return (self.recorder is not None and self.recorder.failed is None) or (
            self.ws is not None and self.ws.active()
        )

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.counters, "queued": len(self.latest) + len(self.other)}
        if self.ws is not None:
            out["websocket"] = self.ws.report()
        if self.recorder is not None:
            out["record"] = self.recorder.report()
        return out

    # --- bus subscriber (event loop) -----------------------------------------------------
    def _on_event(self, ev: Any) -> None:
        t0 = time.thread_time()
        try:
            self._queue_event(ev)
        finally:
            self.counters["loop_cpu_us"] += round((time.thread_time() - t0) * 1e6)

    def _queue_event(self, ev: Any) -> None:
        if not self.active():  # nobody reads: nothing is queued
            return
        with self.lock:
            if isinstance(ev, PosesEstimated):
                latest = self.latest
                for p in ev.poses:
                    if p["robot"] in latest:
                        self.counters["paced"] += 1
                    latest[p["robot"]] = p
            elif isinstance(ev, RobotSighted):
                self._put({"class": "SIGHTING", "robot": ev.robot, "seen": list(ev.seen),
                           "t": self.fleet_now()})  # fmt: skip
            elif (fault := fault_log(ev)) is not None:
                level, name, text = fault
                self._put({"class": "FAULT", "level": level, "name": name, "text": text,
                           "t": self.fleet_now()})  # fmt: skip

    def _put(self, obj: dict[str, Any]) -> None:
        """Queue ``obj`` (the lock held); past ``queue`` the oldest is dropped, counted."""
        if len(self.other) >= self.limit:
            self.other.popleft()
            self.counters["dropped"] += 1
        self.other.append(obj)

    async def _tick(self) -> None:
        n = 0
        every = {
            k: round(v / TRUTH_PERIOD_S)
            for k, v in (
                ("links", LINKS_PERIOD_S),
                ("map", MAP_PERIOD_S),
                ("status", STATUS_PERIOD_S),
            )
        }
        while True:
            await asyncio.sleep(TRUTH_PERIOD_S)
            n += 1
            if not self.active():
                continue
            t0 = time.thread_time()
            objs: list[dict[str, Any]] = []
            t = self.fleet_now()
            if n % every["links"] == 0 and self._wanted("/zigloc/links"):
                objs.append(
                    {"class": "ROBOTS", "t": t, "obj": schema.robots_object(self.state.robots())}
                )
            if n % every["status"] == 0 and self._wanted("/zigloc/status"):
                objs.append({"class": "STATUS", "t": t, "obj": self.state.status()})
            if n % every["map"] == 0:
                objs.append({"class": "SNAPSHOT", "t": t})  # the worker reads map and poses
            self.counters["loop_cpu_us"] += round((time.thread_time() - t0) * 1e6)
            truth_path = self.fox.truth_control if self.fox else None
            if truth_path:  # (its await runs other tasks: not counted as this output's CPU)
                times = [p["robot_time"] for p in self.builder.poses.values() if "robot_time" in p]
                truth = await query_truth(truth_path, max(times) if times else None)
                if truth is not None:
                    objs.append({"class": "TRUTH", "t": self.fleet_now(), "obj": truth})
            if objs:
                with self.lock:
                    for o in objs:
                        self._put(o)

    # --- worker thread -------------------------------------------------------------------
    def _run(self) -> None:
        name_thread("zigloc-fox")  # its CPU time is told apart in /proc (bench/foxglove_cost.py)
        due = time.monotonic()
        while not self._stop:
            if not self.active():  # nobody reads: what was queued goes, look again now and then
                with self.lock:
                    self.latest = {}
                    self.other.clear()
                self.wake.wait(IDLE_WAIT_S)
                due = time.monotonic()
                continue
            due += self.tick_s
            self.wake.wait(max(0.0, due - time.monotonic()))  # set only to stop
            due = max(due, time.monotonic() - self.tick_s)  # a late tick does not make a burst
            with self.lock:
                poses, self.latest = list(self.latest.values()), {}
                objs = list(self.other)
                self.other.clear()
            try:
                self._emit(poses, objs)
            except Exception:  # one bad object must not stop the output
                self.counters["build_errors"] += 1
                log.exception("foxglove_build_failed", objects=len(objs), poses=len(poses))

    def _wanted(self, topic: str) -> bool:
        """Whether any sink reads ``topic`` (a subscribed client, or the recording)."""
        return any(s.wants(topic) for s in self.sinks)

    def _wants(self) -> Callable[[str], bool]:
        """Whether any sink reads a topic (asked once per topic per tick)."""
        known: dict[str, bool] = {}

        def want(topic: str) -> bool:
            w = known.get(topic)
            if w is None:
                w = known[topic] = self._wanted(topic)
            return w

        return want

    def _emit(self, poses: list[dict[str, Any]], objs: list[dict[str, Any]]) -> None:
        """One tick: the poses first (a sighting's line joins the newest ones), then the
        sightings as one update, then the rest in the order queued."""
        if not self.active():  # the last client left while these were queued
            return
        self.counters["ticks"] += 1
        want = self._wants()
        rest: list[Message] = []
        seen_by: list[tuple[int, list[int]]] = []
        seen_t = 0.0
        for o in objs:
            cls = o.get("class")
            if cls == "SIGHTING":
                seen_by.append((o["robot"], o["seen"]))
                seen_t = o["t"]
            elif cls == "SNAPSHOT":
                rest += self._snapshot(o["t"], poses, want)
            else:
                rest += self._messages(o)
        out = self.builder.pose_tick(poses, want)
        if seen_by and want("/scene/sightings"):
            out += self.builder.sightings(seen_by, seen_t)
        for m in out + rest:
            self._send(m)

    def _messages(self, o: dict[str, Any]) -> list[Message]:
        b, cls = self.builder, o.get("class")
        if cls == "FAULT":
            return b.log(o["level"], o["name"], o["text"], o["t"])
        if cls == "ROBOTS":
            return b.links(o["obj"], o["t"])
        if cls == "STATUS":
            return b.status(o["obj"], o["t"])
        if cls == "TRUTH":
            return b.truth(o["obj"], o["t"])
        return []

    def _snapshot(
        self, t: float, poses: list[dict[str, Any]], want: Callable[[str], bool]
    ) -> list[Message]:
        """The map; and each robot's current pose, where it differs from the last one sent
        (a correlated update moved it, or the robot has gone quiet since), joins the tick's
        ``poses`` unless a newer one of that robot is already there."""
        self.counters["snapshots"] += 1
        in_tick = {p["robot"] for p in poses}
        for p in self.state.poses():
            rid = p["robot"]
            if p.get("mode") == 3 and rid not in in_tick and p != self.builder.poses.get(rid):
                poses.append(p)
        if not want("/scene/landmarks"):
            return []
        return self.builder.landmarks(schema.map_object(self.state.landmarks()), t)

    def _send(self, m: Message) -> None:
        data: bytes | None = None
        for s in self.sinks:
            if s.wants(m.topic):
                if data is None:
                    data = m.data()
                s.write(m.topic, m.schema, data, m.stamp_ns)
        if data is not None:
            self.counters["messages"] += 1
