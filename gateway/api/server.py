"""The local socket API: newline-delimited JSON (gpsd-like), or msgpack for programs.

On connect the server sends a ``VERSION`` object. Requests are JSON objects with a ``class``
(``VERSION``, ``STATUS``, ``DEVICES``, ``ROBOTS``, ``POSES``, ``MAP``, ``POLL``, ``WATCH``), or that
class as a bare word (``status``) for typing into socat. A client whose first byte is a msgpack
map gets msgpack both ways. Every reply carries ``class``; errors are ``ERROR`` objects.

Each client has a bounded queue: the latest ``POSE`` per robot replaces an older unsent one,
other objects drop oldest-first (counted). A writer whose output does not drain within
``stall_timeout_s`` is disconnected; no client can slow another or the daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import structlog

from gateway.config import ServerConfig

log = structlog.get_logger("zigloc.server")

PROTO_MAJOR = 1
PROTO_MINOR = 0
RELEASE = "0.1.0"
REQUEST_CLASSES = ("VERSION", "STATUS", "DEVICES", "ROBOTS", "POSES", "MAP", "POLL", "WATCH")


class Client:
    def __init__(self, cid: int, writer: asyncio.StreamWriter, cfg: ServerConfig) -> None:
        self.id = cid
        self.writer = writer
        self.cfg = cfg
        self.msgpack = False
        self.watch = False
        self.robots: set[int] | None = None
        self.want_pose = True
        self.want_link = True
        self.min_gap = 1.0 / cfg.default_watch_hz
        self.last_sent: dict[int, float] = {}
        self.poses: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.other: deque[dict[str, Any]] = deque()
        self.dropped = 0
        self.wake = asyncio.Event()
        self.last_request = time.monotonic()
        self.closed = False

    def enqueue(self, obj: dict[str, Any]) -> None:
        if self.closed:
            return
        if obj.get("class") == "POSE":
            rid = obj["robot"]
            if rid in self.poses:
                self.dropped += 1  # superseded by a newer pose: latest wins
            self.poses[rid] = obj
            self.poses.move_to_end(rid)
        else:
            if len(self.other) >= self.cfg.client_queue:
                self.other.popleft()
                self.dropped += 1
            self.other.append(obj)
        self.wake.set()

    def encode(self, obj: dict[str, Any]) -> bytes:
        if self.msgpack:
            return msgpack.packb(obj, use_bin_type=True)
        return (json.dumps(obj, separators=(",", ":")) + "\n").encode()


class Server:
    def __init__(
        self, cfg: ServerConfig, handler: Callable[[Client, dict[str, Any]], list[dict[str, Any]]]
    ):
        self.cfg = cfg
        self.handler = handler
        self.clients: dict[int, Client] = {}
        self._next = 0
        self.servers: list[asyncio.Server] = []
        self.counters = {
            "connections": 0,
            "rejected_full": 0,
            "stalled": 0,
            "bad_requests": 0,
            "overlong": 0,
            "dropped_messages": 0,
            "idle_closed": 0,
        }
        self.last_accept_tick = time.monotonic()
        self.addresses: list[str] = []
        self._bound_path: Path | None = None  # ours to remove (not a socket systemd passed us)

    async def start(self, sock_fd: int | None = None) -> None:
        if sock_fd is not None:  # systemd socket activation
            import socket

            s = socket.socket(fileno=sock_fd)
            self.servers.append(await asyncio.start_unix_server(self._accept, sock=s))
            self.addresses.append(f"fd:{sock_fd}")
        elif self.cfg.socket:
            path = Path(self.cfg.socket)
            path.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            srv = await asyncio.start_unix_server(
                self._accept, str(path), limit=self.cfg.max_line_bytes
            )
            os.chmod(path, self.cfg.socket_mode)
            self._bound_path = path
            self.servers.append(srv)
            self.addresses.append(str(path))
        if self.cfg.tcp:
            host, _, port = self.cfg.tcp.rpartition(":")
            host = host.strip("[]") or "127.0.0.1"
            if not self.cfg.allow_remote and not _is_loopback(host):
                raise ValueError(
                    f"server.tcp {self.cfg.tcp!r} is not loopback; set "
                    "server.allow_remote = true to bind another address"
                )
            srv = await asyncio.start_server(
                self._accept, host, int(port), limit=self.cfg.max_line_bytes
            )
            self.servers.append(srv)
            self.addresses.append(f"{host}:{srv.sockets[0].getsockname()[1]}")

    async def close(self) -> None:
        for s in self.servers:
            s.close()
        for c in list(self.clients.values()):
            c.closed = True
            c.writer.close()
        if self._bound_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self._bound_path.unlink()

    def broadcast(self, objs: list[dict[str, Any]], kind: str = "pose") -> None:
        """Fan out to watching clients; never awaits (queues only)."""
        now = time.monotonic()
        for c in self.clients.values():
            if not c.watch:
                continue
            for o in objs:
                rid = o.get("robot")
                if c.robots is not None and rid is not None and rid not in c.robots:
                    continue
                if o.get("class") == "POSE":
                    if not c.want_pose:
                        continue
                    if now - c.last_sent.get(rid, -1e9) < c.min_gap:
                        c.poses[rid] = o  # keep the newest; the writer sends it when due
                        c.wake.set()
                        continue
                elif not c.want_link:
                    continue
                c.enqueue(o)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.last_accept_tick = time.monotonic()
        if len(self.clients) >= self.cfg.max_clients:
            self.counters["rejected_full"] += 1
            writer.write(b'{"class":"ERROR","message":"too many clients"}\n')
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.drain(), 1.0)
            writer.close()
            return
        self._next += 1
        c = Client(self._next, writer, self.cfg)
        self.clients[c.id] = c
        self.counters["connections"] += 1
        wtask = asyncio.create_task(self._writer(c))
        c.enqueue(self.handler(c, {"class": "VERSION"})[0])
        try:
            await self._reader(c, reader)
        finally:
            c.closed = True
            self.clients.pop(c.id, None)
            self.counters["dropped_messages"] += c.dropped
            wtask.cancel()
            with contextlib.suppress(Exception):
                writer.close()

    async def _reader(self, c: Client, reader: asyncio.StreamReader) -> None:
        unpacker: msgpack.Unpacker | None = None
        first = True
        while not c.closed:
            timeout = None if c.watch else self.cfg.idle_timeout_s
            try:
                if unpacker is not None:
                    chunk = await asyncio.wait_for(reader.read(4096), timeout)
                    if not chunk:
                        return
                    unpacker.feed(chunk)
                    for obj in unpacker:
                        self._request(c, obj if isinstance(obj, dict) else {"class": obj})
                    continue
                if first:
                    head = await asyncio.wait_for(reader.read(1), timeout)
                    if not head:
                        return
                    first = False
                    if head[0] in range(0x80, 0x90) or head[0] in (0xDE, 0xDF):
                        c.msgpack = True
                        unpacker = msgpack.Unpacker(
                            raw=False, max_buffer_size=self.cfg.max_line_bytes * 4
                        )
                        unpacker.feed(head)
                        for obj in unpacker:
                            self._request(c, obj)
                        continue
                    rest = await asyncio.wait_for(_read_line(reader), timeout)
                    line = head + rest if rest is not None else None
                else:
                    line = await asyncio.wait_for(_read_line(reader), timeout)
                if line is None:
                    raise ValueError("overlong")
                if not line:
                    return
            except TimeoutError:
                self.counters["idle_closed"] += 1
                return
            except (ValueError, asyncio.LimitOverrunError):
                self.counters["overlong"] += 1
                c.enqueue(_error(f"request longer than {self.cfg.max_line_bytes} bytes"))
                continue
            except (ConnectionError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
                return
            if len(line) > self.cfg.max_line_bytes:
                self.counters["overlong"] += 1
                c.enqueue(_error(f"request longer than {self.cfg.max_line_bytes} bytes"))
                continue
            text = line.decode("utf-8", errors="replace").strip()
            if not text:
                continue
            try:
                obj = json.loads(text) if text.startswith("{") else {"class": text}
            except json.JSONDecodeError as exc:
                self.counters["bad_requests"] += 1
                c.enqueue(_error(f"malformed JSON: {exc.msg} at column {exc.colno}"))
                continue
            self._request(c, obj)

    def _request(self, c: Client, obj: Any) -> None:
        c.last_request = time.monotonic()
        if not isinstance(obj, dict) or not isinstance(obj.get("class"), str):
            self.counters["bad_requests"] += 1
            c.enqueue(_error('a request is a JSON object with a "class"'))
            return
        cls = obj["class"].strip().lstrip("?").upper()
        if cls not in REQUEST_CLASSES:
            self.counters["bad_requests"] += 1
            c.enqueue(
                _error(
                    f"Unrecognized request '{obj['class']}'; one of " + ", ".join(REQUEST_CLASSES)
                )
            )
            return
        try:
            replies = self.handler(c, {**obj, "class": cls})
        except (ValueError, TypeError, KeyError) as exc:
            self.counters["bad_requests"] += 1
            replies = [_error(f"bad {cls} request: {exc}")]
        for r in replies:
            c.enqueue(r)

    async def _writer(self, c: Client) -> None:
        w = c.writer
        try:
            while not c.closed:
                await c.wake.wait()
                c.wake.clear()
                now = time.monotonic()
                out = bytearray()
                while c.other:
                    out += c.encode(c.other.popleft())
                due = [rid for rid in c.poses if now - c.last_sent.get(rid, -1e9) >= c.min_gap]
                for rid in due:
                    out += c.encode(c.poses.pop(rid))
                    c.last_sent[rid] = now
                if c.poses:  # some poses are not due yet: come back when the first is
                    nxt = min(c.last_sent.get(r, now) + c.min_gap for r in c.poses)
                    asyncio.get_running_loop().call_later(max(0.0, nxt - now), c.wake.set)
                if not out:
                    continue
                w.write(bytes(out))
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


def _error(message: str) -> dict[str, Any]:
    return {"class": "ERROR", "message": message}


async def _read_line(reader: asyncio.StreamReader) -> bytes | None:
    """One line (b"" at EOF); None for a line over the reader's limit, dropped whole."""
    overlong = False
    while True:
        try:
            line = await reader.readuntil(b"\n")
        except asyncio.IncompleteReadError as exc:
            return None if overlong else exc.partial
        except asyncio.LimitOverrunError as exc:
            overlong = True
            await reader.readexactly(exc.consumed)
            if "is found" in str(exc):  # the separator is next: drop it, the line is over
                await reader.readexactly(1)
                return None
            continue
        return None if overlong else line


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
