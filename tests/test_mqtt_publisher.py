"""The MQTT publishing policy without a broker: state and time in, ``Publish`` values out."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pytest

from gateway.config import MqttConfig
from gateway.core.bus import DeviceChanged, PosesEstimated, RobotJoined, RobotSighted
from gateway.outputs.mqtt import MqttPublisher, Publish
from gateway.outputs.mqtt.requests import MAX_REQUEST_BYTES, REQUESTS


class FixedState:
    """A GatewayState over plain lists the test sets."""

    def __init__(self) -> None:
        self.robot_list: list[dict[str, Any]] = []
        self.pose_list: list[dict[str, Any]] = []
        self.landmark_list: list[dict[str, Any]] = []
        self.phase = "running"

    def status(self) -> dict[str, Any]:
        return {"phase": self.phase, "status": "ok", "robots": len(self.robot_list), "uptime_s": 1}

    def device(self) -> dict[str, Any]:
        return {"path": "/dev/pts/9", "phase": self.phase, "firmware": "2.6.3"}

    def robots(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self.robot_list]

    def poses(self) -> list[dict[str, Any]]:
        return [dict(p) for p in self.pose_list]

    def landmarks(self) -> list[dict[str, Any]]:
        return list(self.landmark_list)


def robot(rid: int, state: str = "online") -> dict[str, Any]:
    return {"class": "ROBOT", "robot": rid, "state": state, "lqi": 200, "lost": 0}


def pose(rid: int, x: float = 1.0) -> dict[str, Any]:
    cov = [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001]
    return {"class": "POSE", "robot": rid, "x": x, "y": 2.0, "yaw": 0.1, "cov": cov, "mode": 0}


@pytest.fixture
def pub() -> MqttPublisher:
    st = FixedState()
    st.robot_list = [robot(1), robot(2)]
    return MqttPublisher(MqttConfig(gateway_id="lab", pose_hz=2.0, map_interval_s=5.0), st)


def topics(msgs: list[Publish]) -> list[str]:
    return [m.topic for m in msgs]


def body(m: Publish) -> Any:
    return json.loads(m.payload)


def test_publish_values_are_frozen(pub: MqttPublisher) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        pub.offline.topic = "x"  # type: ignore[misc]
    assert pub.offline == Publish("zigloc/lab/bridge/state", b'{"state":"offline"}', True, 1)


def test_session_start_says_online_and_publishes_discovery(pub: MqttPublisher) -> None:
    out = pub.session_start(0.0)
    assert out[0] == Publish("zigloc/lab/bridge/state", b'{"state":"online"}', True, 1)
    disc = [m for m in out if m.topic.startswith("homeassistant/")]
    assert len(disc) == 1 + 2 * 5 and all(m.retain and m.qos == 1 for m in disc)
    assert pub.counters["discovery_published"] == 11


def test_first_step_publishes_info_links_devices_then_only_changes(pub: MqttPublisher) -> None:
    pub.session_start(0.0)
    out, _ = pub.step(0.0)
    t = topics(out)
    assert t[0] == "zigloc/lab/bridge/info"
    assert "zigloc/lab/robot_1/availability" in t and "zigloc/lab/robot_2/availability" in t
    assert "zigloc/lab/robot_1" in t  # the link alone: no estimate yet
    assert body(next(m for m in out if m.topic == "zigloc/lab/robot_1"))["mode"] == 1
    assert t.count("zigloc/lab/bridge/devices") == 1
    again, _ = pub.step(1.5)  # nothing changed
    assert again == []
    pub.state.robot_list[1]["state"] = "offline"  # type: ignore[attr-defined]
    changed, _ = pub.step(3.0)
    assert topics(changed) == [
        "zigloc/lab/robot_2/availability",
        "zigloc/lab/robot_2",  # no estimate yet: its link state goes with it
        "zigloc/lab/bridge/devices",
    ]
    assert body(changed[0]) == {"state": "offline"} and body(changed[1])["state"] == "offline"


def test_poses_are_paced_per_robot_latest_wins(pub: MqttPublisher) -> None:
    pub.session_start(0.0)
    pub.step(0.0)
    assert pub.on_event(PosesEstimated(poses=(pose(1, 1.0),)), 10.0)
    out, wake = pub.step(10.0)
    assert topics(out) == ["zigloc/lab/robot_1"] and wake is None
    assert body(out[0])["x"] == 1.0 and out[0].retain
    pub.on_event(PosesEstimated(poses=(pose(1, 2.0),)), 10.1)  # before 1/pose_hz = 0.5 s
    pub.on_event(PosesEstimated(poses=(pose(1, 3.0),)), 10.2)
    out, wake = pub.step(10.2)
    assert out == [] and wake == pytest.approx(0.3)
    out, _ = pub.step(10.5)
    assert [body(m)["x"] for m in out] == [3.0]


def test_bus_events_dispatch_and_unknown_ones_are_ignored(pub: MqttPublisher) -> None:
    assert pub.on_event(RobotJoined(robot=7), 0.0)
    assert pub.on_event(DeviceChanged(up=False, device={}), 0.0)
    assert not pub.on_event(RobotSighted(robot=1, seen=(2,)), 0.0)
    out, _ = pub.step(0.0)
    events = [body(m) for m in out if m.topic == "zigloc/lab/bridge/event"]
    assert [e["type"] for e in events] == ["robot_joined", "radio_down"]
    assert events[0]["data"] == {"robot": 7}


def test_event_queue_is_bounded_and_drops_are_counted() -> None:
    pub = MqttPublisher(MqttConfig(gateway_id="lab", queue_size=16), FixedState())
    for i in range(20):
        pub.on_event(RobotJoined(robot=i), 0.0)
    assert len(pub.events) == 16 and pub.report()["publish_dropped"] == 4


def test_one_reset_forgets_everything_for_a_birth_message(pub: MqttPublisher) -> None:
    pub.session_start(0.0)
    pub.step(0.0)
    assert pub.on_message("homeassistant/status", b"offline", 1.0) == []
    out = pub.on_message("homeassistant/status", b"online\n", 1.0)
    assert len(out) == 11 and pub.counters["birth_messages"] == 1
    again, _ = pub.step(1.0)  # info, availability and devices again: the memory was reset
    assert {"zigloc/lab/bridge/info", "zigloc/lab/bridge/devices"} <= set(topics(again))


def test_map_at_most_every_interval_and_only_when_changed(pub: MqttPublisher) -> None:
    st = pub.state
    st.landmark_list = [{"id": 6, "x": 1.0, "y": 2.0}]  # type: ignore[attr-defined]
    pub.session_start(0.0)
    assert "zigloc/lab/map" in topics(pub.step(0.0)[0])
    st.landmark_list = [{"id": 6, "x": 1.5, "y": 2.0}]  # type: ignore[attr-defined]
    assert "zigloc/lab/map" not in topics(pub.step(2.0)[0])
    assert "zigloc/lab/map" in topics(pub.step(5.5)[0])
    assert "zigloc/lab/map" not in topics(pub.step(11.0)[0])  # unchanged


def test_every_request_in_the_table_answers(pub: MqttPublisher) -> None:
    for name in REQUESTS:
        reply = pub.answer(name, b'{"transaction": 5}')
        assert reply.topic == f"zigloc/lab/bridge/response/{name}"
        assert body(reply)["status"] == "ok" and body(reply)["transaction"] == 5
    assert body(pub.answer("health_check", b""))["data"]["healthy"] is True


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (b"[" * 100_000, "at most"),  # huge
        (b"[" * 50_000, "nested too deep"),  # deep, under the size limit
        (b'{"a":' * 6_000 + b"1" + b"}" * 6_000, "nested too deep"),
        (b"{not json", "not JSON"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
        (b'{"transaction": ' + b"[" * 10 + b"]" * 10 + b"}", "transaction"),
        (b'{"transaction": "' + b"t" * 300 + b'"}', "transaction"),
    ],
)
def test_a_request_that_cannot_be_parsed_gets_an_error_reply(
    pub: MqttPublisher, payload: bytes, words: str
) -> None:
    reply = pub.on_message("zigloc/lab/bridge/request/health_check", payload, 0.0)
    assert len(reply) == 1
    obj = body(reply[0])
    assert obj["status"] == "error" and words in obj["error"], obj
    assert pub.counters["bad_requests"] == 1
    assert len(b"[" * 100_000) > MAX_REQUEST_BYTES


def test_unknown_request_and_a_failing_handler_get_error_replies(pub: MqttPublisher) -> None:
    assert "unknown request" in body(pub.answer("reboot", b'{"transaction": "r"}'))["error"]
    assert body(pub.answer("reboot", b'{"transaction": "r"}'))["transaction"] == "r"

    def broken(*_: Any) -> list[dict[str, Any]]:
        raise RuntimeError("state unavailable")

    pub.state.robots = broken  # type: ignore[method-assign]
    reply = body(pub.answer("robots", b""))
    assert reply == {"status": "error", "error": "internal error: RuntimeError"}
    assert pub.counters["request_failures"] == 1
