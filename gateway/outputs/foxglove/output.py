"""The Foxglove output: a subscriber of the state bus that feeds the live WebSocket server
(``[foxglove]``) and the rotating MCAP recorder (``[record]``), either or both.

On the event loop it only queues (and with no client subscribed and no recording, not even
that: a new robot's pose topic is advertised, nothing is built): the bus handler puts poses,
sightings and faults into one bounded ``OutboundQueue`` (the newest unsent pose of a robot
replaces the older one, counted as a drop; poses are paced to ``pose_hz`` per robot; other
objects drop oldest-first past the limit, counted). Once a second the loop adds the links and
status (the registry lives on the loop), every 0.2 s the true poses where a simulator knows
them. A worker thread turns what is queued into messages (``channels.ChannelBuilder``), reads
the map and the current poses (thread-safe through the estimator feed), JSON-encodes each
message once and hands it to the sinks; neither sink blocks it (the SDK queues per client,
the recorder per disk).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.api.watch import OutboundQueue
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
from gateway.outputs.foxglove.channels import TOPICS, ChannelBuilder, Message, fault_log, pose_topic
from gateway.outputs.foxglove.live import WebSocketSink
from gateway.outputs.foxglove.recording import RotatingRecorder, name_thread

log = structlog.get_logger("zigloc.foxglove")

STATE_PERIOD_S = 1.0  # links, status, map and unsent current poses this often
TRUTH_PERIOD_S = 0.2
OUTPUT_COUNTERS = ("messages", "build_errors", "snapshots", "loop_cpu_us")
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
        pose_hz = fox.pose_hz if fox else 10.0
        self.queue = OutboundQueue(fox.queue if fox else 1024, 1.0 / pose_hz)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.builder = ChannelBuilder(epoch_s=time.time() - fleet_now())
        self.counters = Counters(OUTPUT_COUNTERS)
        self._advertised: set[int] = set()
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
            self.ws.stop()

    @property
    def url(self) -> str | None:
        return f"ws://{self.ws.address}" if self.ws is not None else None

    def active(self) -> bool:
        """Whether anything reads the messages: a subscribed client or a recording."""
        return (self.recorder is not None and self.recorder.failed is None) or (
            self.ws is not None and self.ws.active()
        )

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.counters, "queued": len(self.queue),
                               "dropped": self.queue.dropped}  # fmt: skip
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
        if not self.active():  # nobody reads: only new robots' topics are advertised
            if isinstance(ev, PosesEstimated):
                for p in ev.poses:
                    if p["robot"] not in self._advertised:
                        self._advertise(p)
            return
        now = time.monotonic()
        with self.lock:
            if isinstance(ev, PosesEstimated):
                for p in ev.poses:
                    self.queue.put(p, now)
            elif isinstance(ev, RobotSighted):
                self.queue.put({"class": "SIGHTING", "robot": ev.robot, "seen": list(ev.seen),
                                "t": self.fleet_now()})  # fmt: skip
            elif (fault := fault_log(ev)) is not None:
                level, name, text = fault
                self.queue.put({"class": "FAULT", "level": level, "name": name, "text": text,
                                "t": self.fleet_now()})  # fmt: skip
        self.wake.set()

    async def _tick(self) -> None:
        n = 0
        per_state = round(STATE_PERIOD_S / TRUTH_PERIOD_S)
        while True:
            await asyncio.sleep(TRUTH_PERIOD_S)
            n += 1
            if not self.active():
                continue
            t0 = time.thread_time()
            objs: list[dict[str, Any]] = []
            if n % per_state == 0:
                t = self.fleet_now()
                objs += [
                    {"class": "ROBOTS", "t": t, "obj": schema.robots_object(self.state.robots())},
                    {"class": "STATUS", "t": t, "obj": self.state.status()},
                    {"class": "SNAPSHOT", "t": t},  # the worker reads the map and poses
                ]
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
                        self.queue.put(o)
                self.wake.set()

    # --- worker thread -------------------------------------------------------------------
    def _run(self) -> None:
        name_thread("zigloc-fox")  # its CPU time is told apart in /proc (bench/foxglove.py)
        timeout = 1.0
        while not self._stop:
            self.wake.wait(timeout)
            self.wake.clear()
            with self.lock:
                objs, wake_in = self.queue.take(time.monotonic())
            timeout = wake_in if wake_in is not None else 1.0
            try:
                self._emit(objs)
            except Exception:  # one bad object must not stop the output
                self.counters["build_errors"] += 1
                log.exception("foxglove_build_failed", objects=len(objs))

    def _emit(self, objs: list[dict[str, Any]]) -> None:
        active = self.active()
        for o in objs:
            if not active:  # the last client left while these were queued
                if o.get("class") == "POSE":
                    self._advertise(o)
                continue
            for m in self._messages(o):
                self._send(m)

    def _advertise(self, pose: dict[str, Any]) -> None:
        """A new robot's pose topic is advertised (no message) while nobody listens."""
        rid = pose["robot"]
        if self.ws is not None and rid not in self._advertised:
            self._advertised.add(rid)
            self.ws.write_schema_only(pose_topic(rid), TOPICS["/robots/<id>/pose"])

    def _messages(self, o: dict[str, Any]) -> list[Message]:
        b, cls = self.builder, o.get("class")
        if cls == "POSE":
            self._advertised.add(o["robot"])
            return b.pose(o)
        if cls == "SIGHTING":
            return b.sighting(o["robot"], o["seen"], o["t"])
        if cls == "FAULT":
            return b.log(o["level"], o["name"], o["text"], o["t"])
        if cls == "ROBOTS":
            return b.links(o["obj"], o["t"])
        if cls == "STATUS":
            return b.status(o["obj"], o["t"])
        if cls == "TRUTH":
            return b.truth(o["obj"], o["t"])
        if cls == "SNAPSHOT":
            return self._snapshot(o["t"])
        return []

    def _snapshot(self, t: float) -> list[Message]:
        """The map, and each robot's current pose where it differs from the last one sent
        (a correlated update moved it, or the robot has gone quiet since its last one)."""
        self.counters["snapshots"] += 1
        out = self.builder.landmarks(schema.map_object(self.state.landmarks()), t)
        for p in self.state.poses():
            if p.get("mode") == 3 and p != self.builder.poses.get(p["robot"]):
                out += self.builder.pose(p)
        return out

    def _send(self, m: Message) -> None:
        data: bytes | None = None
        for s in self.sinks:
            if s.wants(m.topic):
                if data is None:
                    data = m.data()
                s.write(m.topic, m.schema, data, m.stamp_ns)
        if data is not None:
            self.counters["messages"] += 1
