"""The network over MQTT (zigbee2mqtt's requests) and the socket: ``bridge/request/permit_join``
opens joining on the coordinator, ``bridge/request/networkmap`` (and socket ``NETWORK``,
``zigloc network``) walk the LQI tables, raw and graphviz, showing which robot relays which."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import ROOT, Broker, Rig, control, wait_for
from tests.test_mqtt import Subscriber, mqtt_daemon


def test_permit_join_and_networkmap_over_mqtt_and_the_socket(rig: Rig, broker: Broker) -> None:
    sub = Subscriber(broker, "zigloc/lab/bridge/response/#")
    try:
        mqtt_daemon(rig, broker, "lab")
        wait_for(lambda: len(rig.request("ROBOTS")["robots"]) == 3, 30, "robots")
        req = "zigloc/lab/bridge/request/"
        assert not control(rig.ctl, "join 00:12:4b:00:aa:bb:cc:01")["joined"]  # closed at start
        sub.publish(req + "permit_join", json.dumps({"time": 30, "transaction": "pj"}))
        pj = wait_for(lambda: sub.last("zigloc/lab/bridge/response/permit_join"), 20, "reply")
        assert pj == {"status": "ok", "data": {"time": 30, "value": True}, "transaction": "pj"}
        assert control(rig.ctl, "join 00:12:4b:00:aa:bb:cc:02")["joined"]
        sub.publish(req + "permit_join", json.dumps({"time": 999}))
        wait_for(lambda: len(sub.on(r".*/response/permit_join")) == 2, 20, "error reply")
        assert sub.on(r".*/response/permit_join")[1][1]["status"] == "error"

        assert control(rig.ctl, "relay 3 2")["ok"]  # robot 2 now relays robot 3
        wait_for(
            lambda: next(r for r in rig.request("ROBOTS")["robots"] if r["robot"] == 3)["relayed"],
            10,
            "robot 3 relayed",
        )
        sub.publish(req + "networkmap", json.dumps({"type": "raw", "transaction": 1}))
        sub.publish(req + "networkmap", json.dumps({"type": "graphviz"}))
        wait_for(lambda: len(sub.on(r".*/response/networkmap")) == 2, 30, "two maps")
        (_, raw), (_, dot) = sub.on(r".*/response/networkmap")
        assert raw["status"] == "ok" and raw["transaction"] == 1
        net = raw["data"]["value"]
        robots = {n["ieee"]: n.get("robot") for n in net["nodes"]}
        links = {(robots.get(x["source"], "c"), robots.get(x["target"], "c"), x["relationship"])
                 for x in net["links"]}  # fmt: skip
        assert (None, 2, "child") in links  # the coordinator (no robot) sees robot 2
        assert (2, 3, "child") in links  # robot 2's table holds robot 3: it relays it
        assert all(0 <= x["lqi"] <= 255 for x in net["links"])
        assert dot["data"]["value"].startswith("digraph")
        r2 = next(n["ieee"] for n in net["nodes"] if n.get("robot") == 2)
        r3 = next(n["ieee"] for n in net["nodes"] if n.get("robot") == 3)
        assert f'"{r2}" -> "{r3}"' in dot["data"]["value"]
        sock = rig.request("NETWORK")
        assert sock["class"] == "NETWORK" and len(sock["links"]) == len(net["links"])
        out = subprocess.run(
            [sys.executable, "-m", "gateway", "network", "--socket", str(rig.sock)],
            capture_output=True, text=True, cwd=ROOT, timeout=60,
        )  # fmt: skip
        assert out.returncode == 0 and "robot 2 -> robot 3" in " ".join(out.stdout.split())
    finally:
        sub.close()
