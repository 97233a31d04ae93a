"""The Foxglove WebSocket server: Foxglove's own SDK (``foxglove-sdk``; ws-protocol,
subprotocol ``foxglove.sdk.v1``) in its own context, one channel per topic, created when its
first message comes (so its schema is advertised to every client from then on).

The SDK serves each client from its own bounded backlog (``client_backlog`` messages; the
oldest data message is dropped when a client does not read, a client whose control queue
fills is disconnected): ``log`` never waits for a client. ``active`` says whether any client
is subscribed to anything, so the output can skip building messages nobody reads.

The SDK's ``stop`` closes every client and waits until each close frame is written; to a
client that stopped reading (its socket full) that is never, so ``stop`` runs on its own
thread and is waited for ``STOP_WAIT_S`` only: past that the daemon says so and goes on with
its own shutdown (process exit ends the SDK's threads).
"""

from __future__ import annotations

import threading
from typing import Any

import foxglove
import structlog
from foxglove import Channel, Context, Schema

from gateway.core.addresses import is_loopback, parse_host_port
from gateway.outputs.foxglove.schemas import ChannelSchema

log = structlog.get_logger("zigloc.foxglove")

STOP_WAIT_S = 2.0  # how long a stop waits for the SDK to close its clients


class _Listener:
    """Counts subscriptions (the SDK calls these on its own threads)."""

    def __init__(self) -> None:
        self.subscriptions = 0
        self.subscribes = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.subscriptions += 1
        self.subscribes += 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.subscriptions = max(0, self.subscriptions - 1)


class WebSocketSink:
    def __init__(self, listen: str, allow_remote: bool, client_backlog: int) -> None:
        self.host, self.port = parse_host_port(listen)
        if not allow_remote and not is_loopback(self.host):
            raise ValueError(f"foxglove.listen {listen!r} is not loopback; set allow_remote")
        self.backlog = client_backlog
        self.ctx = Context()
        self.channels: dict[str, Channel] = {}
        self.listener = _Listener()
        self.server: Any = None
        self.address = ""

    def start(self) -> None:
        """Bind and serve (the SDK's own threads); ``RuntimeError``/``OSError`` when it cannot."""
        self.server = foxglove.start_server(
            name="zigloc",
            host=self.host,
            port=self.port,
            context=self.ctx,
            server_listener=self.listener,
            message_backlog_size=self.backlog,
        )
        self.address = f"{self.host}:{self.server.port}"
        log.info("foxglove_listening", url=f"ws://{self.address}")

    def active(self) -> bool:
        return self.listener.subscriptions > 0

    def wants(self, topic: str) -> bool:
        ch = self.channels.get(topic)
        return ch is None or ch.has_sinks()

    def write_schema_only(self, topic: str, schema: ChannelSchema) -> Channel:
        """The channel of ``topic``, created (and advertised) if it is new."""
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = Channel(
                topic,
                schema=Schema(name=schema.name, encoding=schema.encoding, data=schema.data),
                message_encoding="json",
                context=self.ctx,
            )
        return ch

    def write(self, topic: str, schema: ChannelSchema, data: bytes, log_ns: int) -> None:
        self.write_schema_only(topic, schema).log(data, log_time=log_ns)

    def stop(self, wait_s: float = STOP_WAIT_S) -> bool:
        """Stop serving; whether the SDK closed every client within ``wait_s`` seconds."""
        if self.server is None:
            return True
        server, self.server = self.server, None
        closing = threading.Thread(target=server.stop, name="zigloc-foxglove-stop", daemon=True)
        closing.start()
        closing.join(wait_s)
        if closing.is_alive():
            log.warning(
                "foxglove_stop_abandoned",
                waited_s=wait_s,
                subscriptions=self.listener.subscriptions,
                reason="a client does not read: its close frame cannot be written",
            )
            return False
        return True

    def report(self) -> dict[str, Any]:
        return {
            "channels": len(self.channels),
            "subscriptions": self.listener.subscriptions,
            "subscribes": self.listener.subscribes,
        }
