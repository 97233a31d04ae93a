"""Frames -> robot messages -> registry -> estimator events: the pipeline shared by the live
daemon and ``zigloc replay``. No I/O: the caller supplies the clock (monotonic seconds).

Estimator events (``gateway.estimator.events``) go to a sink (``put(event, arrival) -> bool``,
``arrival`` the gateway monotonic s the frame arrived; the daemon's estimator feed); what a
client can see (a robot joined or left, an invalid message, a coordinator reset) is published
on the state bus.
"""

from __future__ import annotations

from typing import Any, Protocol

import structlog

from gateway.core.bindings import Bindings
from gateway.core.bus import (
    CoordinatorReset,
    InvalidMessage,
    MessageRejected,
    NodeJoined,
    RobotJoined,
    RobotLeft,
    RobotSighted,
    StateBus,
)
from gateway.core.clock import MAX_SPAN_S
from gateway.core.counters import Counters
from gateway.core.ranges import RangeLimits, readings
from gateway.core.registry import Registry
from gateway.estimator import events as ev
from gateway.estimator.base import Obs
from protocol.frame import Decoded, Frame
from protocol.robot import (
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    ObservationsFrame,
    OdometryFrame,
    Ranges,
    RobotMessageError,
    SubjectKind,
    decode_frame,
)

log = structlog.get_logger("zigloc.pipeline")


class EventSink(Protocol):
    def put(self, event: ev.EstimatorEvent | ev.OdometryRun, arrival: float) -> bool: ...


FUTURE_TOLERANCE_S = 1.0  # a sample may be this far past its arrival (clock offset learning)
PIPELINE_COUNTERS = (
    "future_samples",
    "af_messages",
    "robot_errors",
    "duplicates_dropped",
    "other_endpoint",
    "unhandled",
    "resets",
    "data_confirms",
    "data_confirm_failures",
    "rejected_wrong_node",
)


class Pipeline:
    def __init__(
        self,
        registry: Registry,
        feed: EventSink,
        clock_scale: float = 1.0,
        bus: StateBus | None = None,
        bindings: Bindings | None = None,
        range_limits: RangeLimits | None = None,
    ) -> None:
        self.registry = registry
        self.bindings = bindings
        self.range_limits = range_limits or RangeLimits()
        self.feed = feed
        self.scale = clock_scale
        self.bus = bus or StateBus()
        self.counters = Counters(PIPELINE_COUNTERS)
        self.counters.group("errors_by_field")
        self._after_loss: set[int] = set()  # robots whose next event follows a radio loss

    def handle(self, frame: Frame, dec: Decoded, now: float) -> None:
        name = dec.command.full_name if dec.command else None
        f = dec.fields
        if f is None:
            return
        if name == "AF_INCOMING_MSG":
            self._incoming(f, now)
        elif name == "ZDO_END_DEVICE_ANNCE_IND":
            self._joined(f["nwk_addr"], f["ieee_addr"])
        elif name == "ZDO_TC_DEV_IND":
            self._joined(f["src_nwk_addr"], f["src_ieee_addr"])
        elif name == "ZDO_LEAVE_IND":
            self._left(f["src_addr"], bool(f["rejoin"]))
        elif name == "SYS_RESET_IND":
            self._reset(f.get("reason"))
        elif name == "AF_DATA_CONFIRM":
            self.counters["data_confirms"] += 1
            if f["status"]:
                self.counters["data_confirm_failures"] += 1
        elif name in (
            "ZDO_STATE_CHANGE_IND",
            "APP_CNF_BDB_COMMISSIONING_NOTIFICATION",
            "ZDO_MGMT_LQI_RSP",
            "ZDO_MGMT_LEAVE_RSP",
            "ZDO_MGMT_PERMIT_JOIN_RSP",
            "ZDO_PERMIT_JOIN_IND",
            "ZDO_MGMT_NWK_UPDATE_NOTIFY",
        ):
            log.debug("radio_event", command=name, **f)
        else:
            self.counters["unhandled"] += 1
            log.info("frame_unhandled", command=frame.name)

    def _joined(self, nwk: int, ieee: str) -> None:
        self.registry.announce(nwk, ieee)
        if self.bindings is not None:
            self.bindings.learn(nwk, ieee)
        self.bus.publish(NodeJoined(nwk=nwk, ieee=ieee))

    def _left(self, nwk: int, rejoin: bool) -> None:
        if self.bindings is not None and not rejoin:
            self.bindings.forget(nwk)
        rid = self.registry.leave(nwk)
        log.info("device_left", nwk=nwk, robot=rid, rejoin=rejoin)
        self.bus.publish(RobotLeft(nwk=nwk, robot=rid, rejoin=rejoin))

    def _reset(self, reason: Any) -> None:
        self.counters["resets"] += 1
        self.bus.publish(CoordinatorReset(reason=reason))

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
            self._joined(f["nwk_addr"], f["ieee_addr"])
        elif ev.name == "LEAVE":
            self._left(f["nwk_addr"], False)
        elif ev.name == "BOOT":
            self._reset("boot")
        elif ev.name == "SENT":
            self.counters["data_confirms"] += 1
        else:
            self.counters["unhandled"] += 1

    def _incoming(self, f: dict[str, Any], now: float) -> None:
        if f["dst_endpoint"] != ZIGLOC_ENDPOINT or f["cluster_id"] != ZIGLOC_CLUSTER_ID:
            self.counters["other_endpoint"] += 1
            return
        self.counters["af_messages"] += 1
        msg = decode_frame(f["data"])
        if isinstance(msg, RobotMessageError):
            self._invalid(f, msg)
            return
        if self.bindings is not None and self._rejected(msg.robot_id, f["src_addr"]):
            return
        link_known = msg.robot_id in self.registry.robots
        lost_before = self.registry.robots[msg.robot_id].lost if link_known else 0
        if not self.registry.accept(msg, f["src_addr"], f["link_quality"], f["mac_src_addr"], now):
            self.counters["duplicates_dropped"] += 1
            return
        if not link_known:
            self.bus.publish(RobotJoined(robot=msg.robot_id))
        link = self.registry.robots[msg.robot_id]
        if link.lost > lost_before:  # messages of this robot were lost just before this one
            self._after_loss.add(msg.robot_id)
        t = link.clock.to_fleet(msg.t, now * self.scale, _span(msg))
        self._events(msg, f, t, now)

    def _invalid(self, f: dict[str, Any], err: RobotMessageError) -> None:
        """An invalid message: counted (per field), logged with its bytes, published."""
        self.counters["robot_errors"] += 1
        self.counters.by("errors_by_field", err.field)
        rid = self.registry.invalid(f["src_addr"])
        log.warning(
            "robot_message_invalid",
            src=f"0x{f['src_addr']:04x}",
            field=err.field,
            reason=err.reason,
            data=f["data"].hex(),
        )
        self.bus.publish(
            InvalidMessage(nwk=f["src_addr"], robot=rid, field=err.field, reason=err.reason)
        )

    def _events(self, msg: Any, f: dict[str, Any], t: float, now: float) -> None:
        """The estimator events of an accepted message (fleet time ``t`` s)."""
        rid = msg.robot_id
        if isinstance(msg, Hello):
            # Without a start pose the robot joins by search; for a tracked robot a hello
            # without one is a reboot, and the estimator checks its track.
            self.feed.put(ev.AddRobot(t, rid, msg.start_pose), now)
        elif isinstance(msg, OdometryFrame):
            # The message's samples as one run (each holds until the next): one event, not
            # one per sample, for the same motion.
            run = self._odometry_run(msg, t, now)
            if run:  # the first message after a radio loss marks the gap (the next ones do not)
                self.feed.put(ev.OdometryRun(rid, run, self._take_loss(rid)), now)
        elif isinstance(msg, ObservationsFrame):
            obs = tuple(
                Obs(o.subject, o.kind == SubjectKind.ROBOT, o.range, o.bearing) for o in msg.items
            )
            self.feed.put(ev.Observations(t, rid, obs, self._take_loss(rid)), now)
            seen = tuple(o.subject for o in msg.items if o.kind == SubjectKind.ROBOT)
            if seen:
                self.bus.publish(RobotSighted(robot=rid, seen=seen))
        elif isinstance(msg, Ranges):
            # Beyond the codec: what needs gateway state (SPEC.md 5). Refused whole, counted
            # per field like a malformed message; the message itself was accounted for.
            err = self.range_limits.check(msg, self.registry.robots[rid].max_range_m)
            if err is not None:
                self._invalid(f, err)
                return
            self.feed.put(ev.Ranges(t, rid, readings(msg), self._take_loss(rid)), now)
            seen = tuple(o.subject for o in msg.items if o.kind == SubjectKind.ROBOT)
            if seen:
                self.bus.publish(RobotSighted(robot=rid, seen=seen))

    def _odometry_run(
        self, msg: OdometryFrame, t: float, now: float
    ) -> tuple[tuple[float, float, float], ...]:
        """The message's samples (fleet time s, v m/s, w rad/s) from its fleet time ``t``,
        less any "after" it arrived (``now``, gateway monotonic s)."""
        horizon = now * self.scale + FUTURE_TOLERANCE_S
        samples = msg.samples
        if t + samples[-1].dt <= horizon:  # offsets do not decrease (the decoder checks)
            return tuple([(t + dt, v, w) for dt, v, w in samples])
        run = []
        for dt, v, w in samples:
            if t + dt > horizon:
                # A sample "after" it arrived (SPEC allows offsets to 65.535 s; a robot
                # cannot report the future). Applied, it would move the estimator's clock
                # for every robot; dropped, it costs this robot this sample.
                self.counters["future_samples"] += 1
                log.warning(
                    "odometry_sample_in_the_future",
                    robot=msg.robot_id,
                    ahead_s=round(t + dt - now * self.scale, 3),
                )
                continue
            run.append((t + dt, v, w))
        return tuple(run)

    def _take_loss(self, robot: int) -> bool:
        """Whether messages of ``robot`` were lost just before this one (then cleared: only the
        first estimator event after a loss, command or frame, carries the gap)."""
        lost = robot in self._after_loss
        self._after_loss.discard(robot)
        return lost

    def _rejected(self, robot: int, nwk: int) -> bool:
        """A message for ``robot`` from a node not bound to it: count, log, drop (no registry,
        no estimator)."""
        assert self.bindings is not None
        r = self.bindings.check(robot, nwk)
        if r is None:
            return False
        self.counters["rejected_wrong_node"] += 1
        log.warning(
            "message_rejected_wrong_node",
            robot=robot,
            src=f"0x{nwk:04x}",
            src_ieee=r.ieee,
            bound_to=r.bound_to,
        )
        self.bus.publish(MessageRejected(robot=robot, nwk=nwk, ieee=r.ieee, bound_to=r.bound_to))
        return True

    def fleet_now(self, now: float) -> float:
        return now * self.scale


def _span(msg: Any) -> float:
    """How long after its header time an odometry message's newest plausible sample was taken
    (s; it was sent after that): what bounds its robot's clock offset beyond the header."""
    if not isinstance(msg, OdometryFrame):
        return 0.0
    newest = msg.samples[-1].dt  # offsets do not decrease (the decoder checks)
    if newest <= MAX_SPAN_S:
        return newest
    return max((s.dt for s in msg.samples if s.dt <= MAX_SPAN_S), default=0.0)
