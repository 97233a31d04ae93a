"""The daemon's state as every output reads it (``gateway.api.handlers.GatewayState``): the
radio link, the registry and the estimator feed, turned into schema objects.

``counter_sources`` names every component's counters; ``STATUS`` reports them all, in the one
form ``gateway.core.counters.Counters`` gives them (name -> int, labelled groups nested).
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable
from typing import Any

from gateway.api import schema
from gateway.core.registry import Registry
from gateway.runtime.feed import EstimatorFeed
from gateway.runtime.link import RadioLink


class DaemonState:
    def __init__(
        self,
        link: RadioLink,
        registry: Registry,
        feed: EstimatorFeed,
        estimator: str,
        counter_sources: dict[str, Callable[[], dict[str, Any]]],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.registry = registry
        self.feed = feed
        self.estimator = estimator
        self.counter_sources = counter_sources
        self.clock = clock
        self.started = clock()
        self.network: Any = None  # gateway.runtime.network.NetworkManager (set by the daemon)
        self.site: Any = None  # gateway.runtime.site.SiteService, set by the daemon
        self.history_store: Any = None  # gateway.runtime.history.HistoryStore, or None (off)

    def network_ops(self) -> Any:
        return self.network

    def device(self) -> dict[str, Any]:
        return self.link.device()

    def robots(self) -> list[dict[str, Any]]:
        now = self.clock()
        return [
            schema.robot_object(link, self.registry.state(link, now), now)
            for link in self.registry.links()
        ]

    def poses(self) -> list[dict[str, Any]]:
        return self.feed.current_poses()

    def landmarks(self) -> list[dict[str, Any]]:
        return self.feed.landmark_map()

    def counters(self) -> dict[str, Any]:
        return {name: source() for name, source in self.counter_sources.items()}

    def status(self) -> dict[str, Any]:
        return schema.status_object(
            uptime_s=self.clock() - self.started,
            phase=self.link.phase.value,
            status=self.link.status_text,
            device=self.device(),
            estimator=self.estimator,
            robots=self.robots(),
            counters=self.counters(),
            estimator_phase=self.feed.phase,
            latency=self.feed.counters.latency_json(),
        )

    def zones(self) -> dict[str, Any]:
        if self.site is None:
            return schema.zones_object([], [])
        return self.site.zones()

    def site_object(self) -> dict[str, Any]:
        if self.site is None:
            return schema.site_object(None, [])
        return self.site.site()

    def history(self, req: dict[str, Any]) -> dict[str, Any]:
        """The ``HISTORY`` reply; ``ValueError`` (an ERROR to the client) when it is off."""
        if self.history_store is None:
            raise ValueError("the pose history is off ([history] enabled = false)")
        try:
            return self.history_store.answer(req)
        except LookupError as exc:
            raise ValueError(str(exc)) from None
        except sqlite3.Error as exc:
            raise ValueError(f"the history database cannot be read: {exc}") from None
