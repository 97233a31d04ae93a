"""The daemon's side of the ZigBee network: the keeper the ZNP start-up asks (zigloc's network
in the state directory, the newest backup, ``--form-new``), backups on every start and every
change of the network, robot bindings, the ``[network] allow`` list, and permit-join.

A node outside ``allow`` that joins is asked to leave (ZDO_MGMT_LEAVE_REQ), counted and logged.
A device joining or leaving schedules a backup (at most one per ``BACKUP_DEBOUNCE_S``).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import structlog

from gateway.api.schema import RELEASE
from gateway.config import DaemonConfig
from gateway.core.bindings import Bindings
from gateway.core.bus import NodeJoined, RobotLeft, StateBus
from gateway.core.counters import Counters
from gateway.network.settings import NetworkSettings
from gateway.network.store import NetworkStore
from gateway.radio.forming import ask_to_leave, permit_join
from gateway.radio.znp_client import ZnpClient, ZnpRpcError, ZnpTimeout

log = structlog.get_logger("zigloc.network")

BACKUP_DEBOUNCE_S = 2.0  # joins come in bursts; one backup after the burst
NV_TIMEOUT_S = 6.0  # an NV read of a busy CC2530 (it also forwards every robot's frames)
BACKUP_RETRIES = 3
# Bindings made within this long are written in one file write (a fleet's first frames bind
# every robot within a second; one write each, with its fsync, held the event loop 9 ms a robot).
BINDINGS_SAVE_DELAY_S = 0.2
LEAVE_REPEAT_S = 5.0  # a join is announced twice (TC_DEV_IND, END_DEVICE_ANNCE): ask once
NETWORK_COUNTERS = (
    "formed",
    "restored",
    "resumed",
    "backups_written",
    "backup_failures",
    "join_announcements",
    "refused_nodes",
    "leave_requests",
    "permit_join_requests",
)


class NetworkManager:
    """Implements ``gateway.radio.forming.NetworkKeeper`` for the daemon."""

    def __init__(self, cfg: DaemonConfig, bus: StateBus, client: Any) -> None:
        n = cfg.network
        self.form_new = n.form_new
        self.channel = n.channel
        self.scan_channels = tuple(n.scan_channels)
        self.margin = n.frame_counter_margin
        # Background NV reads give up fast: they share the one SREQ slot with the health ping.
        self.nv_timeout_s = cfg.radio.sreq_timeout_s
        self.allow = set(n.allow) if n.allow is not None else None
        self.store = NetworkStore(cfg.state.state_dir, f"zigloc@{RELEASE}", n.backups_kept)
        self._ours = self.store.load_network()  # StateFileError: the daemon stops, one line
        self.store.writing_onto()  # ... and so does an unreadable forming record
        self._bindings_due: dict[int, dict[str, Any]] | None = None  # not yet written
        self._bindings_timer: asyncio.TimerHandle | None = None
        self.bindings = Bindings(self.store.load_bindings(), self._save_bindings)
        self.current: NetworkSettings | None = None
        self.stack: dict[str, Any] = {}
        self.counters = Counters(NETWORK_COUNTERS)
        self._client = client  # () -> the ZnpClient of the running session, or None
        self._backup_task: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._asked: dict[str, float] = {}  # IEEE -> loop time it was asked to leave
        bus.subscribe("network", self._on_joined, NodeJoined)
        bus.subscribe("network", self._on_left, RobotLeft)

    # --- the keeper ------------------------------------------------------------------------
    def ours(self) -> NetworkSettings | None:
        return self._ours

    def latest_backup(self) -> NetworkSettings | None:
        return self.store.latest_backup()

    def writing_onto(self) -> str | None:
        return self.store.writing_onto()

    def begin_writing(self, coordinator_ieee: str, action: str) -> None:
        self.store.begin_writing(coordinator_ieee, action)

    def adopt(self, s: NetworkSettings, action: str, stack: dict[str, Any]) -> None:
        """The coordinator runs ``s`` (formed, restored or resumed): keep it, back it up."""
        self.counters[{"form": "formed", "restore": "restored"}.get(action, "resumed")] += 1
        if action in ("form", "restore") or self._ours is None:
            self.store.save_network(s, stack)
        self.store.end_writing()
        self._ours, self.current, self.stack = s, s, stack
        for d in s.devices:
            if d.nwk is not None:
                self.bindings.learn(d.nwk, d.ieee)
        self._write_backup()
        log.info("network_up", action=action, **s.public())

    # --- backups ---------------------------------------------------------------------------
    def _write_backup(self) -> None:
        if self.current is None:
            return
        try:
            path = self.store.write_backup(self.current, self.stack)
            self.counters["backups_written"] += 1
            log.info("backup_written", path=str(path), devices=len(self.current.devices))
        except OSError as exc:
            self.counters["backup_failures"] += 1
            log.error("backup_failed", error=str(exc))

    def _schedule_backup(self) -> None:
        if self._backup_task is None or self._backup_task.done():
            self._backup_task = asyncio.get_running_loop().create_task(self._backup_later())

    async def _backup_later(self) -> None:
        from gateway.radio.forming import struct_alignment
        from gateway.radio.znp_nv import NvAccess, read_network

        for attempt in range(BACKUP_RETRIES):
            await asyncio.sleep(BACKUP_DEBOUNCE_S * (attempt + 1))
            client = self._client()
            if client is None or self.current is None:
                continue
            z3 = bool(self.stack.get("zstack", {}).get("version", 1.2) > 1.2)
            t = self.nv_timeout_s
            try:
                aligned = await struct_alignment(client, t)
                s = await read_network(NvAccess(client, z3, aligned, t))
            except (ZnpTimeout, ZnpRpcError, ConnectionError) as exc:
                log.warning("backup_read_failed", error=str(exc), attempt=attempt + 1)
                continue
            if s is not None and s.same_network(self.current):
                self.current = s
                self._write_backup()
            return

    async def backup_now(self) -> dict[str, Any]:
        """A fresh backup document of the running network (``zigloc backup``, socket BACKUP)."""
        from gateway.network.backup import to_backup
        from gateway.radio.forming import struct_alignment
        from gateway.radio.znp_nv import NvAccess, read_network

        client = self._client()
        if client is None or self.current is None:
            raise ValueError("the coordinator is not running a network zigloc keeps")
        z3 = bool(self.stack.get("zstack", {}).get("version", 1.2) > 1.2)
        aligned = await struct_alignment(client, NV_TIMEOUT_S)
        s = await read_network(NvAccess(client, z3, aligned, NV_TIMEOUT_S))
        if s is None:
            raise ValueError("the coordinator holds no network")
        self.current = s
        self._write_backup()
        return to_backup(s, f"zigloc@{RELEASE}", self.stack)

    # --- joins, leaves, permit-join --------------------------------------------------------
    def _on_joined(self, ev: NodeJoined) -> None:
        self.counters["join_announcements"] += 1
        if self.allow is not None and ev.ieee.lower() not in self.allow:
            now = asyncio.get_running_loop().time()
            if now - self._asked.get(ev.ieee, -LEAVE_REPEAT_S) < LEAVE_REPEAT_S:
                return
            self._asked[ev.ieee] = now
            self.counters["refused_nodes"] += 1
            log.warning("node_not_allowed_asking_to_leave", nwk=f"0x{ev.nwk:04x}", ieee=ev.ieee)
            self._spawn(self._ask_to_leave(ev.nwk, ev.ieee))
            return
        if self._client() is not None:  # joins during start-up are in its own backup
            self._schedule_backup()

    def _on_left(self, ev: RobotLeft) -> None:
        if self._client() is not None:
            self._schedule_backup()

    async def _ask_to_leave(self, nwk: int, ieee: str) -> None:
        client = self._client()
        if client is None:
            return
        self.bindings.forget(nwk)
        try:
            await ask_to_leave(client, nwk, ieee)
            self.counters["leave_requests"] += 1
        except (ZnpTimeout, ZnpRpcError, ConnectionError) as exc:
            log.warning("leave_request_failed", nwk=f"0x{nwk:04x}", error=str(exc))

    async def permit_join(self, seconds: int) -> dict[str, Any]:
        client: ZnpClient | None = self._client()
        if client is None:
            raise ValueError("the radio is not running")
        await permit_join(client, seconds)
        self.counters["permit_join_requests"] += 1
        log.warning("permit_join", seconds=seconds)
        return {"permit_join": seconds}

    async def network_map(self) -> dict[str, Any]:
        """The map from every router's LQI table (socket NETWORK, ``zigloc network``)."""
        from gateway.network.topology import build_map, to_graphviz
        from gateway.radio.forming import walk_lqi

        client = self._client()
        if client is None or self.current is None:
            raise ValueError("the radio is not running")
        tables, unreachable = await walk_lqi(client)
        robots = {b["ieee"]: r for r, b in self.bindings.robots.items()}
        net = build_map(tables, self.current.coordinator_ieee, robots, unreachable)
        net["graphviz"] = to_graphviz(net)
        return net

    def _spawn(self, coro: Any) -> None:
        t = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    def _save_bindings(self, b: dict[int, dict[str, Any]]) -> None:
        """Write the bindings ``BINDINGS_SAVE_DELAY_S`` after the first of a burst of changes
        (at once without an event loop)."""
        self._bindings_due = b
        if self._bindings_timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self._write_bindings()
            return
        self._bindings_timer = loop.call_later(BINDINGS_SAVE_DELAY_S, self._write_bindings)

    def _write_bindings(self) -> None:
        self._bindings_timer = None
        b, self._bindings_due = self._bindings_due, None
        if b is None:
            return
        try:
            self.store.save_bindings(b)
        except OSError as exc:
            log.error("bindings_save_failed", error=str(exc))

    def report(self) -> dict[str, Any]:
        return {**self.counters.to_json(), "bindings": self.bindings.counters.to_json()}

    def close(self) -> None:
        if self._bindings_timer is not None:
            self._bindings_timer.cancel()
        self._write_bindings()
        for t in list(self._tasks):
            t.cancel()
        if self._backup_task is not None:
            with contextlib.suppress(Exception):
                self._backup_task.cancel()
