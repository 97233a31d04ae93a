"""Prometheus metrics at ``/metrics`` (prometheus_client's text format), loopback by default.
Off unless ``[metrics]`` is configured.

A custom collector reads the gateway's state (``GatewayState``: STATUS counters, ROBOT and
POSE objects) at scrape time, so nothing is counted twice and the hot paths do no extra work;
the only bus subscription keeps the per-robot position standard deviation current. Names
follow Prometheus conventions: ``zigloc_`` prefix, base units (seconds, dBm as reported),
``_total`` for counters. Labels are bounded: robot ids (at most 254 on one network), frame
error kinds, message types and validation fields from fixed lists.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Iterator
from typing import Any

from prometheus_client import start_http_server
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    InfoMetricFamily,
)
from prometheus_client.registry import Collector, CollectorRegistry

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.config import MetricsConfig
from gateway.core.addresses import is_loopback, parse_host_port

PHASES = ("disconnected", "probing", "starting", "running", "recovering")
ROBOT_STATES = ("online", "stale", "offline")
PARSER_ERRORS = ("bad_fcs", "bad_length", "stale_partial")


def _counter(name: str, doc: str, value: float, labels: dict[str, str] | None = None) -> Any:
    m = CounterMetricFamily(name, doc, labels=list(labels or {}))
    m.add_metric(list((labels or {}).values()), value)
    return m


SCRAPE_TIMEOUT_S = 5.0  # a daemon loop this busy is reported as a failed scrape


class GatewayCollector(Collector):
    """Runs on the HTTP thread; the state is read on the daemon's event loop (the registry
    and the server change there), once per scrape."""

    def __init__(
        self,
        state: GatewayState,
        loop: asyncio.AbstractEventLoop | None = None,
        latency: Any = None,
        latency_parts: dict[str, Any] | None = None,
    ) -> None:
        self.state = state
        self.loop = loop
        self.latency = latency  # a core.counters.Histogram (runtime.feed), read at scrape time
        # The pose latency's parts (runtime.feed.LATENCY_PARTS): name -> Histogram (seconds)
        self.latency_parts = latency_parts or {}

    def _read(self) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
        return self.state.status(), self.state.robots(), self.state.poses()

    def _snapshot(self) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
        if self.loop is None or not self.loop.is_running():
            return self._read()

        async def read() -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
            return self._read()

        fut = asyncio.run_coroutine_threadsafe(read(), self.loop)
        return fut.result(SCRAPE_TIMEOUT_S)

    def collect(self) -> Iterator[Any]:
        st, robots, poses = self._snapshot()
        c = st["counters"]
        info = InfoMetricFamily("zigloc_build", "zigloc release and protocol")
        info.add_metric([], {"version": schema.RELEASE, "proto": f"{schema.PROTO_MAJOR}"})
        yield info
        phase = GaugeMetricFamily("zigloc_radio_phase", "1 for the radio's phase", labels=["phase"])
        for p in PHASES:
            phase.add_metric([p], 1.0 if st["phase"] == p else 0.0)
        yield phase
        yield GaugeMetricFamily(
            "zigloc_radio_up", "1 while the coordinator is running", value=st["phase"] == "running"
        )
        client, parser, link = c.get("client", {}), c.get("parser", {}), c.get("link", {})
        yield _counter(
            "zigloc_frames_in_total", "frames read from the radio", client.get("frames_in", 0)
        )
        yield _counter(
            "zigloc_frames_out_total", "frames written to the radio", client.get("frames_out", 0)
        )
        errs = CounterMetricFamily(
            "zigloc_frame_errors_total", "bad frames by kind", labels=["kind"]
        )
        for k in PARSER_ERRORS:
            errs.add_metric([k], parser.get(k, 0))
        errs.add_metric(["undecodable"], client.get("undecodable", 0))
        errs.add_metric(["timeout"], client.get("timeouts", 0))
        errs.add_metric(["rpc_error"], client.get("rpc_errors", 0))
        yield errs
        yield _counter(
            "zigloc_serial_skipped_bytes_total",
            "bytes skipped resyncing",
            parser.get("skipped_bytes", 0),
        )
        for key in ("port_opens", "port_lost", "resets_seen", "recoveries", "pings_failed"):
            yield _counter(f"zigloc_radio_{key}_total", f"radio link: {key}", link.get(key, 0))
        pipe = c.get("pipeline", {})
        inval = CounterMetricFamily(
            "zigloc_invalid_messages_total", "robot messages rejected, by field", labels=["field"]
        )
        for field, n in sorted(pipe.get("errors_by_field", {}).items()):
            inval.add_metric([field], n)
        yield inval
        by_type = CounterMetricFamily(
            "zigloc_robot_messages_total", "robot messages accepted, by type", labels=["type"]
        )
        for t, n in sorted(c.get("registry", {}).get("by_type", {}).items()):
            by_type.add_metric([t], n)
        yield by_type
        yield from self._robots(robots, {p["robot"]: p for p in poses})
        feed = c.get("feed", {})
        yield GaugeMetricFamily(
            "zigloc_estimator_queue_depth", "events waiting", value=feed.get("depth", 0)
        )
        drops = CounterMetricFamily(
            "zigloc_estimator_dropped_total", "estimator events dropped", labels=["kind"]
        )
        drops.add_metric(["observation"], feed.get("dropped_observations", 0))
        drops.add_metric(["odometry"], feed.get("dropped_odometry", 0))
        yield drops
        yield GaugeMetricFamily(
            "zigloc_estimator_backlog_seconds",
            "age of the oldest event waiting for the estimator",
            value=feed.get("backlog_s", 0.0),
        )
        yield _counter(
            "zigloc_estimator_merged_odometry_total",
            "odometry commands merged into one event while the estimator was behind",
            feed.get("merged_odometry", 0),
        )
        if self.latency is not None:
            buckets, total = self.latency.snapshot()
            h = HistogramMetricFamily(
                "zigloc_estimator_update_latency_seconds",
                "frame arrival to pose published",
            )
            h.add_metric([], buckets, total)
            yield h
        for name, hist in self.latency_parts.items():
            buckets, total = hist.snapshot()
            h = HistogramMetricFamily(
                f"zigloc_pose_{name}_seconds", f"pose latency part: {name.replace('_', ' ')}"
            )
            h.add_metric([], buckets, total)
            yield h
        server = c.get("server", {})
        yield GaugeMetricFamily(
            "zigloc_socket_clients", "socket API clients", value=server.get("clients", 0)
        )
        yield _counter(
            "zigloc_socket_dropped_messages_total", "objects dropped for slow clients",
            server.get("dropped_messages", 0),
        )  # fmt: skip
        if "mqtt" in c:
            m = c["mqtt"]
            yield GaugeMetricFamily(
                "zigloc_mqtt_connected", "1 while connected to the broker", value=m["connected"]
            )
            yield _counter("zigloc_mqtt_published_total", "MQTT messages published", m["published"])
            yield _counter(
                "zigloc_mqtt_publish_dropped_total", "MQTT messages dropped", m["publish_dropped"]
            )
            yield GaugeMetricFamily(
                "zigloc_mqtt_queue_depth", "MQTT messages waiting", value=m["queue_depth"]
            )

    def _robots(
        self, robots: list[dict[str, Any]], poses: dict[int, dict[str, Any]]
    ) -> Iterator[Any]:
        lab = ["robot"]
        lqi = GaugeMetricFamily("zigloc_robot_lqi", "LQI of the last hop", labels=lab)
        rssi = GaugeMetricFamily("zigloc_robot_rssi_dbm", "RSSI estimate, dBm", labels=lab)
        state = GaugeMetricFamily(
            "zigloc_robot_state", "1 for the robot's link state", labels=["robot", "state"]
        )
        age = GaugeMetricFamily(
            "zigloc_robot_last_seen_age_seconds", "since last heard", labels=lab
        )
        lost = CounterMetricFamily("zigloc_robot_lost_total", "sequence gaps", labels=lab)
        dup = CounterMetricFamily("zigloc_robot_duplicates_total", "duplicates dropped", labels=lab)
        sd = GaugeMetricFamily(
            "zigloc_robot_position_sd_meters", "1-sigma position (sqrt of mean var)", labels=lab
        )  # fmt: skip
        for r in robots:
            rid = [str(r["robot"])]
            if "lqi" in r:
                lqi.add_metric(rid, r["lqi"])
            if "rssi_dbm" in r:
                rssi.add_metric(rid, r["rssi_dbm"])
            for s in ROBOT_STATES:
                state.add_metric([rid[0], s], 1.0 if r["state"] == s else 0.0)
            if "age_s" in r:
                age.add_metric(rid, r["age_s"])
            lost.add_metric(rid, r["lost"])
            dup.add_metric(rid, r["duplicates"])
            p = poses.get(r["robot"])
            if p is not None:
                cov = p["cov"]
                sd.add_metric(rid, math.sqrt(max(0.0, (cov[0] + cov[4]) / 2)))
        yield from (lqi, rssi, state, age, lost, dup, sd)


class MetricsServer:
    """``/metrics`` on its own thread (prometheus_client's HTTP server): a scrape never runs on
    the daemon's event loop."""

    def __init__(
        self,
        cfg: MetricsConfig,
        state: GatewayState,
        latency: Any = None,
        loop: asyncio.AbstractEventLoop | None = None,
        latency_parts: dict[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.registry = CollectorRegistry()
        self.collector = GatewayCollector(state, loop, latency, latency_parts)
        self.registry.register(self.collector)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.address = ""

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        if loop is not None:
            self.collector.loop = loop
        host, port = parse_host_port(self.cfg.listen)
        if not self.cfg.allow_remote and not is_loopback(host):
            raise ValueError(
                f"metrics.listen {self.cfg.listen!r} is not loopback; set "
                "metrics.allow_remote = true to bind another address"
            )
        self._server, self._thread = start_http_server(port, addr=host, registry=self.registry)
        self.address = f"{host}:{self._server.server_address[1]}"

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
