"""The live web map: the page at ``/`` and its WebSocket at ``/ws`` (aiohttp, on the daemon's
event loop), a subscriber of the state bus. Off unless ``[web]`` is configured (``zigloc demo``
turns it on); loopback unless ``allow_remote``.

On connect a browser gets the full state with the socket API's own objects (``VERSION``,
``STATUS``, ``ROBOTS``, ``MAP``, the current ``POSE`` of every robot), then the stream: ``POSE``
(at most ``pose_hz`` per robot, latest wins), ``LINK``, ``DEVICE``, ``SIGHTING`` (a robot saw
another), and once a second ``STATUS``, ``ROBOTS`` (link state ages), ``MAP`` and, where a
simulator knows it, ``TRUTH``. Each browser has a bounded queue (``OutboundQueue``): a slow one
loses superseded poses, never the daemon's time. The page and its assets are package data
(``web_static/``): no CDN, no build step.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from importlib.resources import files
from typing import Any

import structlog
from aiohttp import WSMsgType, web

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.api.listener import ListenerLimits, serve
from gateway.api.watch import Subscription, WatchPolicy
from gateway.config import WebConfig
from gateway.core.addresses import is_loopback, parse_host_port
from gateway.core.bus import (
    DeviceChanged,
    PosesEstimated,
    RobotJoined,
    RobotSighted,
    StateBus,
    ZoneCrossed,
)
from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.web")

STATE_PERIOD_S = 1.0  # STATUS, ROBOTS and MAP pushed this often
TRUTH_PERIOD_S = 0.2  # TRUTH (simulators only) this often: ghosts keep up with the robots
SEND_TIMEOUT_S = 5.0  # a browser whose socket does not drain this long is closed
STATIC = files("gateway.outputs") / "web_static"
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
WEB_COUNTERS = ("connections", "disconnects", "messages_sent", "dropped", "stalled")


class Browser(Subscription):
    def __init__(self, ws: web.WebSocketResponse, cfg: WebConfig) -> None:
        super().__init__(cfg.client_queue, cfg.pose_hz)
        self.ws = ws
        self.set_policy(WatchPolicy(enable=True, rate_hz=cfg.pose_hz, events=["pose", "link"]))
        self.wake = asyncio.Event()


async def _truth(path: str, at: float | None) -> dict[str, Any] | None:
    """Ask a fake coordinator's control socket for the true poses (``truth [T]``)."""
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_unix_connection(path), 1.0)
    except (OSError, TimeoutError):
        return None
    try:
        writer.write(f"truth {at:.3f}\n".encode() if at is not None else b"truth\n")
        line = await asyncio.wait_for(reader.readline(), 1.0)
        reply = json.loads(line)
        return schema.truth_object(reply.get("t"), reply.get("robots", {}))
    except (OSError, TimeoutError, ValueError):
        return None
    finally:
        writer.close()


class WebMap:
    def __init__(self, cfg: WebConfig, state: GatewayState, bus: StateBus) -> None:
        self.cfg = cfg
        self.state = state
        self.browsers: set[Browser] = set()
        self.counters = Counters(WEB_COUNTERS)
        self.address = ""
        self.limits = ListenerLimits(cfg.max_connections, cfg.header_timeout_s)
        self._server: asyncio.Server | None = None
        self._runner: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None
        self._last_pose: dict[int, dict[str, Any]] = {}  # newest published POSE per robot
        bus.subscribe(
            "web", self._on_event, PosesEstimated, RobotJoined, DeviceChanged, RobotSighted
        )
        bus.subscribe("web", self._on_zone, ZoneCrossed)

    # --- bus subscriber ------------------------------------------------------------------
    def _on_event(self, ev: Any) -> None:
        if isinstance(ev, PosesEstimated):
            objs = list(ev.poses)
            for p in objs:
                self._last_pose[p["robot"]] = p
        elif isinstance(ev, RobotJoined):
            objs = [schema.link_object(ev.robot)]
        elif isinstance(ev, DeviceChanged):
            objs = [ev.device]
        else:
            objs = [schema.sighting_object(ev.robot, list(ev.seen))]
        self._fan_out(objs)

    def _on_zone(self, ev: ZoneCrossed) -> None:
        self._fan_out([schema.zone_event_object(ev), self.state.site_object()])

    def _fan_out(self, objs: list[dict[str, Any]]) -> None:
        now = time.monotonic()
        for b in self.browsers:
            for o in objs:
                b.queue.put(o, now if o.get("class") == "POSE" else None)
            b.wake.set()

    def report(self) -> dict[str, Any]:
        dropped = self.counters["dropped"] + sum(b.queue.dropped for b in self.browsers)
        return {
            **self.counters,
            "dropped": dropped,
            "browsers": len(self.browsers),
            "listener": self.limits.report(),
        }

    # --- HTTP ----------------------------------------------------------------------------
    async def start(self) -> None:
        host, port = parse_host_port(self.cfg.listen)
        if not self.cfg.allow_remote and not is_loopback(host):
            raise ValueError(
                f"web.listen {self.cfg.listen!r} is not loopback; set "
                "web.allow_remote = true to bind another address"
            )
        app = web.Application(middlewares=[self.limits.middleware])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/site/plan", self._plan)
        app.router.add_get("/history", self._history)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        self._server = await serve(self._runner, host, port, self.limits)
        self.address = f"{host}:{self._server.sockets[0].getsockname()[1]}"
        self._ticker = asyncio.create_task(self._tick(), name="web-state")
        log.info("web_map_listening", url=f"http://{self.address}/")

    async def close(self) -> None:
        if self._ticker:
            self._ticker.cancel()
        for b in list(self.browsers):
            with contextlib.suppress(Exception):
                await b.ws.close()
        if self._server is not None:
            self._server.close()
        if self._runner:
            await self._runner.cleanup()
        if self._server is not None:
            for t in list(self.limits.open):
                t.abort()
            await self._server.wait_closed()

    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(text=(STATIC / "index.html").read_text(), content_type="text/html")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        suffix = name[name.rfind(".") :] if "." in name else ""
        res = STATIC / name
        if "/" in name or suffix not in CONTENT_TYPES or not res.is_file():
            raise web.HTTPNotFound()
        return web.Response(text=res.read_text(), content_type=CONTENT_TYPES[suffix])

    async def _plan(self, request: web.Request) -> web.Response:
        """The floor plan's image file (``[site] floorplan``), as configured."""
        plan = self.state.site_object().get("floorplan")
        site = getattr(self.state, "site", None)
        if plan is None or site is None or site.plan is None:
            raise web.HTTPNotFound()
        data = await asyncio.to_thread(site.plan.path.read_bytes)
        return web.Response(body=data, content_type=plan["media_type"])

    async def _history(self, request: web.Request) -> web.Response:
        """``HISTORY`` over HTTP for the page's time scrubber: the query string's ``at``,
        ``robot``, ``from``, ``to`` as the socket request takes them; ``span=1`` adds the
        oldest and newest stored times."""
        req: dict[str, Any] = dict(request.query)
        try:
            reply = await asyncio.to_thread(self.state.history, req)
        except (ValueError, TypeError) as exc:
            return web.json_response(schema.error_object(str(exc)), status=400)
        return web.json_response(reply)

    # --- one browser ---------------------------------------------------------------------
    def _full_state(self) -> list[dict[str, Any]]:
        return [
            schema.version_object(),
            self.state.status(),
            schema.robots_object(self.state.robots()),
            schema.map_object(self.state.landmarks()),
            self.state.site_object(),
            *self.state.poses(),
        ]

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0)
        await ws.prepare(request)
        b = Browser(ws, self.cfg)
        for o in self._full_state():
            b.queue.put(o)
        self.browsers.add(b)
        self.counters["connections"] += 1
        writer = asyncio.create_task(self._writer(b))
        try:
            async for msg in ws:  # the page sends nothing we need; read to see it close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.browsers.discard(b)
            self.counters["disconnects"] += 1
            self.counters["dropped"] += b.queue.dropped
            writer.cancel()
        return ws

    async def _writer(self, b: Browser) -> None:
        b.wake.set()
        while not b.ws.closed:
            await b.wake.wait()
            b.wake.clear()
            objs, wake_in = b.queue.take(time.monotonic())
            if wake_in is not None:
                asyncio.get_running_loop().call_later(wake_in, b.wake.set)
            if not objs:
                continue
            try:
                await asyncio.wait_for(
                    b.ws.send_str(json.dumps(objs, separators=(",", ":"))), SEND_TIMEOUT_S
                )
                self.counters["messages_sent"] += len(objs)
            except TimeoutError:
                self.counters["stalled"] += 1
                await b.ws.close()
                return
            except (ConnectionError, RuntimeError):
                return

    async def _tick(self) -> None:
        n = 0
        while True:
            await asyncio.sleep(TRUTH_PERIOD_S)
            n += 1
            if not self.browsers:
                continue
            objs: list[dict[str, Any]] = []
            if n % round(STATE_PERIOD_S / TRUTH_PERIOD_S) == 0:
                objs += [
                    self.state.status(),
                    schema.robots_object(self.state.robots()),
                    schema.map_object(self.state.landmarks()),
                    self.state.site_object(),
                ]
            if self.cfg.truth_control:
                # The truth at the newest estimate's instant on the robots' clock (the sim's
                # robots share one clock), so the page compares like with like.
                times = [p["robot_time"] for p in self._latest_poses() if "robot_time" in p]
                truth = await _truth(self.cfg.truth_control, max(times) if times else None)
                if truth is not None:
                    objs.append(truth)
            if objs:
                self._fan_out(objs)

    def _latest_poses(self) -> list[dict[str, Any]]:
        return list(self._last_pose.values())
