"""The MQTT bridge: a subscriber of the state bus that publishes the gateway to a broker, in
zigbee2mqtt's conventions, with Home Assistant discovery. Off unless ``[mqtt]`` is configured.

Topics under ``<base>/<gateway_id>/`` (objects built by ``gateway.api.schema``):

- ``bridge/state`` ``{"state": "online"|"offline"}``, retained, QoS 1; ``offline`` is also the
  Last Will, and is published on a clean stop; ``online`` on every (re)connect;
- ``bridge/info`` and ``bridge/devices`` (the ``ROBOT`` list), retained, republished on change;
- ``bridge/event``: robot joined / left, invalid message, coordinator reset, radio up / down;
- ``robot_<id>``: pose and link, retained, at most ``pose_hz`` per robot (latest wins);
- ``robot_<id>/availability``, retained; ``map``, retained, at most every ``map_interval_s``;
- ``bridge/request/<name>`` -> ``bridge/response/<name>`` for ``health_check``, ``robots``,
  ``map``, ``snapshot``: ``{"status", "data" | "error", "transaction"}``.

Discovery (``<prefix>/<component>/zigloc_<gateway>/<object>/config``, retained) is published on
every connect and again when Home Assistant's birth message (``<prefix>/status`` = ``online``)
arrives: a broker restart without persistence, or a Home Assistant restart, loses nothing.

The bus callbacks only queue (bounded; latest pose per robot wins; drops counted): the serial
and estimator paths never wait for the broker. The connection is retried forever with capped
backoff; a broker that is down is logged once per change of state.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import time
from collections import deque
from typing import Any

import aiomqtt
import structlog

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.api.watch import OutboundQueue
from gateway.config import MqttConfig
from gateway.core.backoff import Backoff
from gateway.core.bus import (
    CoordinatorReset,
    DeviceChanged,
    InvalidMessage,
    PosesEstimated,
    RobotJoined,
    RobotLeft,
    StateBus,
)
from gateway.core.counters import Counters

log = structlog.get_logger("zigloc.mqtt")

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
LINK_POLL_S = 1.0  # how often robot availability and the device list are compared
RECONNECT_MIN_S = 0.5
MQTT_COUNTERS = (
    "connects",
    "connect_failures",
    "disconnects",
    "published",
    "publish_dropped",
    "requests",
    "bad_requests",
    "discovery_published",
    "birth_messages",
)
REQUESTS = ("health_check", "robots", "map", "snapshot")


def parse_url(url: str) -> tuple[str, str, int]:
    """``mqtt[s]://host[:port]`` -> (scheme, host, port)."""
    scheme, _, rest = url.partition("://")
    host, sep, port = rest.rstrip("/").rpartition(":")
    if not sep or not port.isdigit():
        host, port = rest.rstrip("/"), str(DEFAULT_PORTS[scheme])
    return scheme, host.strip("[]"), int(port)


class Topics:
    """Every topic of one gateway."""

    def __init__(self, cfg: MqttConfig) -> None:
        self.root = f"{cfg.base_topic}/{cfg.gateway_id}"
        self.state = f"{self.root}/bridge/state"
        self.info = f"{self.root}/bridge/info"
        self.devices = f"{self.root}/bridge/devices"
        self.event = f"{self.root}/bridge/event"
        self.request = f"{self.root}/bridge/request/"
        self.response = f"{self.root}/bridge/response/"
        self.map = f"{self.root}/map"
        self.prefix = cfg.discovery_prefix
        self.node = f"zigloc_{cfg.gateway_id}"

    def robot(self, rid: int) -> str:
        return f"{self.root}/robot_{rid}"

    def availability(self, rid: int) -> str:
        return f"{self.robot(rid)}/availability"

    def discovery(self, component: str, obj: str) -> str:
        return f"{self.prefix}/{component}/{self.node}/{obj}/config"


def discovery_configs(
    cfg: MqttConfig, topics: Topics, robot: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """Home Assistant MQTT discovery for one robot: topic -> retained config payload.

    A device per robot (``via_device`` the gateway) with a ``device_tracker`` (x, y, yaw and
    covariance as attributes), LQI, RSSI and battery sensors and a connectivity sensor.
    """
    rid = robot["robot"]
    gw = cfg.gateway_id
    state_topic = topics.robot(rid)
    base = {
        "availability": [
            {"topic": topics.state, "value_template": "{{ value_json.state }}"},
            {"topic": topics.availability(rid), "value_template": "{{ value_json.state }}"},
        ],
        "availability_mode": "all",
        "device": {
            "identifiers": [f"zigloc_{gw}_robot_{rid}"],
            "name": f"Robot {rid}",
            "manufacturer": "zigloc",
            "model": "ZigBee2530 robot node",
            "via_device": f"zigloc_{gw}_bridge",
            **({"sw_version": robot["firmware"]} if "firmware" in robot else {}),
        },
        "origin": {"name": "zigloc", "sw_version": schema.RELEASE},
        "state_topic": state_topic,
    }
    uid = f"zigloc_{gw}_robot_{rid}"
    entities: dict[str, dict[str, Any]] = {
        topics.discovery("device_tracker", f"robot_{rid}"): {
            "name": None,
            "unique_id": f"{uid}_tracker",
            "value_template": "{{ 'home' if value_json.state == 'online' else 'not_home' }}",
            "json_attributes_topic": state_topic,
            # A robot still being searched (no start pose, or re-found) has mode 1 and no x/y.
            "json_attributes_template": (
                "{{ {'x': value_json.x | default(none), 'y': value_json.y | default(none),"
                " 'yaw': value_json.yaw | default(none), 'cov': value_json.cov | default(none),"
                " 'mode': value_json.mode | default(1), 'frame': 'world'} | tojson }}"
            ),
            "source_type": "router",
        },
        topics.discovery("sensor", f"robot_{rid}_lqi"): {
            "name": "LQI",
            "unique_id": f"{uid}_lqi",
            "value_template": "{{ value_json.lqi }}",
            "state_class": "measurement",
            "entity_category": "diagnostic",
            "icon": "mdi:signal",
        },
        topics.discovery("sensor", f"robot_{rid}_rssi"): {
            "name": "RSSI",
            "unique_id": f"{uid}_rssi",
            "value_template": "{{ value_json.rssi_dbm }}",
            "device_class": "signal_strength",
            "unit_of_measurement": "dBm",
            "state_class": "measurement",
            "entity_category": "diagnostic",
        },
        topics.discovery("sensor", f"robot_{rid}_battery"): {
            "name": "Battery",
            "unique_id": f"{uid}_battery",
            "value_template": "{{ value_json.battery_mv }}",
            "device_class": "voltage",
            "unit_of_measurement": "mV",
            "state_class": "measurement",
        },
        topics.discovery("binary_sensor", f"robot_{rid}_connectivity"): {
            "name": "Connectivity",
            "unique_id": f"{uid}_connectivity",
            "value_template": "{{ 'ON' if value_json.state == 'online' else 'OFF' }}",
            "device_class": "connectivity",
            "entity_category": "diagnostic",
        },
    }
    return {t: {**base, **e} for t, e in entities.items()}


def bridge_discovery(cfg: MqttConfig, topics: Topics) -> dict[str, dict[str, Any]]:
    """The gateway itself as a Home Assistant device (the robots' ``via_device``)."""
    gw = cfg.gateway_id
    return {
        topics.discovery("binary_sensor", "bridge_connection_state"): {
            "name": "Connection state",
            "unique_id": f"zigloc_{gw}_bridge_connection_state",
            "state_topic": topics.state,
            "value_template": "{{ value_json.state }}",
            "payload_on": "online",
            "payload_off": "offline",
            "device_class": "connectivity",
            "entity_category": "diagnostic",
            "device": {
                "identifiers": [f"zigloc_{gw}_bridge"],
                "name": f"zigloc {gw}",
                "manufacturer": "zigloc",
                "model": "zigloc gateway",
                "sw_version": schema.RELEASE,
            },
            "origin": {"name": "zigloc", "sw_version": schema.RELEASE},
        }
    }


class MqttBridge:
    def __init__(
        self, cfg: MqttConfig, state: GatewayState, bus: StateBus, estimator: str = ""
    ) -> None:
        self.cfg = cfg
        self.state = state
        self.estimator = estimator
        self.topics = Topics(cfg)
        self.poses = OutboundQueue(cfg.queue_size, 1.0 / cfg.pose_hz)
        self.events: deque[dict[str, Any]] = deque()
        self.counters = Counters(MQTT_COUNTERS)
        self.connected = False
        self._wake: asyncio.Event | None = None
        self._client: aiomqtt.Client | None = None
        self._stopping = False
        self._info_dirty = True
        self._last_error: str | None = None
        self._availability: dict[int, bool] = {}
        self._devices_key: tuple[Any, ...] = ()
        self._discovered: set[int] = set()
        self._posed: set[int] = set()  # robots whose state topic carries a pose
        self._last_map = -1e9
        self._map_key: tuple[Any, ...] = ()
        bus.subscribe("mqtt", self._on_event)

    # --- bus subscriber (event loop; queue only, never waits) ----------------------------
    def _on_event(self, ev: Any) -> None:
        if isinstance(ev, PosesEstimated):
            now = time.monotonic()
            for p in ev.poses:
                self.poses.put(p, now)
        elif isinstance(ev, RobotJoined):
            self._event("robot_joined", robot=ev.robot)
        elif isinstance(ev, RobotLeft):
            self._event("robot_left", robot=ev.robot, nwk=f"0x{ev.nwk:04x}", rejoin=ev.rejoin)
        elif isinstance(ev, InvalidMessage):
            self._event(
                "invalid_message",
                robot=ev.robot,
                nwk=f"0x{ev.nwk:04x}",
                field=ev.field,
                reason=ev.reason,
            )
        elif isinstance(ev, CoordinatorReset):
            self._event("coordinator_reset", reason=str(ev.reason))
        elif isinstance(ev, DeviceChanged):
            self._info_dirty = True
            self._event("radio_up" if ev.up else "radio_down")
        else:
            return
        if self._wake is not None:
            self._wake.set()

    def _event(self, kind: str, **data: Any) -> None:
        if len(self.events) >= self.cfg.queue_size:
            self.events.popleft()
            self.counters["publish_dropped"] += 1
        self.events.append(schema.bridge_event_object(kind, **data))

    # --- what STATUS and metrics report --------------------------------------------------
    def report(self) -> dict[str, Any]:
        return {
            **self.counters,
            "publish_dropped": self.counters["publish_dropped"] + self.poses.dropped,
            "connected": int(self.connected),
            "queue_depth": len(self.poses) + len(self.events),
        }

    # --- connection ----------------------------------------------------------------------
    def _client_args(self) -> dict[str, Any]:
        scheme, host, port = parse_url(self.cfg.url)
        args: dict[str, Any] = {
            "hostname": host,
            "port": port,
            "identifier": f"zigloc-{self.cfg.gateway_id}",
            "keepalive": self.cfg.keepalive_s,
            "username": self.cfg.username,
            "password": self.cfg.password,
            "will": aiomqtt.Will(
                self.topics.state,
                json.dumps(schema.online_object(False)),
                qos=1,
                retain=True,
            ),
        }
        if scheme == "mqtts":
            args["tls_params"] = aiomqtt.TLSParameters(
                ca_certs=self.cfg.tls_ca_file,
                certfile=self.cfg.tls_cert_file,
                keyfile=self.cfg.tls_key_file,
                cert_reqs=ssl.CERT_REQUIRED,
            )
            args["tls_insecure"] = self.cfg.tls_insecure
        return args

    async def run(self) -> None:
        """Connect, publish, serve requests; reconnect forever with capped backoff."""
        self._wake = asyncio.Event()
        backoff = Backoff(RECONNECT_MIN_S, self.cfg.reconnect_max_s, jitter=0.1)
        while not self._stopping:
            try:
                async with aiomqtt.Client(**self._client_args()) as client:
                    self._client = client
                    self.connected = True
                    self.counters["connects"] += 1
                    backoff.reset()
                    self._last_error = None
                    log.info("mqtt_connected", url=self.cfg.url, root=self.topics.root)
                    await self._session(client)
            except aiomqtt.MqttError as exc:
                err = str(exc)
                if self.connected:
                    self.counters["disconnects"] += 1
                else:
                    self.counters["connect_failures"] += 1
                if err != self._last_error:  # once per change of state, not per retry
                    log.warning("mqtt_unavailable", url=self.cfg.url, error=err)
                    self._last_error = err
            finally:
                self.connected = False
                self._client = None
            if not self._stopping:
                await asyncio.sleep(backoff.next())

    async def stop(self) -> None:
        """Clean stop: ``offline`` retained, then disconnect (so the Will is not needed)."""
        self._stopping = True
        client = self._client
        if client is not None and self.connected:
            with contextlib.suppress(aiomqtt.MqttError, asyncio.TimeoutError):
                await asyncio.wait_for(
                    client.publish(
                        self.topics.state,
                        json.dumps(schema.online_object(False)),
                        qos=1,
                        retain=True,
                    ),
                    2.0,
                )

    async def _publish(self, topic: str, obj: Any, retain: bool = False, qos: int = 0) -> None:
        payload = obj if isinstance(obj, str | bytes) else json.dumps(obj, separators=(",", ":"))
        assert self._client is not None
        await self._client.publish(topic, payload, qos=qos, retain=retain)
        self.counters["published"] += 1

    async def _session(self, client: aiomqtt.Client) -> None:
        t = self.topics
        await client.subscribe(f"{t.request}+")
        if self.cfg.discovery_prefix:
            await client.subscribe(f"{self.cfg.discovery_prefix}/status")
        await self._publish(t.state, schema.online_object(True), retain=True, qos=1)
        self._info_dirty = True
        self._availability.clear()
        self._devices_key = ()
        self._map_key = ()
        self._discovered.clear()
        self._posed.clear()
        await self._publish_discovery(bridge_too=True)
        for p in self.state.poses():
            self.poses.put(p)
        reader = asyncio.create_task(self._read(client))
        try:
            await self._publish_loop()
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await reader

    async def _read(self, client: aiomqtt.Client) -> None:
        async for msg in client.messages:
            topic = msg.topic.value
            if topic == f"{self.cfg.discovery_prefix}/status":
                if bytes(msg.payload or b"").strip() == b"online":
                    self.counters["birth_messages"] += 1
                    log.info("home_assistant_online_republishing_discovery")
                    self._discovered.clear()
                    await self._publish_discovery(bridge_too=True)
                    self._availability.clear()
                    for p in self.state.poses():
                        self.poses.put(p)
                    assert self._wake is not None
                    self._wake.set()
                continue
            if topic.startswith(self.topics.request):
                await self._request(topic[len(self.topics.request) :], msg.payload)

    async def _publish_discovery(self, bridge_too: bool = False) -> None:
        if not self.cfg.discovery_prefix:
            return
        configs: dict[str, dict[str, Any]] = {}
        if bridge_too:
            configs.update(bridge_discovery(self.cfg, self.topics))
        for r in self.state.robots():
            if r["robot"] not in self._discovered:
                configs.update(discovery_configs(self.cfg, self.topics, r))
                self._discovered.add(r["robot"])
        for topic, payload in configs.items():
            await self._publish(topic, payload, retain=True, qos=1)
            self.counters["discovery_published"] += 1

    async def _publish_loop(self) -> None:
        assert self._wake is not None
        last_poll = -1e9
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), LINK_POLL_S)
            self._wake.clear()
            now = time.monotonic()
            poses, wake_in = self.poses.take(now)
            poll = now - last_poll >= LINK_POLL_S
            # The ROBOT list is built once per pass, and only when something needs it.
            robots = {r["robot"]: r for r in self.state.robots()} if poses or poll else {}
            if self._info_dirty:
                self._info_dirty = False
                await self._publish(self.topics.info, self._info(), retain=True, qos=1)
            while self.events:
                await self._publish(self.topics.event, self.events.popleft())
            if poll:
                last_poll = now
                await self._publish_links(robots)
                await self._maybe_map(now)
            for p in poses:
                rid = p["robot"]
                obj = schema.robot_state_object(rid, self.cfg.gateway_id, robots.get(rid), p)
                await self._publish(self.topics.robot(rid), obj, retain=True)
                self._posed.add(rid)
            if wake_in is not None:
                asyncio.get_running_loop().call_later(wake_in, self._wake.set)

    async def _publish_links(self, robots: dict[int, dict[str, Any]]) -> None:
        """Availability per robot and the device list, when they changed."""
        if any(rid not in self._discovered for rid in robots):
            await self._publish_discovery()
        for rid, r in robots.items():
            online = r["state"] != "offline"
            if self._availability.get(rid) != online:
                self._availability[rid] = online
                await self._publish(
                    self.topics.availability(rid),
                    schema.online_object(online),
                    retain=True,
                    qos=1,
                )
                if rid not in self._posed:  # no estimate yet: publish the link alone
                    obj = schema.robot_state_object(rid, self.cfg.gateway_id, r, None)
                    await self._publish(self.topics.robot(rid), obj, retain=True)
        key = tuple((rid, r["state"], r.get("firmware")) for rid, r in sorted(robots.items()))
        if key != self._devices_key:
            self._devices_key = key
            await self._publish(self.topics.devices, list(robots.values()), retain=True, qos=1)

    async def _maybe_map(self, now: float) -> None:
        if now - self._last_map < self.cfg.map_interval_s:
            return
        landmarks = self.state.landmarks()
        key = tuple((lm["id"], lm["x"], lm["y"]) for lm in landmarks)
        if key == self._map_key:
            return
        self._map_key = key
        self._last_map = now
        await self._publish(self.topics.map, schema.map_object(landmarks), retain=True)

    def _info(self) -> dict[str, Any]:
        return schema.bridge_info_object(
            self.cfg.gateway_id,
            self.state.device(),
            self.estimator,
            {
                "base_topic": self.cfg.base_topic,
                "discovery_prefix": self.cfg.discovery_prefix,
                "pose_hz": self.cfg.pose_hz,
                "map_interval_s": self.cfg.map_interval_s,
            },
        )

    # --- requests ------------------------------------------------------------------------
    async def _request(self, name: str, payload: Any) -> None:
        self.counters["requests"] += 1
        transaction = None
        try:
            text = bytes(payload or b"").decode("utf-8").strip()
            req = json.loads(text) if text else {}
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object (or empty)")
            transaction = req.get("transaction")
            if name not in REQUESTS:
                raise ValueError(f"unknown request {name!r}; one of {', '.join(REQUESTS)}")
            reply = schema.bridge_response_object("ok", self._answer(name), None, transaction)
        except (ValueError, UnicodeDecodeError) as exc:
            self.counters["bad_requests"] += 1
            reply = schema.bridge_response_object("error", None, str(exc), transaction)
        await self._publish(self.topics.response + name, reply)

    def _answer(self, name: str) -> Any:
        if name == "health_check":
            st = self.state.status()
            return {
                "healthy": st["phase"] == "running",
                "phase": st["phase"],
                "status": st["status"],
                "robots": st["robots"],
                "uptime_s": st["uptime_s"],
            }
        if name == "robots":
            return self.state.robots()
        if name == "map":
            return schema.map_object(self.state.landmarks())
        return {  # snapshot: everything a restarted consumer needs, in one reply
            "poses": self.state.poses(),
            "robots": self.state.robots(),
            "map": schema.map_object(self.state.landmarks()),
            "device": self.state.device(),
        }
