"""The site at run time: the zone tracker (``gateway.site.tracker``) as a bus subscriber.

Every published mode-3 pose goes through the tracker (its mean and 2x2 position covariance,
map frame); each ``ZoneEvent`` it returns is logged and published on the bus as a
``ZoneCrossed``, which the socket server, the web map and the MQTT bridge stream. ``zones()``
is the ``ZONES`` reply, ``site()`` the web map's ``SITE`` object.

A robot whose position is no longer known leaves its zones at once (``ZoneTracker.forget``):
a mode-1 pose (held without a fix: rebooted, silent too long, being searched) as
``no_fix``, a ``RobotLeft`` that is not a rejoin as ``left_network``, and a robot whose link
state (``link_state(robot)``) is ``offline`` at a ``check_links`` call as ``offline``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import structlog

from gateway.api import schema
from gateway.config import SiteConfig
from gateway.core.bus import PosesEstimated, RobotLeft, StateBus, ZoneCrossed
from gateway.core.counters import Counters
from gateway.site.tracker import ZoneEvent, ZoneTracker

log = structlog.get_logger("zigloc.zones")

PLAN_URL = "site/plan"


class SiteService:
    def __init__(
        self,
        cfg: SiteConfig,
        bus: StateBus,
        link_state: Callable[[int], str] | None = None,
        fleet_now: Callable[[], float] | None = None,
    ) -> None:
        """``link_state(robot)``: ``online``/``stale``/``offline``; ``fleet_now()``: fleet time
        (s), the poses' clock, for the time a robot is forgotten at."""
        self.cfg = cfg
        self.bus = bus
        self.plan = cfg.plan()
        self.link_state = link_state
        self.fleet_now = fleet_now
        self.tracker = ZoneTracker(
            cfg.zone_list(), cfg.enter_probability, cfg.leave_probability, cfg.min_dwell_s
        )
        self.counters = Counters(["poses", "events", "entered", "left", "forgotten"])
        if self.tracker.zones:
            bus.subscribe("zones", self._on_poses, PosesEstimated)
            bus.subscribe("zones-left", self._on_left, RobotLeft)

    def _on_poses(self, ev: PosesEstimated) -> None:
        for p in ev.poses:
            if p.get("mode") != 3 or "x" not in p:
                if p.get("mode") == 1 and self.tracker.tracks(p["robot"]):
                    self._forget(p["robot"], p.get("time"), "no_fix")
                continue
            self.counters["poses"] += 1
            cov = np.asarray(p["cov"], float).reshape(3, 3)[:2, :2]
            for z in self.tracker.update(
                p["robot"], p["time"], np.array([p["x"], p["y"]]), cov, p.get("robot_time")
            ):
                self._publish(z)

    def _on_left(self, ev: RobotLeft) -> None:
        if ev.robot is not None and not ev.rejoin and self.tracker.tracks(ev.robot):
            self._forget(ev.robot, None, "left_network")

    def check_links(self) -> None:
        """Every tracked robot whose link is ``offline`` leaves its zones (the daemon calls
        this about once a second)."""
        if self.link_state is None:
            return
        for rid in self.tracker.robots():
            if self.link_state(rid) == "offline":
                self._forget(rid, None, "offline")

    def _forget(self, robot: int, t: float | None, reason: str) -> None:
        """``t``: fleet time (s); None: now, by ``fleet_now`` (else the robot's last pose)."""
        if t is None:
            t = self.fleet_now() if self.fleet_now is not None else None
        self.counters["forgotten"] += 1
        for z in self.tracker.forget(robot, t, reason):
            self._publish(z)

    def _publish(self, z: ZoneEvent) -> None:
        self.counters["events"] += 1
        self.counters[z.kind] += 1
        log.info(
            "zone_" + z.kind, robot=z.robot, zone=z.zone, probability=z.probability,
            **({"reason": z.reason} if z.reason else {}),
        )  # fmt: skip
        self.bus.publish(
            ZoneCrossed(
                robot=z.robot,
                zone=z.zone,
                kind=z.kind,
                time=z.time,
                decided=z.decided,
                probability=z.probability,
                robot_time=z.robot_time,
                reason=z.reason,
            )
        )

    def zones(self) -> dict[str, Any]:
        """The ``ZONES`` reply: every zone with its occupants, every tracked robot's zones."""
        occ = self.tracker.occupancy()
        zones = [{**z.to_json(), "robots": occ[z.name]} for z in self.tracker.zones]
        robots = [
            {
                "robot": r,
                "zones": self.tracker.zones_of(r),
                "probabilities": self.tracker.probabilities(r),
            }
            for r in self.tracker.robots()
        ]
        return schema.zones_object(zones, robots)

    def site(self) -> dict[str, Any]:
        """The web map's ``SITE``: the placed plan (if any) and the zones with occupants."""
        plan = None
        if self.plan is not None:
            (a, c, e), (b, d, f) = self.plan.matrix
            refs = self.cfg.reference_points or []
            plan = {
                "url": PLAN_URL,
                "media_type": self.plan.media_type,
                "width_px": self.plan.width_px,
                "height_px": self.plan.height_px,
                "matrix": [a, b, c, d, e, f],
                "corners": [[round(x, 4), round(y, 4)] for x, y in self.plan.corners()],
                "reference_points": [
                    {"pixel": list(r["pixel"]), "map": list(r["map"])} for r in refs
                ],
            }
        return schema.site_object(plan, self.zones()["zones"])
