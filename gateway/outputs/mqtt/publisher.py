"""The MQTT bridge's publishing policy, sans-I/O: bus events, broker messages and the time go
in, ``Publish`` values come out. No client, no sockets, no event loop (``bridge.py`` owns them).

- ``on_event(ev, now)`` queues what a bus event means (poses paced per robot, bridge events
  bounded) and says whether the shell should wake;
- ``session_start(now)`` is everything due on a (re)connect: ``online``, discovery, and every
  "already published" memory forgotten (``Published.reset``), so the broker gets it all again;
- ``on_message(topic, payload, now)`` answers requests and Home Assistant's birth message;
- ``step(now)`` is one pass of the publish loop: what to publish now, and when to call again;
- ``offline`` is the retained ``offline`` state, built once (the Last Will and the clean stop).

Times are monotonic seconds supplied by the caller.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import structlog

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.api.watch import OutboundQueue
from gateway.config import MqttConfig
from gateway.core.bus import (
    CoordinatorReset,
    DeviceChanged,
    InvalidMessage,
    PosesEstimated,
    RobotJoined,
    RobotLeft,
    ZoneCrossed,
)
from gateway.core.counters import Counters
from gateway.outputs.mqtt.requests import (
    ASYNC_REQUESTS,
    REQUESTS,
    BadRequest,
    parse_request,
    transaction_of,
)
from gateway.outputs.mqtt.topics import Topics, bridge_discovery, discovery_configs

log = structlog.get_logger("zigloc.mqtt")

LINK_POLL_S = 1.0  # how often robot availability and the device list are compared
MQTT_COUNTERS = (
    "connects",
    "connect_failures",
    "disconnects",
    "published",
    "publish_dropped",
    "requests",
    "bad_requests",
    "request_failures",
    "discovery_published",
    "birth_messages",
)


def encode(obj: Any) -> bytes:
    """A payload: bytes and str as they are, anything else as compact JSON."""
    if isinstance(obj, bytes):
        return obj
    if isinstance(obj, str):
        return obj.encode()
    return json.dumps(obj, separators=(",", ":")).encode()


@dataclass(frozen=True, slots=True)
class Publish:
    """One message for the broker."""

    topic: str
    payload: bytes
    retain: bool = False
    qos: int = 0

    @classmethod
    def of(cls, topic: str, obj: Any, retain: bool = False, qos: int = 0) -> Publish:
        return cls(topic, encode(obj), retain, qos)


@dataclass
class Published:
    """What this session has already told the broker, to publish only changes. One ``reset``
    forgets all of it (a new connection, or Home Assistant restarted)."""

    info_dirty: bool = True
    availability: dict[int, bool] = field(default_factory=dict)
    devices_key: tuple[Any, ...] = ()
    map_key: tuple[Any, ...] = ()
    last_map: float = -1e9
    discovered: set[int] = field(default_factory=set)
    posed: set[int] = field(default_factory=set)  # robots whose state topic carries a pose
    last_poll: float = -1e9

    def reset(self) -> None:
        fresh = Published()
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(fresh, name))


class MqttPublisher:
    """What to publish, when. ``counters`` counts for STATUS; the shell adds its own
    (connects, published) into the same object."""

    def __init__(self, cfg: MqttConfig, state: GatewayState, estimator: str = "") -> None:
        self.cfg = cfg
        self.state = state
        self.estimator = estimator
        self.topics = Topics(cfg)
        self.poses = OutboundQueue(cfg.queue_size, 1.0 / cfg.pose_hz)
        self.events: deque[dict[str, Any]] = deque()
        self.zone_states: dict[int, Publish] = {}  # robot -> its robot_<id>/zone, unsent
        self.primary_zone: dict[int, str] = {}  # robot -> the zone it entered last, still in
        self.last_pose: dict[int, dict[str, Any]] = {}  # robot -> its newest POSE
        self.counters = Counters(MQTT_COUNTERS)
        self.published = Published()
        self.offline = Publish.of(self.topics.state, schema.online_object(False), True, 1)
        self.online = Publish.of(self.topics.state, schema.online_object(True), True, 1)

    # --- inputs --------------------------------------------------------------------------
    def on_event(self, ev: Any, now: float) -> bool:
        """Queue what the bus event ``ev`` means; True when the shell should wake."""
        match ev:
            case PosesEstimated(poses=poses):
                for p in poses:
                    self.poses.put(p, now)
                    self.last_pose[p["robot"]] = p
            case RobotJoined(robot=rid):
                self._event("robot_joined", robot=rid)
            case RobotLeft(robot=rid, nwk=nwk, rejoin=rejoin):
                self._event("robot_left", robot=rid, nwk=f"0x{nwk:04x}", rejoin=rejoin)
            case InvalidMessage():
                self._event(
                    "invalid_message",
                    robot=ev.robot,
                    nwk=f"0x{ev.nwk:04x}",
                    field=ev.field,
                    reason=ev.reason,
                )
            case CoordinatorReset(reason=reason):
                self._event("coordinator_reset", reason=str(reason))
            case DeviceChanged(up=up):
                self.published.info_dirty = True
                self._event("radio_up" if up else "radio_down")
            case ZoneCrossed():
                self._zone_event(ev, now)
            case _:
                return False
        return True

    def _event(self, kind: str, **data: Any) -> None:
        if len(self.events) >= self.cfg.queue_size:
            self.events.popleft()
            self.counters["publish_dropped"] += 1
        self.events.append(schema.bridge_event_object(kind, **data))

    def _zone_event(self, ev: ZoneCrossed, now: float) -> None:
        """``bridge/event`` ``zone_entered``/``zone_left``, the robot's zone state, and its
        state topic again (its last pose) so the tracker's ``in_zones`` follows at once."""
        self._event(f"zone_{ev.kind}", robot=ev.robot, zone=ev.zone, probability=ev.probability,
                    reason=ev.reason)  # fmt: skip
        if ev.kind == "entered":
            self.primary_zone[ev.robot] = ev.zone
        elif self.primary_zone.get(ev.robot) == ev.zone:
            del self.primary_zone[ev.robot]
        self._queue_zone_state(ev.robot, schema.zone_event_object(ev))
        last = self.last_pose.get(ev.robot)
        if last is not None:
            self.poses.put(last, now)

    def _in_zones(self) -> dict[int, list[str]]:
        return {r["robot"]: r["zones"] for r in self.state.zones()["robots"]}

    def _queue_zone_state(self, rid: int, last: dict[str, Any] | None) -> None:
        inside = self._in_zones().get(rid, [])
        zone = self.primary_zone.get(rid) or (inside[-1] if inside else "none")
        obj = schema.robot_zone_object(rid, zone, inside, last)
        self.zone_states[rid] = Publish.of(self.topics.zone(rid), obj, True, 1)

    def subscriptions(self) -> list[str]:
        """Topic filters the shell subscribes to on every connect."""
        return [f"{self.topics.request}+", *([self.topics.birth] if self.topics.birth else [])]

    def session_start(self, now: float) -> list[Publish]:
        """A (re)connect: ``online``, then everything again."""
        return [self.online, *self._republish_all(now)]

    def on_message(self, topic: str, payload: bytes, now: float) -> list[Publish]:
        """A message on a subscribed topic: a request, or Home Assistant's birth message."""
        if topic == self.topics.birth:
            if payload.strip() != b"online":
                return []
            self.counters["birth_messages"] += 1
            log.info("home_assistant_online_republishing_discovery")
            return self._republish_all(now)
        if topic.startswith(self.topics.request):
            return [self.answer(topic[len(self.topics.request) :], payload)]
        return []

    def _republish_all(self, now: float) -> list[Publish]:
        self.published.reset()
        out = self._discovery(bridge_too=True)
        for p in self.state.poses():
            self.poses.put(p)
        for rid in self._in_zones():
            self._queue_zone_state(rid, None)
        return out

    # --- requests ------------------------------------------------------------------------
    def deferred(self, topic: str, payload: bytes) -> Any:
        """For a request the radio answers (``ASYNC_REQUESTS``): an awaitable of its reply's
        ``Publish`` for the shell to await; None for every other message."""
        if not topic.startswith(self.topics.request):
            return None
        name = topic[len(self.topics.request) :]
        handler = ASYNC_REQUESTS.get(name)
        if handler is None:
            return None
        self.counters["requests"] += 1
        return self._answer_later(name, handler, payload)

    async def _answer_later(self, name: str, handler: Any, payload: bytes) -> Publish:
        topic = self.topics.response + name
        try:
            req = parse_request(payload)
            data = await handler(self.state, req)
            reply = schema.bridge_response_object("ok", data, None, req.get("transaction"))
            return Publish.of(topic, reply)
        except (ValueError, TimeoutError) as exc:
            self.counters["bad_requests"] += 1
            error = str(exc)
        except Exception as exc:  # the radio's errors: answered, the bridge goes on
            self.counters["request_failures"] += 1
            log.warning("mqtt_request_failed", request=name, error=repr(exc)[:200])
            error = f"{type(exc).__name__}: {exc}"
        reply = schema.bridge_response_object("error", None, error, transaction_of(payload))
        return Publish.of(topic, reply)

    def answer(self, name: str, payload: bytes) -> Publish:
        """The reply to one request; a request that cannot be answered gets an error reply."""
        self.counters["requests"] += 1
        topic = self.topics.response + name
        try:
            req = parse_request(payload)
            handler = REQUESTS.get(name)
            if handler is None:
                names = ", ".join([*REQUESTS, *ASYNC_REQUESTS])
                raise BadRequest(f"unknown request {name!r}; one of {names}")
            data = handler(self.state, req)
            reply = schema.bridge_response_object("ok", data, None, req.get("transaction"))
            return Publish.of(topic, reply)
        except ValueError as exc:
            self.counters["bad_requests"] += 1
            error = str(exc)
        except Exception as exc:  # a handler's fault: logged, answered, the bridge goes on
            self.counters["request_failures"] += 1
            log.exception("mqtt_request_failed", request=name)
            error = f"internal error: {type(exc).__name__}"
        reply = schema.bridge_response_object("error", None, error, transaction_of(payload))
        return Publish.of(topic, reply)

    # --- the publish loop ----------------------------------------------------------------
    def step(self, now: float) -> tuple[list[Publish], float | None]:
        """What to publish now, and in how many seconds a held pose is due (None: nothing
        held; the shell calls again within ``LINK_POLL_S`` anyway)."""
        seen = self.published
        poses, wake_in = self.poses.take(now)
        poll = now - seen.last_poll >= LINK_POLL_S
        # The ROBOT list is built once per pass, and only when something needs it.
        robots = {r["robot"]: r for r in self.state.robots()} if poses or poll else {}
        out: list[Publish] = []
        if seen.info_dirty:
            seen.info_dirty = False
            out.append(Publish.of(self.topics.info, self._info(), True, 1))
        while self.events:
            out.append(Publish.of(self.topics.event, self.events.popleft()))
        out += self.zone_states.values()
        self.zone_states.clear()
        in_zones = self._in_zones() if poses and self.state.zones()["zones"] else None
        if poll:
            seen.last_poll = now
            out += self._links(robots)
            out += self._map(now)
        for p in poses:
            rid = p["robot"]
            obj = schema.robot_state_object(rid, self.cfg.gateway_id, robots.get(rid), p)
            if in_zones is not None:  # the site has zones: [] outside (or forgotten)
                obj["in_zones"] = in_zones.get(rid, [])
            out.append(Publish.of(self.topics.robot(rid), obj, True))
            seen.posed.add(rid)
        return out, wake_in

    def _discovery(self, bridge_too: bool = False) -> list[Publish]:
        if not self.cfg.discovery_prefix:
            return []
        configs: dict[str, dict[str, Any]] = {}
        if bridge_too:
            configs.update(bridge_discovery(self.cfg, self.topics))
        has_zones = bool(self.state.zones()["zones"])
        for r in self.state.robots():
            if r["robot"] not in self.published.discovered:
                configs.update(discovery_configs(self.cfg, self.topics, r, has_zones))
                self.published.discovered.add(r["robot"])
        self.counters["discovery_published"] += len(configs)
        return [Publish.of(t, c, True, 1) for t, c in configs.items()]

    def _links(self, robots: dict[int, dict[str, Any]]) -> list[Publish]:
        """Availability per robot and the device list, when they changed."""
        seen = self.published
        out = self._discovery() if any(r not in seen.discovered for r in robots) else []
        for rid, r in robots.items():
            online = r["state"] != "offline"
            if seen.availability.get(rid) != online:
                seen.availability[rid] = online
                out.append(
                    Publish.of(self.topics.availability(rid), schema.online_object(online), True, 1)
                )
                if rid not in seen.posed:  # no estimate yet: publish the link alone
                    obj = schema.robot_state_object(rid, self.cfg.gateway_id, r, None)
                    out.append(Publish.of(self.topics.robot(rid), obj, True))
        key = tuple((rid, r["state"], r.get("firmware")) for rid, r in sorted(robots.items()))
        if key != seen.devices_key:
            seen.devices_key = key
            out.append(Publish.of(self.topics.devices, list(robots.values()), True, 1))
        return out

    def _map(self, now: float) -> list[Publish]:
        seen = self.published
        if now - seen.last_map < self.cfg.map_interval_s:
            return []
        landmarks = self.state.landmarks()
        key = tuple((lm["id"], lm["x"], lm["y"]) for lm in landmarks)
        if key == seen.map_key:
            return []
        seen.map_key = key
        seen.last_map = now
        return [Publish.of(self.topics.map, schema.map_object(landmarks), True)]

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

    # --- what STATUS and metrics report --------------------------------------------------
    def report(self) -> dict[str, Any]:
        return {
            **self.counters,
            "publish_dropped": self.counters["publish_dropped"] + self.poses.dropped,
            "queue_depth": len(self.poses) + len(self.events),
        }
