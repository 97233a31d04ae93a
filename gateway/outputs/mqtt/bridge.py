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
import ssl
import time
from typing import Any

import aiomqtt
import structlog

from gateway.api.handlers import GatewayState
from gateway.config import MqttConfig
from gateway.core.backoff import Backoff
from gateway.core.bus import StateBus
from gateway.outputs.mqtt.publisher import LINK_POLL_S, MqttPublisher, Publish

log = structlog.get_logger("zigloc.mqtt")

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
RECONNECT_MIN_S = 0.5
STOP_PUBLISH_TIMEOUT_S = 2.0


def parse_url(url: str) -> tuple[str, str, int]:
    """``mqtt[s]://host[:port]`` -> (scheme, host, port)."""
    scheme, _, rest = url.partition("://")
    host, sep, port = rest.rstrip("/").rpartition(":")
    if not sep or not port.isdigit():
        host, port = rest.rstrip("/"), str(DEFAULT_PORTS[scheme])
    return scheme, host.strip("[]"), int(port)


class MqttBridge:
    """The asyncio shell: owns the aiomqtt client, feeds the publisher, sends its ``Publish``
    values. All policy is in ``MqttPublisher``."""

    def __init__(
        self, cfg: MqttConfig, state: GatewayState, bus: StateBus, estimator: str = ""
    ) -> None:
        self.cfg = cfg
        self.publisher = MqttPublisher(cfg, state, estimator)
        self.topics = self.publisher.topics
        self.counters = self.publisher.counters
        self.connected = False
        self._wake: asyncio.Event | None = None
        self._client: aiomqtt.Client | None = None
        self._stopping = False
        self._last_error: str | None = None
        bus.subscribe("mqtt", self._on_event)

    def _on_event(self, ev: Any) -> None:
        """Bus subscriber (event loop): queue only, never wait."""
        if self.publisher.on_event(ev, time.monotonic()) and self._wake is not None:
            self._wake.set()

    def report(self) -> dict[str, Any]:
        """What STATUS and metrics report."""
        return {**self.publisher.report(), "connected": int(self.connected)}

    # --- connection ----------------------------------------------------------------------
    def _client_args(self) -> dict[str, Any]:
        scheme, host, port = parse_url(self.cfg.url)
        will = self.publisher.offline
        args: dict[str, Any] = {
            "hostname": host,
            "port": port,
            "identifier": f"zigloc-{self.cfg.gateway_id}",
            "keepalive": self.cfg.keepalive_s,
            "username": self.cfg.username,
            "password": self.cfg.password,
            "will": aiomqtt.Will(will.topic, will.payload, qos=will.qos, retain=will.retain),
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
                    self._send(client, [self.publisher.offline]), STOP_PUBLISH_TIMEOUT_S
                )

    async def _send(self, client: aiomqtt.Client, messages: list[Publish]) -> None:
        for m in messages:
            await client.publish(m.topic, m.payload, qos=m.qos, retain=m.retain)
            self.counters["published"] += 1

    async def _session(self, client: aiomqtt.Client) -> None:
        for topic in self.publisher.subscriptions():
            await client.subscribe(topic)
        await self._send(client, self.publisher.session_start(time.monotonic()))
        reader = asyncio.create_task(self._read(client))
        try:
            await self._publish_loop(client, reader)
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await reader

    async def _read(self, client: aiomqtt.Client) -> None:
        async for msg in client.messages:
            payload = (
                msg.payload if isinstance(msg.payload, bytes) else str(msg.payload or "").encode()
            )
            replies = self.publisher.on_message(msg.topic.value, payload, time.monotonic())
            await self._send(client, replies)
            assert self._wake is not None
            self._wake.set()

    async def _publish_loop(self, client: aiomqtt.Client, reader: asyncio.Task[None]) -> None:
        """Publish what is due; ends (raising) when the reader ends, so a session never runs
        half alive."""
        assert self._wake is not None
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), LINK_POLL_S)
            self._wake.clear()
            if reader.done():
                reader.result()  # its exception ends the session; a clean end is a broker loss
                raise aiomqtt.MqttError("message stream ended")
            out, wake_in = self.publisher.step(time.monotonic())
            await self._send(client, out)
            if wake_in is not None:
                asyncio.get_running_loop().call_later(wake_in, self._wake.set)
