"""``zigloc run``: the long-running gateway daemon (asyncio). It owns all I/O.

Tasks: the serial link (open with capped exponential backoff forever, probe, start the network,
watch health, recover), the socket server, the estimator worker thread (fed through a bounded
queue), a snapshot writer, and the systemd notifier (READY, STATUS, WATCHDOG only while the
serial and estimator loops make progress). SIGTERM/SIGINT stop gracefully; SIGHUP re-reads the
config and applies what can change live (log levels, watch rate, timeouts), else reports
``restart_required``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from pathlib import Path
from typing import Any

import serial
import serial_asyncio_fast
import structlog

from gateway.api.server import PROTO_MAJOR, PROTO_MINOR, RELEASE, Client, Server
from gateway.config import ConfigError, DaemonConfig, load_config
from gateway.core.pipeline import Pipeline
from gateway.core.registry import Registry
from gateway.estimator.fastslam import warm_up as warm_up_estimator
from gateway.logs import setup_logging
from gateway.radio.at_client import AtClient, AtCommandError, AtTimeout
from gateway.radio.znp_client import ZnpClient, ZnpTimeout
from gateway.radio.znp_session import (
    SKIP_BOOTLOADER_BURST,
    Phase,
    RadioInfo,
    SessionError,
    probe,
    start_network,
)
from gateway.runtime.feed import EstimatorFeed
from gateway.runtime.journal import Journal
from gateway.runtime.notify import Notifier

log = structlog.get_logger("zigloc.daemon")

BOOT_TOGGLE_STEP_S = 0.15  # DTR/RTS sequence step (zigpy-znp's timing)
WATCHDOG_PROGRESS_S = 60.0  # a loop silent this long stops WATCHDOG=1
SNAPSHOT_NAME = "snapshot.json"
JOURNAL_NAME = "raw.journal"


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
        self.started = time.monotonic()
        self.phase = Phase.DISCONNECTED
        self.status_text = "starting"
        self.radio = RadioInfo()
        self.client: ZnpClient | AtClient | None = None
        self.registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
        self.server = Server(cfg.server, self._handle_request)
        self.feed = EstimatorFeed(
            cfg.estimator.filter_config(),
            cfg.estimator.name,
            cfg.estimator.queue_size,
            self._publish_poses,
            cfg.estimator.publish_hz,
        )
        self.feed.fleet_now = lambda: time.monotonic() * cfg.estimator.clock_scale
        self.feed.robot_time = self._robot_time
        self.pipeline = Pipeline(
            self.registry,
            self.feed,
            cfg.estimator.clock_scale,
            on_reset=self._on_reset_ind,
            on_link=self._broadcast_link,
        )
        self.notifier = Notifier()
        self.state_dir = Path(cfg.state.state_dir)
        self.journal = (
            Journal(
                self.state_dir / JOURNAL_NAME, cfg.state.journal_max_bytes, cfg.state.journal_files
            )
            if cfg.state.journal
            else None
        )
        self.counters: dict[str, int] = {
            "port_opens": 0,
            "port_open_failures": 0,
            "port_lost": 0,
            "startups": 0,
            "startup_failures": 0,
            "resets_seen": 0,
            "recoveries": 0,
            "pings_failed": 0,
        }
        self._stop = asyncio.Event()
        self._restart_session = asyncio.Event()
        self._last_serial_progress = time.monotonic()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.parser_totals: dict[str, int] = {}
        self.at_info: dict[str, Any] = {}

    def _robot_time(self, rid: int, t: float) -> float | None:
        link = self.registry.robots.get(rid)
        if link is None or link.clock.offset is None:
            return None
        return t - link.clock.offset

    # --- lifecycle -----------------------------------------------------------------------
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._loop.add_signal_handler(sig, self._stop.set)
        self._loop.add_signal_handler(signal.SIGHUP, self._reload)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        restored = (
            self.feed.restore(
                self.state_dir / SNAPSHOT_NAME, time.monotonic() * self.cfg.estimator.clock_scale
            )
            if (self.state_dir / SNAPSHOT_NAME).exists()
            else 0
        )
        # Compile/load the estimator's kernels now, not on the first robot message (a stall
        # there would fill the queue); on a new machine this is the slow part of start-up.
        warm_s = await asyncio.to_thread(warm_up_estimator)
        log.info("estimator_kernels_ready", seconds=round(warm_s, 2))
        self.feed.start()
        listen_fd = _socket_activation_fd()
        try:
            await self.server.start(listen_fd)
        except (OSError, ValueError) as exc:
            log.error("server_start_failed", error=str(exc), unlimited=True)
            self.feed.stop()
            return 1
        log.info(
            "daemon_started",
            socket=self.server.addresses,
            device=self.cfg.serial.device,
            estimator=self.cfg.estimator.name,
            restored_robots=restored,
            pid=os.getpid(),
        )
        self.notifier.notify(ready=1, status="radio: connecting")
        tasks = [
            asyncio.create_task(self._link_loop(), name="link"),
            asyncio.create_task(self._notify_loop(), name="notify"),
            asyncio.create_task(self._snapshot_loop(), name="snapshot"),
        ]
        await self._stop.wait()
        log.info("daemon_stopping")
        self.notifier.notify(stopping=1)
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self.client and self.client.transport:
            self.client.transport.close()
        self.feed.stop()
        self._write_snapshot()
        if self.journal:
            self.journal.close()
        await self.server.close()
        log.info("daemon_stopped")
        return 0

    def stop(self) -> None:
        self._stop.set()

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

    # --- serial link ---------------------------------------------------------------------
    async def _open(self) -> ZnpClient | AtClient:
        s = self.cfg.serial
        loop = asyncio.get_running_loop()

        def make() -> ZnpClient | AtClient:
            if self.cfg.radio.protocol == "at":
                return AtClient(
                    lambda ev: self.pipeline.handle_at(ev, time.monotonic()),
                    on_lost=self._on_port_lost,
                    on_bytes=self._on_bytes,
                )
            return ZnpClient(
                self.pipeline_areq, on_lost=self._on_port_lost, on_bytes=self._on_bytes
            )

        if s.device.startswith("socket://"):
            host, _, port = s.device[len("socket://") :].rpartition(":")
            transport, client = await loop.create_connection(make, host, int(port))
        else:
            transport, client = await serial_asyncio_fast.create_serial_connection(
                loop, make, s.device, baudrate=s.baudrate, rtscts=s.rtscts, exclusive=s.exclusive
            )
        try:
            await asyncio.wait_for(client.connected.wait(), 5.0)
        except TimeoutError:
            transport.close()
            raise OSError("serial transport did not come up within 5 s") from None
        if not s.device.startswith("socket://") and s.boot_toggle:
            await self._boot_toggle(client)
        return client

    async def _boot_toggle(self, client: ZnpClient) -> None:
        """(DTR, RTS) = (F,F), (F,T), (F,F): bootloader-entry-avoiding toggle; a pty refuses."""
        ser = getattr(client.transport, "serial", None)
        if ser is None:
            return
        for dtr, rts in ((False, False), (False, True), (False, False)):
            try:
                ser.dtr, ser.rts = dtr, rts
            except (OSError, serial.SerialException):
                return
            await asyncio.sleep(BOOT_TOGGLE_STEP_S)

    def _on_bytes(self, data: bytes) -> None:
        self._last_serial_progress = time.monotonic()
        if self.journal:
            self.journal.write(time.monotonic_ns(), data)

    def _on_port_lost(self, exc: Exception | None) -> None:
        self.counters["port_lost"] += 1
        log.warning("port_lost", error=str(exc) if exc else "closed")

    def pipeline_areq(self, frame: Any, dec: Any) -> None:
        self.pipeline.handle(frame, dec, time.monotonic())

    def _on_reset_ind(self, fields: dict[str, Any]) -> None:
        self.counters["resets_seen"] += 1
        if self.phase == Phase.RUNNING:
            log.warning("coordinator_reset_detected", reason=fields.get("reason"))
            self._restart_session.set()

    async def _link_loop(self) -> None:
        s = self.cfg.serial
        backoff = s.reconnect_min_s
        while True:
            self._set_phase(Phase.DISCONNECTED, "radio: connecting")
            try:
                self.client = await self._open()
                self.counters["port_opens"] += 1
            except (OSError, serial.SerialException, ValueError) as exc:
                self.counters["port_open_failures"] += 1
                log.warning(
                    "port_open_failed",
                    device=s.device,
                    error=str(exc),
                    retry_in_s=round(backoff, 2),
                )
                self._set_phase(
                    Phase.DISCONNECTED, f"radio: disconnected, retrying in {backoff:.0f}s"
                )
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, s.reconnect_max_s)
                continue
            client = self.client
            try:
                await self._session(client)
                backoff = s.reconnect_min_s
            except SessionError as exc:
                self.counters["startup_failures"] += 1
                log.error("session_failed", error=str(exc))
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, s.reconnect_max_s)
            except ConnectionError as exc:
                log.warning("session_port_lost", error=str(exc))
            finally:
                self._merge_parser(client)
                if client.transport:
                    client.transport.close()
                self._broadcast_device(False)
                self.client = None
            await asyncio.sleep(min(backoff, 0.2))

    def _merge_parser(self, client: ZnpClient | AtClient) -> None:
        for k, v in client.parser.counters.items():
            self.parser_totals[k] = self.parser_totals.get(k, 0) + v
        client.parser.__init__()  # type: ignore[misc]

    async def _at_session(self, client: AtClient) -> None:
        """AT transport: AT -> OK, version, network state; then ping with AT."""
        cfg = self.cfg.radio
        while True:
            self._set_phase(Phase.PROBING, "radio: probing (AT)")
            try:
                await client.command("", timeout=cfg.probe_ping_timeout_s * 4)
                ver = await client.command("VER", query=True)
                net = await client.command("NETINFO", query=True)
            except (AtTimeout, AtCommandError) as exc:
                raise SessionError(f"AT probe: {exc}") from None
            self._restart_session.clear()
            fw = ver[0].fields.get("firmware") if ver else None
            self.radio = RadioInfo()
            self.at_info = {"firmware": fw, **(net[0].fields if net else {})}
            self._radio_up("radio: up (AT)", protocol="at", **self.at_info)
            if not await self._at_health(client):
                return

    def _radio_up(self, status: str, **info: Any) -> None:
        """The start-up finished (either transport): count it, say so, tell watchers."""
        self.counters["startups"] += 1
        self._set_phase(Phase.RUNNING, status)
        log.info("coordinator_up", **info)
        self._broadcast_device(True)

    async def _quiet_period(self, client: ZnpClient | AtClient) -> bool:
        """Wait up to one ping interval; True = the radio reset (re-run start-up).
        Raises ConnectionError when the port goes away."""
        lost = asyncio.ensure_future(client.closed.wait())
        restart = asyncio.ensure_future(self._restart_session.wait())
        done, pending = await asyncio.wait(
            {lost, restart},
            timeout=self.cfg.radio.ping_interval_s,
            return_when=asyncio.FIRST_COMPLETED,
        )
        for p in pending:
            p.cancel()
        if lost in done:
            raise ConnectionError("serial port closed")
        if restart in done:
            self._broadcast_device(False)
            return True
        return False

    async def _at_health(self, client: AtClient) -> bool:
        """True = re-run the AT start-up (module rebooted), False = reopen the port."""
        cfg = self.cfg.radio
        failures = 0
        while True:
            if await self._quiet_period(client):
                return True
            if time.monotonic() - client.last_frame_at < cfg.ping_interval_s:
                continue
            try:
                # The health ping asks for the network state, not just "AT": a module that
                # rebooted without us hearing +BOOT still answers AT but has no network.
                net = await client.command("NETINFO", query=True, timeout=cfg.sreq_timeout_s)
                failures = 0
                if not net or net[0].fields.get("role") != "COORD":
                    log.warning("at_network_down_restarting")
                    return True
            except AtCommandError:
                return True
            except AtTimeout:
                failures += 1
                self.counters["pings_failed"] += 1
                if failures >= cfg.max_failed_pings:
                    self.counters["recoveries"] += 1
                    return False

    async def _session(self, client: ZnpClient | AtClient) -> None:
        if isinstance(client, AtClient):
            await self._at_session(client)
            return
        while True:
            self._set_phase(Phase.PROBING, "radio: probing")
            self.radio = await probe(client, self.cfg.radio)
            self._set_phase(Phase.STARTING, "radio: starting network")
            self._restart_session.clear()
            await start_network(client, self.cfg.radio, self.radio)
            self._radio_up("radio: up", **self.radio.to_json())
            if not await self._health(client):
                return

    async def _health(self, client: ZnpClient) -> bool:
        """Watch the radio; True = re-run start-up on this port, False = reopen the port."""
        cfg = self.cfg.radio
        failures = 0
        while True:
            if await self._quiet_period(client):
                return True
            if time.monotonic() - client.last_frame_at < cfg.ping_interval_s:
                failures = 0
                continue
            try:
                await client.request("SYS_PING", timeout=cfg.sreq_timeout_s)
                failures = 0
                self._last_serial_progress = time.monotonic()
                continue
            except ZnpTimeout:
                failures += 1
                self.counters["pings_failed"] += 1
                log.warning("radio_ping_failed", failures=failures)
            if failures < cfg.max_failed_pings:
                continue
            self.counters["recoveries"] += 1
            self._set_phase(Phase.RECOVERING, "radio: not answering, recovering")
            self._broadcast_device(False)
            return await self._recover(client)

    async def _recover(self, client: ZnpClient) -> bool:
        """Recovery ladder: skip-boot burst + ping, soft reset; False = reopen the port."""
        cfg = self.cfg.radio
        client.write_raw(SKIP_BOOTLOADER_BURST)
        await asyncio.sleep(min(0.5, cfg.skip_bootloader_wait_s))
        try:
            await client.request("SYS_PING", timeout=cfg.probe_ping_timeout_s * 2)
            return True
        except ZnpTimeout:
            pass
        w = client.expect("SYS_RESET_IND")
        client.send("SYS_RESET_REQ", type=1)
        try:
            await client.wait(w, min(cfg.startup_timeout_s, 5.0))
            return True
        except ZnpTimeout:
            log.error("radio_unresponsive_reopening_port")
            return False

    def _set_phase(self, phase: Phase, status: str) -> None:
        if phase != self.phase:
            log.info("radio_phase", phase=phase.value)
        self.phase = phase
        self.status_text = status
        n = len(self.registry.robots)
        self.notifier.notify(status=f"{status}; robots: {n}")

    # --- publishing ----------------------------------------------------------------------
    def _publish_poses(self, poses: list[dict[str, Any]]) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.server.broadcast, poses)

    def _broadcast_link(self, obj: dict[str, Any]) -> None:
        self.server.broadcast([obj], kind="link")

    def _broadcast_device(self, up: bool) -> None:
        self.server.broadcast([{**self._device(), "activated": up}], kind="device")

    def _device(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "class": "DEVICE",
            "path": self.cfg.serial.device,
            "protocol": self.cfg.radio.protocol,
            "activated": self.phase == Phase.RUNNING,
            "phase": self.phase.value,
        }
        d.update(self.radio.to_json())
        if self.cfg.radio.protocol == "at":
            d.update({k: v for k, v in self.at_info.items() if v is not None})
        return d

    # --- request handling ----------------------------------------------------------------
    def _handle_request(self, c: Client, req: dict[str, Any]) -> list[dict[str, Any]]:
        cls = req["class"]
        now = time.monotonic()
        if cls == "VERSION":
            return [
                {
                    "class": "VERSION",
                    "release": RELEASE,
                    "rev": RELEASE,
                    "proto_major": PROTO_MAJOR,
                    "proto_minor": PROTO_MINOR,
                }
            ]
        if cls == "STATUS":
            return [self.status()]
        if cls == "DEVICES":
            return [{"class": "DEVICES", "devices": [self._device()]}]
        if cls == "ROBOTS":
            return [{"class": "ROBOTS", "robots": self.registry.snapshot(now)}]
        if cls == "POSES":
            return [{"class": "POSES", "poses": self.feed.current_poses()}]
        if cls == "MAP":
            return [{"class": "MAP", "frame": "world", "landmarks": self.feed.landmark_map()}]
        if cls == "POLL":
            poses = self.feed.current_poses()
            robots = self.registry.snapshot(now)
            return [
                {
                    "class": "POLL",
                    "time": round(time.time(), 3),
                    "active": sum(1 for r in robots if r["state"] == "online"),
                    "poses": poses,
                    "robots": robots,
                }
            ]
        if cls == "WATCH":
            enable = bool(req.get("enable", True))
            c.watch = enable
            robots = req.get("robots")
            c.robots = {int(r) for r in robots} if robots else None
            rate = float(req.get("rate", self.cfg.server.default_watch_hz))
            if not 0 < rate <= 1000:
                raise ValueError("rate must be in (0, 1000] Hz")
            c.min_gap = 1.0 / rate
            events = req.get("events", ["pose", "link"])
            c.want_pose, c.want_link = "pose" in events, "link" in events
            out: list[dict[str, Any]] = [
                {
                    "class": "WATCH",
                    "enable": enable,
                    "rate": rate,
                    "events": list(events),
                    **({"robots": sorted(c.robots)} if c.robots else {}),
                },
                {"class": "DEVICES", "devices": [self._device()]},
            ]
            if enable:
                out += [
                    p
                    for p in self.feed.current_poses()
                    if c.robots is None or p["robot"] in c.robots
                ]
            return out
        raise ValueError(f"unhandled class {cls}")

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        states: dict[str, int] = {"online": 0, "stale": 0, "offline": 0}
        for r in self.registry.snapshot(now):
            states[r["state"]] += 1
        parser = dict(self.parser_totals)
        if self.client:
            for k, v in self.client.parser.counters.items():
                parser[k] = parser.get(k, 0) + v
        pc = self.pipeline.counters
        return {
            "class": "STATUS",
            "release": RELEASE,
            "uptime_s": round(now - self.started, 1),
            "phase": self.phase.value,
            "status": self.status_text,
            "device": self._device(),
            "estimator": self.cfg.estimator.name,
            "robots": states,
            "counters": {
                "link": dict(self.counters),
                "parser": parser,
                "client": self._client_counters(),
                "pipeline": {
                    "af_messages": pc.af_messages,
                    "robot_errors": pc.robot_errors,
                    "duplicates_dropped": pc.duplicates_dropped,
                    "other_endpoint": pc.other_endpoint,
                    "unhandled": pc.unhandled,
                    "resets": pc.resets,
                    "errors_by_field": pc.errors_by_field,
                },
                "registry": self.registry.totals(),
                "feed": {**self.feed.counters.to_json(), "depth": self.feed.depth()},
                "estimator": vars(self.feed.est.counters) | {},
                "server": {**self.server.counters, "clients": len(self.server.clients)},
            },
        }

    def _client_counters(self) -> dict[str, int]:
        c = self.client
        if isinstance(c, ZnpClient):
            return {
                "frames_in": c.counters.frames_in,
                "frames_out": c.counters.frames_out,
                "timeouts": c.counters.timeouts,
                "unexpected": c.counters.unexpected,
                "undecodable": c.counters.undecodable,
            }
        if isinstance(c, AtClient):
            return {"frames_in": c.counters["lines_in"], **c.counters}
        return {}

    # --- housekeeping --------------------------------------------------------------------
    async def _notify_loop(self) -> None:
        period = self.notifier.watchdog_interval_s() or 5.0
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            serial_ok = self.phase != Phase.RUNNING or now - self._last_serial_progress < max(
                WATCHDOG_PROGRESS_S, 2 * self.cfg.radio.ping_interval_s
            )
            estimator_ok = now - self.feed.heartbeat < WATCHDOG_PROGRESS_S
            if serial_ok and estimator_ok and self.notifier.watchdog_interval_s():
                self.notifier.notify(watchdog=1)
            if self.journal:
                self.journal.flush()

    async def _snapshot_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.state.snapshot_interval_s)
            await asyncio.get_running_loop().run_in_executor(None, self._write_snapshot)

    def _write_snapshot(self) -> None:
        try:
            self.feed.snapshot(self.state_dir / SNAPSHOT_NAME)
        except OSError as exc:
            log.warning("snapshot_failed", error=str(exc))


def _socket_activation_fd() -> int | None:
    if os.environ.get("LISTEN_PID") == str(os.getpid()) and int(os.environ.get("LISTEN_FDS", 0)):
        return 3
    return None


def run_daemon(cfg: DaemonConfig, config_path: str | None, overrides: dict[str, Any]) -> int:
    setup_logging(cfg.log.level, cfg.log.format, cfg.log.levels)
    return asyncio.run(Daemon(cfg, config_path, overrides).run())
