"""The MQTT bridge: ``publisher`` (policy, sans-I/O), ``requests`` (the request table),
``topics`` (names and Home Assistant discovery), ``bridge`` (the asyncio shell)."""

from gateway.outputs.mqtt.bridge import MqttBridge, parse_url
from gateway.outputs.mqtt.publisher import MqttPublisher, Publish

__all__ = ["MqttBridge", "MqttPublisher", "Publish", "parse_url"]
