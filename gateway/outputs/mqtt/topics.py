"""MQTT topic names and Home Assistant discovery payloads of one gateway (pure functions of the
config and the ``ROBOT`` objects; no I/O)."""

from __future__ import annotations

from typing import Any

from gateway.api import schema
from gateway.config import MqttConfig


class Topics:
    """Every topic of one gateway, under ``<base_topic>/<gateway_id>/``."""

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
        self.birth = f"{cfg.discovery_prefix}/status" if cfg.discovery_prefix else ""
        self.node = f"zigloc_{cfg.gateway_id}"

    def robot(self, rid: int) -> str:
        return f"{self.root}/robot_{rid}"

    def zone(self, rid: int) -> str:
        return f"{self.robot(rid)}/zone"

    def availability(self, rid: int) -> str:
        return f"{self.robot(rid)}/availability"

    def discovery(self, component: str, obj: str) -> str:
        return f"{self.prefix}/{component}/{self.node}/{obj}/config"


def discovery_configs(
    cfg: MqttConfig, topics: Topics, robot: dict[str, Any], zones: bool = False
) -> dict[str, dict[str, Any]]:
    """Home Assistant MQTT discovery for one robot: topic -> retained config payload.

    A device per robot (``via_device`` the gateway) with a ``device_tracker`` (x, y, yaw,
    covariance and ``in_zones`` as attributes), LQI, RSSI and battery sensors and a
    connectivity sensor; with ``zones`` (the site has zones), a ``Zone`` sensor whose state is
    the robot's zone (``robot_<id>/zone``).
    """
    rid = robot["robot"]
    base = _robot_base(cfg, topics, robot)
    state_topic = topics.robot(rid)
    uid = f"zigloc_{cfg.gateway_id}_robot_{rid}"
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
                " 'mode': value_json.mode | default(1), 'frame': 'world',"
                " 'in_zones': value_json.in_zones | default([])} | tojson }}"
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
    if zones:
        entities.update(zone_discovery(topics, rid, uid))
    return {t: {**base, **e} for t, e in entities.items()}


def _robot_base(cfg: MqttConfig, topics: Topics, robot: dict[str, Any]) -> dict[str, Any]:
    """What every entity of one robot shares: availability (the gateway's and the robot's),
    its device (``via_device`` the gateway), origin and state topic."""
    rid = robot["robot"]
    gw = cfg.gateway_id
    state_topic = topics.robot(rid)
    return {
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


def zone_discovery(topics: Topics, rid: int, uid: str) -> dict[str, dict[str, Any]]:
    """The per-robot ``Zone`` sensor: state the zone (``none`` outside every zone), the zones
    it is in and the last crossing as attributes."""
    return {
        topics.discovery("sensor", f"robot_{rid}_zone"): {
            "name": "Zone",
            "unique_id": f"{uid}_zone",
            "state_topic": topics.zone(rid),
            "value_template": "{{ value_json.zone }}",
            "json_attributes_topic": topics.zone(rid),
            "json_attributes_template": (
                "{{ {'in_zones': value_json.in_zones, 'last_event': value_json.last_event}"
                " | tojson }}"
            ),
            "icon": "mdi:map-marker-radius",
        }
    }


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
