"""``zigloc run``: the long-running gateway daemon (asyncio). Composition only: it builds the
parts, wires them to the state bus, and owns signals, reload and the housekeeping loops.

Parts: the serial link (``runtime.link``: port, driver session, backoff), the pipeline and
registry (``core``), the estimator feed (``runtime.feed``: worker thread behind a bounded
queue), the socket server (``api.server``, the first subscriber of the bus), snapshots, the raw
journal, and the systemd notifier (READY, STATUS, WATCHDOG only while the serial and estimator
loops make progress). SIGTERM/SIGINT stop gracefully; SIGHUP re-reads the config and applies
what can change live (log levels, watch rate, timeouts), else reports ``restart_required``.
"""

from __future__ import annotations

import asyncio
import contextlib
import faulthandler
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from gateway.api.server import Server
from gateway.config import ConfigError, DaemonConfig, load_config
from gateway.core.bus import PosesEstimated, StateBus
from gateway.core.pipeline import Pipeline
from gateway.core.ranges import RangeLimits
from gateway.core.registry import Registry
from gateway.datasets.survey import SurveyError, load_survey
from gateway.logs import setup_logging
from gateway.radio.znp_session import Phase
from gateway.runtime.disk import StateHealth
from gateway.runtime.feed import EstimatorFeed, ReleaseClock
from gateway.runtime.history import HistoryStore
from gateway.runtime.journal import Journal
from gateway.runtime.link import READ_TICK_S, RadioLink, read_through_loop
from gateway.runtime.network import NetworkManager
from gateway.runtime.notify import Notifier
from gateway.runtime.site import SiteService
from gateway.runtime.snapshot import restore_snapshot, write_snapshot
from gateway.runtime.state import DaemonState
from gateway.runtime.supervise import Supervisor

log = structlog.get_logger("zigloc.daemon")

WATCHDOG_PROGRESS_S = 60.0  # a loop silent this long stops WATCHDOG=1
SNAPSHOT_NAME = "snapshot.json"
JOURNAL_NAME = "raw.journal"
# Poses from the worker wait for the loop's next word on the radio's input if it comes within
# this long (s); else the worker wakes the loop for them.
POSE_PICKUP_S = 0.015
SLOW_STOP_STEP_S = 1.0  # a shutdown step slower than this is logged by name
STOP_CANCEL_TRIES = 3  # a task still running after a cancel is cancelled again, this often
ZONE_LINK_CHECK_S = 1.0  # how often robots gone offline are checked for, to leave their zones


def wire_clock(link: RadioLink, release: ReleaseClock) -> None:
    """The reorder buffer's clock (``runtime.feed.ReleaseClock``) on the link: the loop says up
    to when the radio is read, its tick asks the clock when to say it next, a frame queued for
    the worker re-arms the tick."""
    link.read_through = release.read_through
    link.next_word = lambda now: release.next_word(now, READ_TICK_S)
    release.on_queued = link.word_wanted


class PoseHandover:
    """Poses from the estimator's worker to the bus, on the event loop. The loop takes them at
    its next word on the radio's input (``RadioLink.after_word``: after a read, or its tick);
    only when no tick is due within ``POSE_PICKUP_S`` does the worker wake the loop for them
    (a wake-up of the loop from the worker is a GIL hand-off)."""

    def __init__(self, bus: StateBus, link: RadioLink) -> None:
        self.bus, self.link = bus, link
        self.loop: asyncio.AbstractEventLoop | None = None  # the daemon's, once it runs
        self.outbox: deque[list[dict[str, Any]]] = deque()
        link.after_word = self.deliver

    def publish(self, poses: list[dict[str, Any]]) -> None:
        """On the worker: queue ``poses``; wake the loop unless its tick comes soon."""
        self.outbox.append(poses)
        loop = self.loop
        if loop is None or loop.is_closed() or self.link.word_due_within(POSE_PICKUP_S):
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self.deliver)

    def deliver(self) -> None:
        """On the loop: publish what the worker handed over, in order."""
        out = self.outbox
        while out:
            self.bus.publish(PosesEstimated(poses=tuple(out.popleft())))


class Daemon:
    def __init__(
        self,
        cfg: DaemonConfig,
        config_path: str | None = None,
        overrides: dict[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.overrides = overrides or {}
        self.bus = StateBus()
        self.registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
        self.surveyed = surveyed_map(cfg)  # the [map] file, read once at start
        self.feed = EstimatorFeed(
            cfg.estimator.filter_config(),
            cfg.estimator.name,
            cfg.estimator.queue_size,
            self._publish_poses,
            cfg.estimator.publish_hz,
            surveyed=self.surveyed,
            reorder_window_s=cfg.estimator.reorder_window_s,
        )
        self.feed.fleet_now = lambda: time.monotonic() * cfg.estimator.clock_scale
        self.feed.clock_scale = cfg.estimator.clock_scale
        self.feed.robot_time = self._robot_time
        self.feed.robot_restarts = self._robot_restarts
        # zigloc's network: the state directory's files, bindings, allow list, permit-join.
        self.network = NetworkManager(cfg, self.bus, self._znp_client)
        self.pipeline = Pipeline(
            self.registry,
            self.feed,
            cfg.estimator.clock_scale,
            self.bus,
            self.network.bindings,
            range_limits(cfg, self.surveyed),
        )
        self.notifier = Notifier()
        self.state_dir = Path(cfg.state.state_dir)
        self.disk = StateHealth()
        self.journal = (
            Journal(
                self.state_dir / JOURNAL_NAME,
                cfg.state.journal_max_bytes,
                cfg.state.journal_files,
                self.disk,
            )
            if cfg.state.journal
            else None
        )
        self.link = RadioLink(cfg, self.pipeline, self.bus, self._on_bytes, self._on_phase)
        wire_clock(self.link, self.feed.release)  # the reorder buffer's clock
        self.handover = PoseHandover(self.bus, self.link)
        if cfg.radio.protocol == "znp" and cfg.network.manage:
            self.link.driver.keeper = self.network  # type: ignore[attr-defined]
        self.exit_code = 0
        self.state = DaemonState(
            self.link,
            self.registry,
            self.feed,
            cfg.estimator.name,
            counter_sources(self),
        )
        self.state.network = self.network
        self.server = Server(cfg.server, self.state, self.bus)
        # The site (floor plan, zones) and the pose history: bus subscribers of their own.
        self.site = SiteService(cfg.site, self.bus, self._link_state, self.feed.fleet_now)
        self.state.site = self.site
        self.state.counter_sources["zones"] = self.site.counters.to_json
        self.history = None
        if cfg.history.enabled:
            self.history = HistoryStore(self.state_dir / cfg.history.file, cfg.history)
            self.bus.subscribe("history", self._record_history, PosesEstimated)
            self.state.history_store = self.history
            self.state.counter_sources["history"] = self.history.report
        # Outputs beyond the socket: each a bus subscriber in its own module, off by default.
        self.supervisor = Supervisor()
        self.outputs = build_outputs(cfg, self.state, self.bus, self.feed, self.supervisor)
        self.mqtt, self.metrics = self.outputs.mqtt, self.outputs.metrics
        self.web, self.foxglove = self.outputs.web, self.outputs.foxglove
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    def _znp_client(self) -> Any:
        """The ZNP client of the running radio session, or None."""
        if self.cfg.radio.protocol != "znp" or self.link.phase != Phase.RUNNING:
            return None
        return self.link.client

    def _link_ended(self, task: asyncio.Task[None]) -> None:
        """The link loop only ends on a fatal start-up error (a foreign network): say so, stop."""
        if task.cancelled() or task.exception() is None:
            return
        exc = task.exception()
        log.error("radio_start_refused", error=str(exc), unlimited=True)
        print(f"zigloc: {exc}", file=sys.stderr, flush=True)
        self.exit_code = 1
        self._stop.set()

    def _robot_time(self, rid: int, t: float) -> float | None:
        link = self.registry.robots.get(rid)
        if link is None or link.clock.offset is None:
            return None
        return t - link.clock.offset

    def _robot_restarts(self, rid: int) -> int:
        link = self.registry.robots.get(rid)
        return link.clock.reboots if link is not None else 0

    # --- lifecycle -----------------------------------------------------------------------
    async def run(self) -> int:
        self._loop = self.handover.loop = asyncio.get_running_loop()
        self._loop.set_exception_handler(log_loop_exception)
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._loop.add_signal_handler(sig, self._stop.set)
        self._loop.add_signal_handler(signal.SIGHUP, self._reload)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self._check_snapshot_age()
        # Snapshot first (numpy only), then the socket; the worker loads the kernels meanwhile
        # and then takes what the radio queued (STATUS ``estimator_phase: compiling``).
        self._restore_snapshot()
        self.feed.start()
        if self.history is not None:
            self.history.start()
        listen_fd = _socket_activation_fd()
        try:
            await self.server.start(listen_fd)
            await self.outputs.start()
        except (OSError, ValueError) as exc:
            log.error("server_start_failed", error=str(exc), unlimited=True)
            self.feed.stop()
            await self.server.close()
            return 1
        log.info(
            "daemon_started",
            socket=self.server.addresses,
            device=self.cfg.serial.device,
            estimator=self.cfg.estimator.name,
            pid=os.getpid(),
            metrics=self.metrics.address if self.metrics else None,
            mqtt=self.cfg.mqtt.url if self.cfg.mqtt else None,
            web=f"http://{self.web.address}/" if self.web else None,
            foxglove=self.foxglove.url if self.foxglove else None,
        )
        self.notifier.notify(ready=1, status="radio: connecting")
        link_task = asyncio.create_task(self.link.run(), name="link")
        link_task.add_done_callback(self._link_ended)
        tasks = [
            link_task,
            asyncio.create_task(self._notify_loop(), name="notify"),
            asyncio.create_task(self._snapshot_loop(), name="snapshot"),
            asyncio.create_task(read_through_loop(self.link), name="read-through"),
        ]
        if self.mqtt is not None:
            tasks.append(
                asyncio.create_task(self.supervisor.run("mqtt", self.mqtt.run), name="mqtt")
            )
        if self.history is not None:
            tasks.append(asyncio.create_task(self._history_loop(), name="history"))
        if self.site.tracker.zones:
            tasks.append(asyncio.create_task(self._zone_links_loop(), name="zone-links"))
        await self._stop.wait()
        log.info("daemon_stopping")
        self.notifier.notify(stopping=1)
        steps = StopSteps()
        if self.mqtt is not None:
            await steps.run("mqtt", self.mqtt.stop())
        await cancel_and_wait(tasks)
        steps.done("tasks")
        if self.link.client:
            self.link.client.close()
        self.feed.stop()
        steps.done("estimator")
        if self.history is not None:
            await steps.run("history", asyncio.to_thread(self.history.close))
        if self.journal:
            self.journal.close()
        self._write_snapshot()  # after the journal's last write: a fresh snapshot is newer
        steps.done("journal_and_snapshot")
        await steps.run("server", self.server.close())
        await self.outputs.close(steps)
        self.network.close()
        log.info("daemon_stopped", seconds=round(steps.total(), 3))
        return self.exit_code

    def stop(self) -> None:
        self._stop.set()

    def _restore_snapshot(self) -> None:
        """Start the robots of the last snapshot (on the estimator's worker, once it is built)."""
        path = self.state_dir / SNAPSHOT_NAME
        if path.exists():
            n = restore_snapshot(self.feed, path, time.monotonic() * self.cfg.estimator.clock_scale)
            log.info("snapshot_restored", robots=n)

    def _reload(self) -> None:
        self.notifier.notify(reloading=1, monotonic_usec=int(time.monotonic() * 1e6))
        try:
            new = load_config(self.config_path, self.overrides)
        except ConfigError as exc:
            log.error("reload_failed_keeping_old_config", error=str(exc), unlimited=True)
            self.notifier.notify(ready=1)
            return
        setup_logging(new.log.level, new.log.format, new.log.levels)
        self.cfg.radio = new.radio
        self.link.driver.cfg = new.radio
        self.cfg.registry = new.registry
        self.registry.stale_after_s = new.registry.stale_after_s
        self.registry.offline_after_s = new.registry.offline_after_s
        self.cfg.server.default_watch_hz = new.server.default_watch_hz
        self.cfg.server.stall_timeout_s = new.server.stall_timeout_s
        restart = [
            k for k in ("serial", "estimator", "state") if getattr(new, k) != getattr(self.cfg, k)
        ]
        if restart:
            log.warning("reload_restart_required", sections=restart)
        log.info("reloaded", restart_required=restart)
        self.notifier.notify(ready=1)

    # --- wiring --------------------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        if self.journal:
            self.journal.write(time.monotonic_ns(), data)

    def _on_phase(self, status: str) -> None:
        self.notifier.notify(status=f"{status}; robots: {len(self.registry.robots)}")

    def _publish_poses(self, poses: list[dict[str, Any]]) -> None:
        """Called on the estimator's worker thread: to the bus on the loop (``PoseHandover``)."""
        self.handover.publish(poses)

    def _record_history(self, ev: PosesEstimated) -> None:
        if self.history is not None:  # each at its wall time: now, less its age
            self.history.record(ev.poses, time.time(), self.cfg.estimator.clock_scale)

    def _link_state(self, robot: int) -> str:
        link = self.registry.robots.get(robot)
        return self.registry.state(link, time.monotonic()) if link else "offline"

    async def _zone_links_loop(self) -> None:
        """Robots gone offline leave their zones (``SiteService.check_links``)."""
        while True:
            await asyncio.sleep(ZONE_LINK_CHECK_S)
            self.site.check_links()

    async def _history_loop(self) -> None:
        assert self.history is not None
        while True:
            await asyncio.sleep(self.cfg.history.batch_interval_s)
            self.history.flush()

    # --- housekeeping --------------------------------------------------------------------
    async def _notify_loop(self) -> None:
        period = self.notifier.watchdog_interval_s() or 5.0
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            serial_ok = self.link.phase != Phase.RUNNING or now - self.link.last_progress < max(
                WATCHDOG_PROGRESS_S, 2 * self.cfg.radio.ping_interval_s
            )
            estimator_ok = (
                self.feed.phase == "compiling" or now - self.feed.heartbeat < WATCHDOG_PROGRESS_S
            )
            if serial_ok and estimator_ok and self.notifier.watchdog_interval_s():
                self.notifier.notify(watchdog=1)
            if self.journal:
                self.journal.flush()

    async def _snapshot_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.state.snapshot_interval_s)
            await asyncio.get_running_loop().run_in_executor(None, self._write_snapshot)

    def _write_snapshot(self) -> None:
        path = self.state_dir / SNAPSHOT_NAME
        try:
            write_snapshot(self.feed, path)
        except OSError as exc:
            with contextlib.suppress(OSError):  # a partial temporary file only takes room
                path.with_suffix(".tmp").unlink()
            self.disk.failed("snapshot", exc, str(path))
        else:
            self.disk.ok("snapshot", str(path))

    def _check_snapshot_age(self) -> None:
        """A snapshot older than the journal's last write (its writes failed, or the daemon
        was killed between two) restores poses older than the last data: say so."""
        snap, journal = self.state_dir / SNAPSHOT_NAME, self.state_dir / JOURNAL_NAME
        try:
            behind = journal.stat().st_mtime - snap.stat().st_mtime
        except OSError:
            return  # one of them is missing: nothing to compare
        if behind > 0:
            log.warning("snapshot_stale", path=str(snap), behind_journal_s=round(behind, 1))


def counter_sources(d: Daemon) -> dict[str, Callable[[], Any]]:
    """STATUS ``counters``: each part's counters, read when asked."""
    return {
        "link": lambda: dict(d.link.counters),
        "parser": d.link.parser_counters,
        "client": d.link.client_counters,
        "pipeline": d.pipeline.counters.to_json,
        "registry": d.registry.totals,
        "feed": lambda: {
            **d.feed.counters.to_json(),
            "depth": d.feed.depth(),
            "backlog_s": d.feed.backlog_s(),
        },
        "estimator": lambda: vars(d.feed.est.counters) | {} if d.feed.ready else {},
        "server": lambda: {**d.server.counters, "clients": len(d.server.clients)},
        "bus": lambda: d.bus.counters.to_json(),
        "state": d.disk.report,
        "network": d.network.report,
    }


@dataclass
class Outputs:
    """The outputs beyond the socket (None: not configured), started after the socket and
    closed after it."""

    mqtt: Any = None
    metrics: Any = None
    web: Any = None
    foxglove: Any = None

    async def start(self) -> None:
        for out in (self.metrics, self.web, self.foxglove):
            if out is not None:
                await out.start()

    async def close(self, steps: StopSteps | None = None) -> None:
        """Close each output; one that fails to close is logged and the others still close."""
        steps = steps or StopSteps()
        for name in ("web", "foxglove", "metrics"):
            out = getattr(self, name)
            if out is not None:
                try:
                    await steps.run(name, out.close())
                except Exception as exc:
                    log.warning("output_close_failed", output=name, error=repr(exc))


async def cancel_and_wait(
    tasks: list[asyncio.Task[Any]], tries: int = STOP_CANCEL_TRIES, wait_s: float = 1.0
) -> list[str]:
    """Cancel ``tasks`` and wait for them, cancelling again those still running after
    ``wait_s`` (at most ``tries`` times); the names of any that never ended, logged.

    Python 3.11's ``asyncio.wait_for`` returns its result instead of raising when the
    cancellation and the awaited reply come together (fixed in 3.12): a task in a loop of
    requests, the radio link's health check, then goes on as if never cancelled."""
    for _ in range(tries):
        pending = [t for t in tasks if not t.done()]
        if not pending:
            break
        for t in pending:
            t.cancel()
        await asyncio.wait(pending, timeout=wait_s)
    for t in tasks:
        if t.done() and not t.cancelled():
            t.exception()  # retrieved: ended with an error or a swallowed cancel, not logged twice
    stuck = [t.get_name() for t in tasks if not t.done()]
    if stuck:
        log.warning("stop_tasks_stuck", tasks=stuck, tries=tries)
    return stuck


class StopSteps:
    """The daemon's shutdown, step by step: a step slower than ``SLOW_STOP_STEP_S`` is logged
    with its name (systemd kills the daemon after ``TimeoutStopSec``: the log says where the
    time went)."""

    def __init__(self) -> None:
        self.t0 = self.mark = time.monotonic()

    def done(self, name: str) -> None:
        """The step ``name`` ended now (it began where the last one ended)."""
        now = time.monotonic()
        if now - self.mark > SLOW_STOP_STEP_S:
            log.warning("stop_step_slow", step=name, seconds=round(now - self.mark, 3))
        self.mark = now

    async def run(self, name: str, step: Awaitable[Any]) -> None:
        """Await ``step`` and end the step ``name`` (see :meth:`done`)."""
        try:
            await step
        finally:
            self.done(name)

    def total(self) -> float:
        return time.monotonic() - self.t0


def build_outputs(
    cfg: DaemonConfig,
    state: DaemonState,
    bus: StateBus,
    feed: EstimatorFeed,
    supervisor: Supervisor,
) -> Outputs:
    """Each configured output, a bus subscriber in its own module, its counters in STATUS."""
    out = Outputs()
    if cfg.mqtt is not None:
        from gateway.outputs.mqtt import MqttBridge

        mqtt = out.mqtt = MqttBridge(cfg.mqtt, state, bus, cfg.estimator.name)
        state.counter_sources["mqtt"] = lambda: {
            **mqtt.report(),
            "task_restarts": supervisor.restarts["mqtt"],
        }
    if cfg.metrics is not None:
        from gateway.outputs.metrics import MetricsServer

        out.metrics = MetricsServer(
            cfg.metrics,
            state,
            feed.counters.latency_hist,
            latency_parts=feed.counters.parts_hist,
        )
        state.counter_sources["metrics"] = out.metrics.report
    if cfg.web is not None:
        from gateway.outputs.web import WebMap

        out.web = WebMap(cfg.web, state, bus)
        state.counter_sources["web"] = out.web.report
    if cfg.foxglove is not None or cfg.record is not None:
        from gateway.outputs.foxglove.output import FoxgloveOutput

        out.foxglove = FoxgloveOutput(cfg.foxglove, cfg.record, state, bus, feed.fleet_now)
        state.counter_sources["foxglove"] = out.foxglove.report
    return out


def log_loop_exception(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
    """asyncio's unhandled errors (e.g. "Future exception was never retrieved" from a client
    library on a broker loss) as one structlog event, the exception's text included."""
    exc = context.get("exception")
    log.warning(
        "asyncio_unhandled",
        message=context.get("message"),
        error=f"{type(exc).__name__}: {exc}" if exc is not None else None,
        where=repr(context.get("future") or context.get("task") or context.get("handle"))[:200],
    )


def _socket_activation_fd() -> int | None:
    if os.environ.get("LISTEN_PID") == str(os.getpid()) and int(os.environ.get("LISTEN_FDS", 0)):
        return 3
    return None


def run_daemon(cfg: DaemonConfig, config_path: str | None, overrides: dict[str, Any]) -> int:
    from gateway.network.store import StateFileError

    setup_logging(cfg.log.level, cfg.log.format, cfg.log.levels)
    # `kill -USR2 <pid>` (`systemctl kill -s USR2 zigloc`): every thread's stack to stderr
    # (the journal), for a daemon that hangs; it goes on running.
    faulthandler.register(signal.SIGUSR2, all_threads=True)

    async def main() -> int:
        try:
            daemon = Daemon(cfg, config_path, overrides)
        except (StateFileError, SurveyError) as exc:  # one line, before anything is opened
            print(f"zigloc: {exc}", file=sys.stderr, flush=True)
            return 2
        return await daemon.run()

    return asyncio.run(main())


def surveyed_map(cfg: DaemonConfig) -> dict[int, Any]:
    """The ``[map] landmarks`` file read: landmark id -> (position (2,) m, covariance (2,2)
    m^2); empty without one. Raises ``SurveyError`` naming the file and line."""
    if cfg.map.landmarks is None:
        return {}
    return load_survey(cfg.map.landmarks, cfg.map.default_sigma_m)


def range_limits(cfg: DaemonConfig, surveyed: dict[int, Any]) -> RangeLimits:
    """The pipeline's range limits (SPEC.md 5) from the configuration: the range sensor's
    ``max_range_m``, and the surveyed anchors unless ranges to unsurveyed ones are mapped."""
    rs = cfg.estimator.filter_config().range_sensor
    anchors = frozenset(surveyed) if surveyed and rs.unsurveyed == "error" else None
    return RangeLimits(max_range_m=rs.max_range_m, anchors=anchors)
