"""``zigloc fake-coordinator``: a fake CC2530 on a pseudo-terminal or TCP, driven by a world.

The world clock starts when the host registers zigloc's endpoint (AF_REGISTER), so a replay
loses nothing to start-up; after that packets go out at ``t / speed``. Link impairments (loss,
duplication, reordering, latency) and faults (garbage, bad FCS, truncated frames, coordinator
reset, unplug, freeze, BUFFER_FULL, MAC failures) are applied on a schedule
(``--fault T:KIND[:ARG]``) or on command over the control socket (``--control PATH``: one
command a line, e.g. ``reset``, ``unplug 2``, ``truth``, ``stats``; answers are one JSON line).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from gateway.core.addresses import SOCKET_SCHEME
from gateway.fake.network_control import NetworkControl
from gateway.fake.nodes import Node, Nodes
from gateway.fake.radio import IEEE, FakeRadio
from gateway.fake.worlds import World
from gateway.fake.zstack import ZStackNv
from protocol.frame import encode_frame
from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_ENDPOINT

log = structlog.get_logger("zigloc.fake")

RADIO_TICKS_PER_S = 3125  # AF TimeStamp: 320 us per tick
CATCH_UP_YIELD_EVERY = 16  # packets sent back to back before the host's SREQs get a turn
FAULT_KINDS = (
    "garbage",
    "bad-fcs",
    "truncated",
    "reset",
    "unplug",
    "freeze",
    "buffer-full",
    "mac-failure",
)


@dataclass
class Impairments:
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0


@dataclass(order=True)
class Fault:
    at: float
    kind: str = field(compare=False)
    arg: float = field(default=0.0, compare=False)

    @classmethod
    def parse(cls, spec: str, timed: bool = True) -> Fault:
        parts = spec.replace(" ", ":").split(":")
        if timed:
            at, kind, arg = float(parts[0]), parts[1], float(parts[2]) if len(parts) > 2 else 0.0
        else:
            at, kind, arg = 0.0, parts[0], float(parts[1]) if len(parts) > 1 else 0.0
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; one of {', '.join(FAULT_KINDS)}")
        return cls(at, kind, arg)


class PtyPort:
    """The device side of a pseudo-terminal; ``--link`` keeps a symlink to the slave path."""

    def __init__(self, link: str | None) -> None:
        self.link = link
        self.master = -1
        self.slave = -1
        self.path = ""
        self._out = bytearray()
        self.on_data: Any = None

    def open(self) -> str:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)
        loop = asyncio.get_running_loop()
        loop.add_reader(self.master, self._readable)
        return self.path

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except OSError:
            return
        if data and self.on_data:
            self.on_data(data)

    def write(self, data: bytes) -> None:
        if self.master < 0:
            return
        self._out += data
        self._drain()

    def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except BlockingIOError:
                loop.add_writer(self.master, self._drain)
                return
            except OSError:
                self._out.clear()
                return
            del self._out[:n]
        with contextlib.suppress(Exception):
            loop.remove_writer(self.master)

    def close(self) -> None:
        loop = asyncio.get_running_loop()
        if self.master >= 0:
            loop.remove_reader(self.master)
            loop.remove_writer(self.master)
            os.close(self.master)
            os.close(self.slave)
        self.master = self.slave = -1
        self._out.clear()
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)


class TcpPort:
    """A serial-over-TCP coordinator (like ser2net): one host connection at a time."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.transport: asyncio.Transport | None = None
        self.server: asyncio.Server | None = None
        self.on_data: Any = None
        self.path = ""

    async def start(self) -> str:
        port = self

        class P(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                if port.transport is not None:
                    transport.close()
                    return
                port.transport = transport  # type: ignore[assignment]

            def data_received(self, data: bytes) -> None:
                if port.on_data:
                    port.on_data(data)

            def connection_lost(self, exc: Exception | None) -> None:
                port.transport = None

        self.server = await asyncio.get_running_loop().create_server(P, self.host, self.port)
        self.port = self.server.sockets[0].getsockname()[1]
        self.path = f"{SOCKET_SCHEME}{self.host}:{self.port}"
        return self.path

    def write(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.write(data)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.abort()
            self.transport = None


def control(path: str | Path, cmd: str, timeout: float = 10.0) -> dict[str, Any]:
    """Send one command to a running fake's control socket; return its JSON answer."""
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(cmd.encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


class FakeCoordinator:
    def __init__(
        self,
        world: World,
        speed: float = 1.0,
        bootloader: bool = False,
        product: int = 0,
        impairments: Impairments | None = None,
        faults: list[Fault] | None = None,
        seed: int = 0,
        link: str | None = None,
        tcp: tuple[str, int] | None = None,
        loop_world: bool = False,
        nv: ZStackNv | None = None,
        paired: bool = True,
    ) -> None:
        self.world = world
        self.speed = speed
        self.bootloader = bootloader
        self.product = product
        self.seed = seed
        self.imp = impairments or Impairments()
        self.faults = sorted(faults or [])
        self.rng = random.Random(seed)
        self.np_rng = np.random.default_rng(seed)
        # Channel energy (ED, 0-255) the coordinator measures: a 2.4 GHz band with Wi-Fi on some.
        energy_rng = random.Random(seed ^ 0xED)
        self.energies = {c: energy_rng.randrange(5, 200) for c in range(11, 27)}
        self.nodes = Nodes(lambda: self.radio, self._node_lqi, paired, seed)
        self.net = NetworkControl(self)
        self.radio = self.new_radio(nv or ZStackNv.blank(product != 0, IEEE, seed))
        self.port: PtyPort | TcpPort = TcpPort(*tcp) if tcp else PtyPort(link)
        self.port.on_data = self._from_host
        self.loop_world = loop_world
        self.world_t0: float | None = None  # loop time of world time ``epoch``
        self.stats: dict[str, int] = {
            k: 0
            for k in (
                "packets",
                "sent",
                "lost_injected",
                "duplicated",
                "reordered",
                "dropped_radio",
                "garbage_bytes",
                "bad_fcs_frames",
                "truncated_frames",
                "resets",
                "unplugs",
                "freezes",
            )
        }
        self.ready = asyncio.Event()
        self._held: list[bytes] = []
        self._stop = asyncio.Event()
        self.finished = asyncio.Event()

    def new_radio(self, nv: ZStackNv) -> FakeRadio:
        return FakeRadio(
            product=self.product,
            bootloader=self.bootloader,
            nv=nv,
            energies=self.energies,
            air=self.nodes,
        )

    def reopen_port(self) -> None:
        path = self.port.open() if isinstance(self.port, PtyPort) else self.port.path
        log.info("replugged", path=path)

    def count(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def _node_lqi(self, node: Node) -> int:
        t = self.world_time()
        if node.robot is None or t is None or node.robot not in self.world.truth:
            return 120
        return self.world.lqi(node.robot, t, self.np_rng)

    # --- host side -----------------------------------------------------------------------
    def _from_host(self, data: bytes) -> None:
        for delay, out in self.radio.receive(data):
            self._send_later(delay, out)
        if self.world_t0 is None and ZIGLOC_ENDPOINT in self.radio.endpoints:
            self.world_t0 = asyncio.get_running_loop().time()
            log.info("world_started", world=self.world.name, speed=self.speed)
            for frame in self.nodes.pair_world(self.world.robots):
                self.port.write(frame)

    def _send_later(self, delay: float, data: bytes) -> None:
        loop = asyncio.get_running_loop()
        if delay <= 0:
            self.port.write(data)
        else:
            loop.call_later(delay, self.port.write, data)

    # --- world side ----------------------------------------------------------------------
    def world_time(self) -> float | None:
        if self.world_t0 is None:
            return None
        return self.world.epoch + (asyncio.get_running_loop().time() - self.world_t0) * self.speed

    async def _world_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while self.world_t0 is None:
                await asyncio.sleep(0.01)
            for i, p in enumerate(self.world.packets):
                due = self.world_t0 + (p.t - self.world.epoch) / self.speed
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif i % CATCH_UP_YIELD_EVERY == 0:
                    await asyncio.sleep(0)  # behind schedule: still answer the host
                self._deliver(p.robot, p.payload, p.t)
            if not self.loop_world:
                break
            self.world_t0 = loop.time()
        self.finished.set()
        log.info("world_finished", **self.stats)

    def incoming_frame(self, node: Node, payload: bytes, lqi: int, ticks: int) -> bytes | None:
        """The AF_INCOMING_MSG of a frame from ``node`` (relayed by its parent, if any)."""
        assert node.nwk is not None
        return self.radio.incoming(
            node.nwk,
            lqi,
            payload,
            ticks,
            self.stats["packets"],
            ZIGLOC_ENDPOINT,
            ZIGLOC_CLUSTER_ID,
            mac_src=node.parent or None,
        )

    def _deliver(self, robot: int, payload: bytes, t: float) -> None:
        self.stats["packets"] += 1
        if self.imp.loss and self.rng.random() < self.imp.loss:
            self.stats["lost_injected"] += 1
            return
        node = self.nodes.robot(robot)
        if node.network is None and not self.nodes.paired:
            for f in self.nodes.try_join(node):
                self.port.write(f)
        why = self.nodes.uplink(node) if self.port_open else "port_closed"
        if why is not None:
            self.stats["dropped_radio"] += 1
            self.count(f"dropped_{why}")
            return
        ticks = int(t * RADIO_TICKS_PER_S)
        lqi = self.world.lqi(robot, t, self.np_rng)
        frame = self.incoming_frame(node, payload, lqi, ticks)
        if frame is None:
            self.stats["dropped_radio"] += 1
            self.count("dropped_no_endpoint")
            return
        copies = [frame]
        if self.imp.duplicate and self.rng.random() < self.imp.duplicate:
            copies.append(frame)
            self.stats["duplicated"] += 1
        if self.imp.reorder and self.rng.random() < self.imp.reorder:
            self._held.extend(copies)
            self.stats["reordered"] += 1
            return
        delay = self.imp.latency_s + (self.rng.random() * self.imp.jitter_s)
        for c in copies:
            self._send_later(delay, c)
            self.stats["sent"] += 1
        for h in self._held:
            self._send_later(delay, h)
            self.stats["sent"] += 1
        self._held.clear()
        self.net.after_delivery(robot, payload, lqi, ticks)

    @property
    def port_open(self) -> bool:
        if isinstance(self.port, PtyPort):
            return self.port.master >= 0
        return self.port.transport is not None

    # --- faults --------------------------------------------------------------------------
    async def inject(self, f: Fault) -> dict[str, Any]:
        log.warning("fault_injected", kind=f.kind, arg=f.arg)
        if f.kind == "garbage":
            n = int(f.arg or 64)
            junk = bytes(self.rng.choice([b for b in range(256) if b != 0xFE]) for _ in range(n))
            self.port.write(junk)
            self.stats["garbage_bytes"] += n
        elif f.kind == "bad-fcs":
            for _ in range(int(f.arg or 1)):
                good = bytearray(encode_frame(0x45, 0xC0, b"\x09"))
                good[-1] ^= 0x5A
                self.port.write(bytes(good))
                self.stats["bad_fcs_frames"] += 1
        elif f.kind == "truncated":
            for _ in range(int(f.arg or 1)):
                full = encode_frame(0x44, 0x81, bytes(30))
                self.port.write(full[: len(full) // 2])
                self.stats["truncated_frames"] += 1
                await asyncio.sleep(0.2)  # let the host's partial-frame timeout fire
        elif f.kind == "reset":
            for delay, out in self.radio.reset(reason=2):
                self._send_later(delay, out)
            self.stats["resets"] += 1
        elif f.kind == "unplug":
            self.port.close()
            self.stats["unplugs"] += 1
            await asyncio.sleep(f.arg or 1.0)
            self.radio = self.new_radio(self.radio.nv)  # flash survives a power cycle
            self.reopen_port()
        elif f.kind == "freeze":
            self.radio.faults.frozen = True
            self.stats["freezes"] += 1
            await asyncio.sleep(f.arg or 1.0)
            self.radio.faults.frozen = False
        elif f.kind == "buffer-full":
            self.radio.faults.buffer_full += int(f.arg or 1)
        elif f.kind == "mac-failure":
            self.radio.faults.mac_failures += int(f.arg or 1)
        return {"ok": True, "fault": f.kind}

    async def _fault_schedule(self) -> None:
        loop = asyncio.get_running_loop()
        while self.world_t0 is None:
            await asyncio.sleep(0.01)
        start = loop.time()
        for f in self.faults:
            delay = start + f.at - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            await self.inject(f)

    # --- control socket ------------------------------------------------------------------
    async def _control_client(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        try:
            while line := await reader.readline():
                cmd = line.decode(errors="replace").strip()
                try:
                    out = await self.command(cmd)
                except (ValueError, IndexError) as exc:
                    out = {"ok": False, "error": str(exc)}
                writer.write((json.dumps(out) + "\n").encode())
                await writer.drain()
        finally:
            writer.close()

    async def command(self, cmd: str) -> dict[str, Any]:
        if cmd == "truth" or cmd.startswith("truth "):
            # ``truth`` now, or ``truth T`` at T s after the world's start (a robot's clock).
            t = self.world_time() if cmd == "truth" else self.world.epoch + float(cmd.split()[1])
            if t is None:
                return {"ok": True, "t": None, "robots": {}}
            return {
                "ok": True,
                "t": t - self.world.epoch,
                "robots": {
                    str(r): [float(v) for v in self.world.pose(r, t)] for r in self.world.robots
                },
            }
        if cmd == "stats":
            return {
                "ok": True,
                **self.stats,
                "radio": self.radio.counters,
                "finished": self.finished.is_set(),
                "network": {k: v for k, v in self.nodes.stats.items()},
            }
        if cmd == "path":
            return {"ok": True, "path": self.port.path}
        if cmd == "energy":
            return {"ok": True, "energies": {str(c): e for c, e in self.energies.items()}}
        out = await self.net.command(cmd)
        if out is not None:
            return out
        return await self.inject(Fault.parse(cmd, timed=False))

    # --- run -----------------------------------------------------------------------------
    async def run(self, control: str | None = None, on_ready: Any = None) -> None:
        if isinstance(self.port, PtyPort):
            path = self.port.open()
        else:
            path = await self.port.start()
        servers = []
        if control:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(control)
            servers.append(await asyncio.start_unix_server(self._control_client, control))
        log.info(
            "fake_coordinator_ready",
            path=path,
            world=self.world.name,
            robots=self.world.robots,
            bootloader=self.bootloader,
        )
        if on_ready:
            on_ready(path)
        self.ready.set()
        tasks = [
            asyncio.create_task(self._world_loop()),
            asyncio.create_task(self._fault_schedule()),
        ]
        try:
            await self._stop.wait()
        finally:
            self.net.stop()
            for t in tasks:
                t.cancel()
            for s in servers:
                s.close()
            self.port.close()
            if control:
                with contextlib.suppress(FileNotFoundError):
                    Path(control).unlink()

    def stop(self) -> None:
        self._stop.set()
