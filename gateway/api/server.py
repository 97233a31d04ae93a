"""The local socket API server (asyncio): Unix socket, optional loopback TCP.

Wire format in ``gateway.api.codec``, replies in ``gateway.api.handlers``, pacing in
``gateway.api.watch``. The server subscribes to the state bus: poses, robots joining and the
radio going up or down are streamed to watching clients. Each client has a bounded queue
(latest ``POSE`` per robot wins, other objects drop oldest-first, counted); a writer whose
output does not drain within ``stall_timeout_s`` is disconnected, so no client can slow
another or the daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import os
import socket
import time
from pathlib import Path
from typing import Any

import structlog

from gateway.api import schema
from gateway.api.codec import BadRequest, Request, RequestDecoder, encode
from gateway.api.handlers import GatewayState, handle
from gateway.api.watch import Subscription
from gateway.config import ServerConfig
from gateway.core.addresses import is_loopback, parse_host_port
from gateway.core.bus import DeviceChanged, PosesEstimated, RobotJoined, StateBus, ZoneCrossed
from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.server")

READ_CHUNK_BYTES = 4096
REJECT_DRAIN_S = 1.0  # time given to a rejected client to read why

SERVER_COUNTERS = (
    "connections",
    "rejected_full",
    "stalled",
    "bad_requests",
    "overlong",
    "dropped_messages",
    "idle_closed",
    "internal_errors",
)


class Client(Subscription):
    def __init__(self, cid: int, writer: asyncio.StreamWriter, cfg: ServerConfig) -> None:
        super().__init__(cfg.client_queue, cfg.default_watch_hz)
        self.id = cid
        self.writer = writer
        self.decoder = RequestDecoder(cfg.max_line_bytes)
        self.wake = asyncio.Event()
        self.last_request = time.monotonic()
        self.closed = False

    @property
    def watch(self) -> bool:
        return self.policy.enable

    def send(self, obj: dict[str, Any]) -> None:
        if not self.closed:
            self.queue.put(obj)
            self.wake.set()


class Server:
    def __init__(self, cfg: ServerConfig, state: GatewayState, bus: StateBus) -> None:
        self.cfg = cfg
        self.state = state
        self.clients: dict[int, Client] = {}
        self._next = 0
        self.servers: list[asyncio.Server] = []
        self.counters = Counters(SERVER_COUNTERS)
        self.last_accept_tick = time.monotonic()
        self.addresses: list[str] = []
        self._bound_path: Path | None = None  # ours to remove (not a socket systemd passed us)
        self._pending: set[asyncio.Task[None]] = set()  # requests waiting for the radio
        bus.subscribe("socket", self._on_poses, PosesEstimated)
        bus.subscribe("socket", self._on_joined, RobotJoined)
        bus.subscribe("socket", self._on_device, DeviceChanged)
        bus.subscribe("socket", self._on_zone, ZoneCrossed)

    # --- bus subscriber ------------------------------------------------------------------
    def _on_poses(self, ev: PosesEstimated) -> None:
        self.broadcast(list(ev.poses))

    def _on_joined(self, ev: RobotJoined) -> None:
        self.broadcast([schema.link_object(ev.robot)])

    def _on_device(self, ev: DeviceChanged) -> None:
        self.broadcast([ev.device])

    def _on_zone(self, ev: ZoneCrossed) -> None:
        self.broadcast([schema.zone_event_object(ev)])

    def broadcast(self, objs: list[dict[str, Any]]) -> None:
        """Fan out to watching clients; never awaits (queues only)."""
        now = time.monotonic()
        for c in self.clients.values():
            if c.offer(objs, now):
                c.wake.set()

    # --- listening -----------------------------------------------------------------------
    async def start(self, sock_fd: int | None = None) -> None:
        if sock_fd is not None:  # systemd socket activation
            s = socket.socket(fileno=sock_fd)
            self.servers.append(await asyncio.start_unix_server(self._accept, sock=s))
            self.addresses.append(f"fd:{sock_fd}")
        elif self.cfg.socket:
            path = Path(self.cfg.socket)
            path.parent.mkdir(parents=True, exist_ok=True)
            if _answers(path):  # a live daemon: never take its socket away
                raise OSError(f"{path}: another zigloc daemon is serving on this socket")
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # a stale socket left by a crash
            srv = await asyncio.start_unix_server(self._accept, str(path))
            os.chmod(path, self.cfg.socket_mode_bits)
            self._bound_path = path
            self.servers.append(srv)
            self.addresses.append(str(path))
        if self.cfg.tcp:
            host, port = parse_host_port(self.cfg.tcp)
            if not self.cfg.allow_remote and not is_loopback(host):
                raise ValueError(
                    f"server.tcp {self.cfg.tcp!r} is not loopback; set "
                    "server.allow_remote = true to bind another address"
                )
            srv = await asyncio.start_server(self._accept, host, port)
            self.servers.append(srv)
            self.addresses.append(f"{host}:{srv.sockets[0].getsockname()[1]}")

    async def close(self) -> None:
        """Stop listening; remove the socket file only if this server bound it."""
        for s in self.servers:
            s.close()
        for c in list(self.clients.values()):
            c.closed = True
            c.writer.close()
        if self._bound_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self._bound_path.unlink()

    # --- one connection ------------------------------------------------------------------
    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.last_accept_tick = time.monotonic()
        if len(self.clients) >= self.cfg.max_clients:
            self.counters["rejected_full"] += 1
            writer.write(encode(schema.error_object("too many clients"), False))
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.drain(), REJECT_DRAIN_S)
            writer.close()
            return
        self._next += 1
        c = Client(self._next, writer, self.cfg)
        self.clients[c.id] = c
        self.counters["connections"] += 1
        wtask = asyncio.create_task(self._writer(c))
        c.send(schema.version_object())
        try:
            await self._reader(c, reader)
        finally:
            c.closed = True
            self.clients.pop(c.id, None)
            self.counters["dropped_messages"] += c.queue.dropped
            wtask.cancel()
            with contextlib.suppress(Exception):
                writer.close()

    async def _reader(self, c: Client, reader: asyncio.StreamReader) -> None:
        while not c.closed:
            timeout = None if c.watch else self.cfg.idle_timeout_s
            try:
                chunk = await asyncio.wait_for(reader.read(READ_CHUNK_BYTES), timeout)
            except TimeoutError:
                self.counters["idle_closed"] += 1
                return
            except ConnectionError:
                return
            items = c.decoder.feed(chunk) if chunk else c.decoder.finish()
            for item in items:
                if c.closed:  # dropped (stalled) meanwhile: its remaining requests go unanswered
                    return
                if isinstance(item, BadRequest):
                    self.counters[item.counter] += 1
                    c.send(schema.error_object(item.message))
                    continue
                self._request(c, item)
                await asyncio.sleep(0)  # one request at a time: other clients are served between
            if not chunk:
                return

    def _request(self, c: Client, req: Request) -> None:
        c.last_request = time.monotonic()
        try:
            out = handle(self.state, c, req.cls, req.fields, self.cfg.default_watch_hz)
            if inspect.isawaitable(out):  # a request the radio answers: reply when it has
                task = asyncio.get_running_loop().create_task(self._later(c, req, out))
                self._pending.add(task)
                task.add_done_callback(self._pending.discard)
                return
            replies = out
        except (ValueError, TypeError, KeyError, OverflowError) as exc:
            self.counters["bad_requests"] += 1
            replies = [schema.error_object(f"bad {req.cls} request: {exc}")]
        except Exception as exc:  # a bug must cost one reply, not the connection or the log
            self.counters["internal_errors"] += 1
            log.error("request_failed", request=req.cls, error=repr(exc)[:200])
            replies = [schema.error_object(f"{req.cls} failed inside the daemon: {exc!r}"[:300])]
        for r in replies:
            c.send(r)

    async def _later(self, c: Client, req: Request, out: Any) -> None:
        try:
            replies = await out
        except (ValueError, TypeError, KeyError, OverflowError, TimeoutError) as exc:
            self.counters["bad_requests"] += 1
            replies = [schema.error_object(f"{req.cls} failed: {exc}")]
        except Exception as exc:  # the radio's errors (timeouts, RPC errors, a lost port)
            self.counters["internal_errors"] += 1
            log.error("request_failed", request=req.cls, error=repr(exc)[:200])
            replies = [schema.error_object(f"{req.cls} failed: {exc}"[:300])]
        for r in replies:
            c.send(r)

    async def _writer(self, c: Client) -> None:
        w = c.writer
        try:
            while not c.closed:
                await c.wake.wait()
                c.wake.clear()
                objs, wake_in = c.queue.take(time.monotonic())
                if wake_in is not None:  # some poses are not due yet: come back when one is
                    asyncio.get_running_loop().call_later(wake_in, c.wake.set)
                if not objs:
                    continue
                use_msgpack = bool(c.decoder.msgpack)
                w.write(b"".join(encode(o, use_msgpack) for o in objs))
                if not w.transport.get_write_buffer_size():
                    continue  # all sent at once: nothing to drain (no task, no timer)
                try:
                    await asyncio.wait_for(w.drain(), self.cfg.stall_timeout_s)
                except TimeoutError:
                    self.counters["stalled"] += 1
                    log.warning(
                        "client_stalled_disconnected",
                        client=c.id,
                        stall_timeout_s=self.cfg.stall_timeout_s,
                    )
                    c.closed = True
                    w.transport.abort()
                    return
        except (ConnectionError, asyncio.CancelledError):
            return


def _answers(path: Path) -> bool:
    """Whether something accepts connections on the Unix socket at ``path``."""
    if not path.exists():
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True
