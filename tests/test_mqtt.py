"""The MQTT bridge and the metrics endpoint against real parts: a Mosquitto broker started by the
fixture on a loopback port, real daemons on fake coordinators, a paho subscriber, the
``zigloc fleet`` command, and a scrape parsed with prometheus_client's parser."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import ROOT, Broker, Rig, wait_for

WORLD = ["--world", "sim:paper-multi", "--robot-count", "3", "--loop"]


class Subscriber:
    """A plain paho client collecting every message on ``topics`` (retained ones included)."""

    def __init__(self, broker: Broker, *topics: str) -> None:
        self.messages: list[tuple[str, bytes, bool]] = []
        self.lock = threading.Lock()
        self.c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"t-{time.time_ns()}")
        self.topics = topics
        self.broker = broker
        self.c.on_message = self._on_message
        self.c.on_connect = lambda c, u, f, rc, p: [c.subscribe(t, qos=1) for t in self.topics]
        self.c.reconnect_delay_set(0.2, 1)
        self.c.connect("127.0.0.1", broker.port, keepalive=10)
        self.c.loop_start()

    def _on_message(self, c: Any, u: Any, msg: Any) -> None:
        with self.lock:
            self.messages.append((msg.topic, msg.payload, bool(msg.retain)))

    def last(self, topic: str) -> Any:
        with self.lock:
            for t, p, _ in reversed(self.messages):
                if t == topic:
                    return json.loads(p) if p else None
        return None

    def on(self, pattern: str) -> list[tuple[str, Any]]:
        rx = re.compile(pattern)
        with self.lock:
            return [
                (t, json.loads(p) if p else None) for t, p, _ in self.messages if rx.fullmatch(t)
            ]

    def publish(self, topic: str, payload: str | bytes) -> None:
        self.c.publish(topic, payload, qos=1).wait_for_publish(5)

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


def mqtt_daemon(rig: Rig, broker: Broker, gw: str, extra: str = "", *args: str) -> None:
    start_mqtt_daemon(rig, broker, gw, extra, *args)
    rig.wait_running()


def start_mqtt_daemon(rig: Rig, broker: Broker, gw: str, extra: str = "", *args: str) -> None:
    """Start the fake and the daemon (bridged to ``broker`` as gateway ``gw``); no wait."""
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n"
        "[serial]\nreconnect_max_s = 1.0\n[state]\nsnapshot_interval_s = 1.0\n"
        f'[mqtt]\nurl = "{broker.url}"\ngateway_id = "{gw}"\nkeepalive_s = 2\n'
        "pose_hz = 2.0\nmap_interval_s = 1.0\nreconnect_max_s = 1.0\n" + extra
    )
    rig.start_fake(*WORLD)
    rig.start_daemon("--estimator", "dead-reckoning", *args, config=cfg)


def fleet(broker: Broker) -> list[dict]:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "fleet", "--mqtt", broker.url, "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode in (0, 1), p.stdout + p.stderr
    return json.loads(p.stdout)


def test_three_gateways_share_one_broker_and_a_killed_one_goes_offline(
    broker: Broker, tmp_path: Path
) -> None:
    rigs = []
    sub = Subscriber(broker, "zigloc/#")
    try:
        for gw in ("hall-a", "hall-b", "hall-c"):
            (tmp_path / gw).mkdir()
            rig = Rig(tmp_path / gw)
            rigs.append(rig)
            start_mqtt_daemon(rig, broker, gw)  # the three start side by side
        for rig in rigs:
            rig.wait_running(60)

        def all_robots() -> list[dict] | None:
            rows = fleet(broker)
            seen = {(r["gateway"], r["robot"]) for r in rows if r["state"] == "online"}
            want = {(g, r) for g in ("hall-a", "hall-b", "hall-c") for r in (1, 2, 3)}
            return rows if want <= seen else None

        rows = wait_for(all_robots, 60, "fleet lists 3 robots of each of 3 gateways", 1.0)
        assert all("x" in r and "y" in r and r["age_s"] < 30 for r in rows)
        for gw in ("hall-a", "hall-b", "hall-c"):
            assert sub.last(f"zigloc/{gw}/bridge/state") == {"state": "online"}
            st = sub.last(f"zigloc/{gw}/robot_2")
            assert st["gateway"] == gw and st["robot"] == 2 and len(st["cov"]) == 9
            assert sub.last(f"zigloc/{gw}/robot_2/availability") == {"state": "online"}
            devices = sub.last(f"zigloc/{gw}/bridge/devices")
            assert [d["robot"] for d in devices] == [1, 2, 3]
            info = sub.last(f"zigloc/{gw}/bridge/info")
            assert info["gateway_id"] == gw and info["coordinator"]["firmware"] == "2.6.3"
        # SIGKILL one daemon: its Will says offline within the keepalive (2 s; the broker
        # waits 1.5 x keepalive), and the other gateways are untouched.
        t0 = time.monotonic()
        rigs[1].daemon.stop(signal.SIGKILL)
        wait_for(
            lambda: sub.last("zigloc/hall-b/bridge/state") == {"state": "offline"},
            10,
            "the Will of hall-b",
            0.05,
        )
        assert time.monotonic() - t0 < 2 * 1.5 + 1.0
        rows = fleet(broker)
        by_gw: dict[str, set[str]] = {}
        for r in rows:
            by_gw.setdefault(r["gateway"], set()).add(r["state"])
        assert by_gw["hall-b"] == {"offline"}
        assert by_gw["hall-a"] == {"online"} and by_gw["hall-c"] == {"online"}
        assert sub.last("zigloc/hall-a/bridge/state") == {"state": "online"}
        # A clean stop publishes offline itself (no Will needed).
        rigs[2].daemon.stop(signal.SIGTERM)
        wait_for(lambda: sub.last("zigloc/hall-c/bridge/state") == {"state": "offline"}, 10, "c")
    finally:
        sub.close()
        for r in rigs:
            r.stop()


# Home Assistant's documented MQTT discovery fields used here (integrations/mqtt docs).
SENSOR_DEVICE_CLASSES = {"signal_strength", "voltage", None}
BINARY_DEVICE_CLASSES = {"connectivity"}
TRACKER_SOURCE_TYPES = {"gps", "router", "bluetooth", "bluetooth_le"}
ENTITY_CATEGORIES = {"config", "diagnostic", None}


def check_discovery(configs: dict[str, dict], gw: str, robots: set[int]) -> None:
    """Each robot: a device (via the gateway) with a device_tracker, LQI/RSSI/battery sensors
    and a connectivity binary sensor; topics, ids and availability as HA documents them."""
    node = f"zigloc_{gw}"
    bridge_ids = [f"zigloc_{gw}_bridge"]
    uids = [c["unique_id"] for c in configs.values()]
    assert len(uids) == len(set(uids)), "unique_id must be unique"
    bridge = configs[f"homeassistant/binary_sensor/{node}/bridge_connection_state/config"]
    assert bridge["device"]["identifiers"] == bridge_ids
    assert bridge["state_topic"] == f"zigloc/{gw}/bridge/state"
    assert (bridge["payload_on"], bridge["payload_off"]) == ("online", "offline")
    for rid in robots:
        mine = {t: c for t, c in configs.items() if f"/robot_{rid}" in t}
        components = sorted(t.split("/")[1] for t in mine)
        assert components == ["binary_sensor", "device_tracker", "sensor", "sensor", "sensor"]
        for topic, c in mine.items():
            comp, node_id, obj, tail = topic.split("/")[1:]
            assert node_id == node and tail == "config" and re.fullmatch(r"[a-zA-Z0-9_-]+", obj)
            assert c["state_topic"] == f"zigloc/{gw}/robot_{rid}"
            assert c["unique_id"].startswith(f"zigloc_{gw}_robot_{rid}_")
            assert isinstance(c["value_template"], str) and "value_json" in c["value_template"]
            dev = c["device"]
            assert dev["identifiers"] == [f"zigloc_{gw}_robot_{rid}"]
            assert dev["via_device"] == bridge_ids[0]
            assert dev["name"] == f"Robot {rid}" and dev["manufacturer"] == "zigloc"
            assert c["origin"]["name"] == "zigloc"
            avail = [a["topic"] for a in c["availability"]]
            assert avail == [f"zigloc/{gw}/bridge/state", f"zigloc/{gw}/robot_{rid}/availability"]
            assert all(a["value_template"] == "{{ value_json.state }}" for a in c["availability"])
            assert c["availability_mode"] == "all"
            assert c.get("entity_category") in ENTITY_CATEGORIES
            if comp == "sensor":
                assert c.get("device_class") in SENSOR_DEVICE_CLASSES
                assert c["state_class"] == "measurement"
                if c.get("device_class") == "signal_strength":
                    assert c["unit_of_measurement"] == "dBm"
                if c.get("device_class") == "voltage":
                    assert c["unit_of_measurement"] == "mV"
            elif comp == "binary_sensor":
                assert c["device_class"] in BINARY_DEVICE_CLASSES
            else:
                assert c["source_type"] in TRACKER_SOURCE_TYPES
                assert c["json_attributes_topic"] == c["state_topic"]
                assert "value_json.x" in c["json_attributes_template"]


def discovery(sub: Subscriber) -> dict[str, dict]:
    return {t: c for t, c in sub.on(r"homeassistant/.+/config") if c}


def test_home_assistant_discovery_birth_message_and_broker_restart(
    rig: Rig, broker: Broker
) -> None:
    sub = Subscriber(broker, "homeassistant/#", "zigloc/#")
    try:
        mqtt_daemon(rig, broker, "lab")
        wait_for(lambda: len(discovery(sub)) >= 1 + 3 * 5, 30, "discovery of 3 robots")
        configs = discovery(sub)
        check_discovery(configs, "lab", {1, 2, 3})
        # Home Assistant restarted: its birth message makes the bridge publish everything again.
        n0 = len(sub.on(r"homeassistant/.+/config"))
        sub.publish("homeassistant/status", "online")
        wait_for(lambda: len(sub.on(r"homeassistant/.+/config")) >= n0 + 16, 20, "republish")
        st = rig.request("STATUS")["counters"]["mqtt"]
        assert st["birth_messages"] == 1 and st["connected"] == 1
        # The broker restarts without persistence: every retained message is gone; the bridge
        # reconnects, says online again and republishes discovery, state and devices.
        broker.stop()
        wait_for(lambda: rig.request("STATUS")["counters"]["mqtt"]["connected"] == 0, 20, "down")
        assert rig.request("STATUS")["phase"] == "running"  # the daemon keeps serving
        time.sleep(1.0)  # aiomqtt's futures of the lost connection are collected by now
        for line in rig.daemon.text().splitlines():  # every line in the JSON log
            assert line.startswith("{") and json.loads(line), line
        broker.start()
        fresh = Subscriber(broker, "homeassistant/#", "zigloc/#")
        try:
            wait_for(lambda: len(discovery(fresh)) >= 16, 30, "discovery after broker restart")
            check_discovery(discovery(fresh), "lab", {1, 2, 3})
            wait_for(
                lambda: fresh.last("zigloc/lab/bridge/state") == {"state": "online"}, 10, "online"
            )
            wait_for(lambda: fresh.last("zigloc/lab/bridge/devices") is not None, 10, "devices")
            assert rig.request("STATUS")["counters"]["mqtt"]["connects"] >= 2
        finally:
            fresh.close()
    finally:
        sub.close()


def test_bridge_requests_answer_and_malformed_ones_change_nothing(rig: Rig, broker: Broker) -> None:
    sub = Subscriber(broker, "zigloc/lab/bridge/response/#")
    try:
        mqtt_daemon(rig, broker, "lab")
        wait_for(lambda: len(rig.request("POSES")["poses"]) == 3, 30, "poses")
        req = "zigloc/lab/bridge/request/"
        sub.publish(req + "health_check", json.dumps({"transaction": 7}))
        sub.publish(req + "robots", "")
        sub.publish(req + "map", "{}")
        sub.publish(req + "snapshot", json.dumps({"transaction": "s1"}))
        sub.publish(req + "robots", "{not json")
        sub.publish(req + "reboot", "{}")
        sub.publish(req + "map", "[1, 2]")
        wait_for(lambda: len(sub.on(r".*/response/.*")) >= 7, 20, "seven responses")
        resp = sub.on(r".*/response/.*")
        hc = dict(resp)["zigloc/lab/bridge/response/health_check"]
        assert hc == {"status": "ok", "data": hc["data"], "transaction": 7}
        assert hc["data"]["healthy"] is True and hc["data"]["phase"] == "running"
        robots = [p for t, p in resp if t.endswith("/robots")]
        assert robots[0]["status"] == "ok" and [r["robot"] for r in robots[0]["data"]] == [1, 2, 3]
        assert robots[1]["status"] == "error" and "error" in robots[1]
        maps = [p for t, p in resp if t.endswith("/map")]
        assert maps[0]["status"] == "ok" and maps[0]["data"]["class"] == "MAP"
        assert maps[1]["status"] == "error"
        snap = dict(resp)["zigloc/lab/bridge/response/snapshot"]
        assert snap["transaction"] == "s1" and len(snap["data"]["poses"]) == 3
        bad = dict(resp)["zigloc/lab/bridge/response/reboot"]
        assert bad["status"] == "error" and "unknown request" in bad["error"]
        st = rig.request("STATUS")
        assert st["counters"]["mqtt"]["bad_requests"] == 3 and st["phase"] == "running"
    finally:
        sub.close()


def test_deep_and_huge_json_requests_get_error_replies_and_the_bridge_lives(
    rig: Rig, broker: Broker
) -> None:
    """A request too deep for the JSON parser, or too large, is answered with an error; the
    bridge goes on answering and publishing."""
    sub = Subscriber(broker, "zigloc/lab/bridge/response/#", "zigloc/lab/robot_1")
    try:
        mqtt_daemon(rig, broker, "lab")
        wait_for(lambda: len(rig.request("POSES")["poses"]) == 3, 30, "poses")
        req = "zigloc/lab/bridge/request/health_check"
        sub.publish(req, "[" * 100_000)
        sub.publish(req, "[" * 50_000)
        sub.publish(req, json.dumps({"transaction": "after"}))
        wait_for(lambda: len(sub.on(r".*/response/health_check")) >= 3, 20, "three responses")
        replies = [p for _, p in sub.on(r".*/response/health_check")]
        assert [r["status"] for r in replies] == ["error", "error", "ok"]
        assert "at most" in replies[0]["error"] and "too deep" in replies[1]["error"]
        assert replies[2]["transaction"] == "after"
        n = len(sub.on(r"zigloc/lab/robot_1"))
        wait_for(lambda: len(sub.on(r"zigloc/lab/robot_1")) > n, 10, "poses still published")
        mq = rig.request("STATUS")["counters"]["mqtt"]
        assert mq["bad_requests"] == 2 and mq["connected"] == 1 and mq["task_restarts"] == 0
        assert all(line.startswith("{") for line in rig.daemon.text().splitlines())
    finally:
        sub.close()


def test_unreachable_broker_is_retried_and_logged_once(rig: Rig, tmp_path: Path) -> None:
    b = Broker(tmp_path)  # configured, never started: the port refuses
    mqtt_daemon(rig, b, "lab")
    wait_for(
        lambda: rig.request("STATUS")["counters"]["mqtt"]["connect_failures"] >= 3, 30, "retries"
    )
    assert len(rig.request("ROBOTS")["robots"]) >= 1  # the daemon keeps serving
    logged = [line for line in rig.daemon.text().splitlines() if "mqtt_unavailable" in line]
    assert len(logged) == 1
    b.start()  # the broker comes up: the bridge connects by itself
    try:
        wait_for(lambda: rig.request("STATUS")["counters"]["mqtt"]["connected"] == 1, 30, "up")
    finally:
        b.stop()


def scrape(rig: Rig) -> dict[str, Any]:
    addr = wait_for(
        lambda: re.search(r'"metrics": "([0-9.]+:[0-9]+)"', rig.daemon.text()), 20, "address"
    ).group(1)
    with urllib.request.urlopen(f"http://{addr}/metrics", timeout=10) as r:
        text = r.read().decode()
    # Families by sample name (the parser strips ``_total`` from a counter family's name).
    return {s.name: f for f in text_string_to_metric_families(text) for s in f.samples}


def test_metrics_endpoint_scraped_and_parsed(rig: Rig, broker: Broker) -> None:
    mqtt_daemon(rig, broker, "lab", '[metrics]\nlisten = "127.0.0.1:0"\n')
    wait_for(lambda: len(rig.request("POSES")["poses"]) == 3, 30, "poses")
    time.sleep(2.0)
    m = scrape(rig)

    def value(name: str, **labels: str) -> float:
        for s in m[name].samples:
            if all(s.labels.get(k) == v for k, v in labels.items()) and s.name == name:
                return s.value
        raise KeyError((name, labels))

    assert m["zigloc_build_info"].samples[0].labels["version"]
    assert value("zigloc_radio_up") == 1.0 and value("zigloc_radio_phase", phase="running") == 1
    assert m["zigloc_frames_in_total"].type == "counter" and value("zigloc_frames_in_total") > 10
    assert value("zigloc_frame_errors_total", kind="bad_fcs") == 0
    assert value("zigloc_robot_messages_total", type="odometry") > 0
    for rid in ("1", "2", "3"):
        assert 0 < value("zigloc_robot_lqi", robot=rid) <= 255
        assert value("zigloc_robot_state", robot=rid, state="online") == 1
        assert 0 < value("zigloc_robot_position_sd_meters", robot=rid) < 1.0  # a tracked robot
    latency = m["zigloc_estimator_update_latency_seconds_bucket"]
    hist = {s.labels["le"]: s.value for s in latency.samples if s.name.endswith("_bucket")}
    assert hist["+Inf"] > 0 and hist["+Inf"] >= hist["0.1"]
    with rig.client() as c:  # one client connected while scraping: counted
        c.request("STATUS")
        clients = scrape(rig)["zigloc_socket_clients"].samples[0].value
    assert clients == 1
    wait_for(lambda: scrape(rig)["zigloc_mqtt_connected"].samples[0].value == 1, 20, "mqtt")
    assert value("zigloc_mqtt_published_total") > 0
