"""Robot registry: link state and message accounting per robot (keyed by robot id).

The robot id comes from the robot messages; NWK addresses change on rejoin, so they are kept as
attributes. Per robot: NWK and IEEE address, LQI of the last hop and an RSSI estimate, whether
the last message was relayed (MacSrcAddr != SrcAddr), last heard, messages, sequence gaps (lost),
duplicates and reordered messages, firmware version, latest odometry, and a state
online / stale / offline derived from ``stale_after_s`` / ``offline_after_s``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gateway.core.clock import REBOOT_JUMP_S, ClockMap
from protocol.robot import Hello, Odometry, OdometryFrame, RobotMessage, Status, WireMessage

SEQ_WINDOW = 64  # sequence numbers remembered for duplicate detection
RSSI_FLOOR_DBM = -87.0  # CC2530 LQI is linear in RSSI over -87...+10 dBm (mac_radio.c)
RSSI_SPAN_DB = 97.0


def lqi_to_rssi(lqi: int) -> float:
    """RSSI estimate (dBm) from a CC2530 LQI; PA/LNA modules need their own offset."""
    return round(RSSI_FLOOR_DBM + lqi * RSSI_SPAN_DB / 255.0, 1)


@dataclass
class RobotLink:
    robot: int
    nwk_addr: int | None = None
    ieee_addr: str | None = None
    lqi: int | None = None
    relayed: bool = False
    last_hop: int | None = None
    last_heard: float | None = None  # gateway monotonic s
    first_heard: float | None = None
    messages: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    invalid: int = 0
    firmware: str | None = None
    spec_version: int = 1
    max_range_m: float | None = None
    start_pose: tuple[float, float, float] | None = None
    last_seq: int | None = None
    recent: set[int] = field(default_factory=set)
    odometry: tuple[float, float] | None = None  # latest (v m/s, w rad/s)
    battery_mv: int | None = None
    error_flags: int = 0
    clock: ClockMap = field(default_factory=ClockMap)
    last_t: float | None = None  # the robot's clock in its newest message, s
    restarts: int = 0  # reboots detected from sequence and clock (hello lost)
    by_type: dict[str, int] = field(default_factory=dict)

    def state(self, now: float, stale_after: float, offline_after: float) -> str:
        if self.last_heard is None:
            return "offline"
        age = now - self.last_heard
        if age <= stale_after:
            return "online"
        return "stale" if age <= offline_after else "offline"


class Registry:
    def __init__(self, stale_after_s: float = 5.0, offline_after_s: float = 30.0) -> None:
        self.robots: dict[int, RobotLink] = {}
        self.by_nwk: dict[int, int] = {}
        self.stale_after_s = stale_after_s
        self.offline_after_s = offline_after_s
        self.unknown_sources = 0
        self.announces: dict[int, str] = {}

    def announce(self, nwk: int, ieee: str) -> None:
        """ZDO_END_DEVICE_ANNCE_IND: a device joined or rejoined (robot id not yet known)."""
        self.announces[nwk] = ieee
        rid = self.by_nwk.get(nwk)
        if rid is not None:
            self.robots[rid].ieee_addr = ieee

    def leave(self, nwk: int) -> int | None:
        return self.by_nwk.pop(nwk, None)

    def accept(
        self, msg: RobotMessage | WireMessage, nwk: int, lqi: int, mac_src: int, now: float
    ) -> bool:
        """Account for ``msg``; False if it is a duplicate (to be dropped)."""
        link = self.robots.get(msg.robot_id)
        if link is None:
            link = self.robots[msg.robot_id] = RobotLink(msg.robot_id, first_heard=now)
        if link.nwk_addr != nwk:
            if link.nwk_addr is not None:
                self.by_nwk.pop(link.nwk_addr, None)
            link.nwk_addr = nwk
            link.ieee_addr = self.announces.get(nwk, link.ieee_addr)
        self.by_nwk[nwk] = msg.robot_id
        link.lqi, link.last_hop, link.relayed = lqi, mac_src, mac_src != nwk
        link.last_heard = now
        seq = msg.seq
        if isinstance(msg, Hello) and (link.last_seq is None or seq < 4):
            link.last_seq = None  # a robot (re)booting restarts its sequence
            link.recent.clear()
        elif (
            link.last_seq is not None
            and link.last_t is not None
            and ((seq - link.last_seq) & 0xFFFF) >= 0x8000
            and msg.t < link.last_t - REBOOT_JUMP_S
        ):
            # The sequence and the robot's clock went back together: a reboot whose hello was
            # lost, not 1000 reordered messages (nor 64 duplicates).
            link.restarts += 1
            link.last_seq = None
            link.recent.clear()
        link.last_t = msg.t
        if link.last_seq is not None:
            delta = (seq - link.last_seq) & 0xFFFF
            if delta == 0 or seq in link.recent:
                link.duplicates += 1
                return False
            if delta < 0x8000:
                link.lost += delta - 1
                link.last_seq = seq
            else:
                link.reordered += 1
                link.lost = max(0, link.lost - 1)  # it was counted lost when the gap opened
        else:
            link.last_seq = seq
        link.recent.add(seq)
        if len(link.recent) > SEQ_WINDOW:
            link.recent = {s for s in link.recent if ((link.last_seq - s) & 0xFFFF) < SEQ_WINDOW}
        link.messages += 1
        link.by_type[msg.type] = link.by_type.get(msg.type, 0) + 1
        if isinstance(msg, Hello):
            link.firmware = f"{msg.fw_version >> 8}.{msg.fw_version & 0xFF}"
            link.max_range_m = msg.max_range_m
            link.start_pose = msg.start_pose
        elif isinstance(msg, OdometryFrame | Odometry):
            s = msg.samples[-1]
            link.odometry = (s.v, s.w)
        elif isinstance(msg, Status):
            link.battery_mv = msg.battery_mv
            link.error_flags = msg.error_flags
        return True

    def invalid(self, nwk: int) -> int | None:
        """Count an invalid message from ``nwk``; returns its robot id when known."""
        rid = self.by_nwk.get(nwk)
        if rid is not None:
            self.robots[rid].invalid += 1
        else:
            self.unknown_sources += 1
        return rid

    def state(self, link: RobotLink, now: float) -> str:
        """``online`` / ``stale`` / ``offline`` at gateway monotonic ``now`` (s)."""
        return link.state(now, self.stale_after_s, self.offline_after_s)

    def links(self) -> list[RobotLink]:
        """Every robot's link, by robot id."""
        return [r for _, r in sorted(self.robots.items())]

    def totals(self) -> dict[str, Any]:
        t = {"messages": 0, "lost": 0, "duplicates": 0, "reordered": 0, "invalid": 0, "restarts": 0}
        for r in self.robots.values():
            for k in t:
                t[k] += getattr(r, k)
        t["invalid"] += self.unknown_sources
        by_type: dict[str, int] = {}
        for r in self.robots.values():
            for k, n in r.by_type.items():
                by_type[k] = by_type.get(k, 0) + n
        return {**t, "by_type": by_type}
