"""Frames -> robot messages -> registry -> estimator events: the pipeline shared by the live
daemon and ``zigloc replay``. No I/O: the caller supplies the clock (monotonic seconds).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import structlog

from gateway.core.registry import Registry
from gateway.estimator.base import Obs
from gateway.runtime.feed import EstimatorFeed, FeedEvent
from protocol.frame import Decoded, Frame
from protocol.robot import (
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    Observations,
    Odometry,
    RobotMessageError,
    SubjectKind,
    decode_message,
)

log = structlog.get_logger("zigloc.pipeline")


@dataclass
class PipelineCounters:
    af_messages: int = 0
    other_endpoint: int = 0
    robot_errors: int = 0
    duplicates_dropped: int = 0
    data_confirms: int = 0
    data_confirm_failures: int = 0
    unhandled: int = 0
    resets: int = 0
    errors_by_field: dict[str, int] = field(default_factory=dict)


class Pipeline:
    def __init__(
        self,
        registry: Registry,
        feed: EstimatorFeed,
        clock_scale: float = 1.0,
        on_reset: Callable[[dict[str, Any]], None] | None = None,
        on_link: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.registry = registry
        self.feed = feed
        self.scale = clock_scale
        self.on_reset = on_reset
        self.on_link = on_link
        self.counters = PipelineCounters()

    def handle(self, frame: Frame, dec: Decoded, now: float) -> None:
        name = dec.command.full_name if dec.command else None
        f = dec.fields
        if f is None:
            return
        if name == "AF_INCOMING_MSG":
            self._incoming(f, now)
        elif name == "ZDO_END_DEVICE_ANNCE_IND":
            self.registry.announce(f["nwk_addr"], f["ieee_addr"])
        elif name == "ZDO_LEAVE_IND":
            rid = self.registry.leave(f["src_addr"])
            log.info("device_left", nwk=f["src_addr"], robot=rid, rejoin=f["rejoin"])
        elif name == "SYS_RESET_IND":
            self.counters.resets += 1
            if self.on_reset:
                self.on_reset(f)
        elif name == "AF_DATA_CONFIRM":
            self.counters.data_confirms += 1
            if f["status"]:
                self.counters.data_confirm_failures += 1
        elif name in (
            "ZDO_STATE_CHANGE_IND",
            "APP_CNF_BDB_COMMISSIONING_NOTIFICATION",
            "ZDO_TC_DEV_IND",
            "ZDO_MGMT_LQI_RSP",
        ):
            log.debug("radio_event", command=name, **f)
        else:
            self.counters.unhandled += 1
            log.info("frame_unhandled", command=frame.name)

    def handle_at(self, ev: Any, now: float) -> None:
        """An unsolicited AT event (``+RX``, ``+JOIN``, ``+LEAVE``, ``+BOOT``)."""
        f = ev.fields
        if ev.name == "RX":
            self._incoming(
                {
                    "dst_endpoint": f["endpoint"],
                    "cluster_id": f["cluster_id"],
                    "src_addr": f["src_addr"],
                    "link_quality": f["link_quality"],
                    "mac_src_addr": f["src_addr"],
                    "data": f["data"],
                },
                now,
            )
        elif ev.name == "JOIN":
            self.registry.announce(f["nwk_addr"], f["ieee_addr"])
        elif ev.name == "LEAVE":
            self.registry.leave(f["nwk_addr"])
        elif ev.name == "BOOT":
            self.counters.resets += 1
            if self.on_reset:
                self.on_reset({"reason": "boot"})
        elif ev.name == "SENT":
            self.counters.data_confirms += 1
        else:
            self.counters.unhandled += 1

    def _incoming(self, f: dict[str, Any], now: float) -> None:
        if f["dst_endpoint"] != ZIGLOC_ENDPOINT or f["cluster_id"] != ZIGLOC_CLUSTER_ID:
            self.counters.other_endpoint += 1
            return
        self.counters.af_messages += 1
        msg = decode_message(f["data"])
        if isinstance(msg, RobotMessageError):
            self.counters.robot_errors += 1
            self.counters.errors_by_field[msg.field] = (
                self.counters.errors_by_field.get(msg.field, 0) + 1
            )
            self.registry.invalid(f["src_addr"])
            log.warning(
                "robot_message_invalid",
                src=f"0x{f['src_addr']:04x}",
                field=msg.field,
                reason=msg.reason,
                data=f["data"].hex(),
            )
            return
        link_known = msg.robot_id in self.registry.robots
        if not self.registry.accept(msg, f["src_addr"], f["link_quality"], f["mac_src_addr"], now):
            self.counters.duplicates_dropped += 1
            return
        if not link_known and self.on_link:
            self.on_link({"class": "LINK", "robot": msg.robot_id, "state": "online"})
        link = self.registry.robots[msg.robot_id]
        t = link.clock.to_fleet(msg.t, now * self.scale)
        rid = msg.robot_id
        if isinstance(msg, Hello):
            if msg.start_pose is not None:
                self.feed.put(FeedEvent("add", rid, t, now, pose=msg.start_pose))
        elif isinstance(msg, Odometry):
            for s in msg.samples:
                self.feed.put(FeedEvent("odometry", rid, t + s.dt, now, v=s.v, w=s.w))
        elif isinstance(msg, Observations):
            obs = tuple(
                Obs(o.subject, o.kind == SubjectKind.ROBOT, o.range, o.bearing) for o in msg.items
            )
            self.feed.put(FeedEvent("observe", rid, t, now, obs=obs))

    def fleet_now(self, now: float) -> float:
        return now * self.scale
