"""Prometheus metrics at ``/metrics`` (prometheus_client's text format), loopback by default.
Off unless ``[metrics]`` is configured.

``GatewayCollector`` is the policy, without I/O: it turns the gateway's state (``GatewayState``:
STATUS counters, ROBOT and POSE objects), read once per scrape, into metric families, so nothing
is counted twice and the hot paths do no extra work. ``MetricsServer`` is the shell: aiohttp on
the daemon's event loop (the state is read where it changes, no thread, no lock), behind the
listener limits of ``gateway.api.listener`` (connection cap, header deadline). A held robot
(mode 1, no ``cov``) has ``zigloc_robot_fix{mode="1"}`` and no sigma. Names
follow Prometheus conventions: ``zigloc_`` prefix, base units (seconds, dBm as reported),
``_total`` for counters. Labels are bounded: robot ids (at most 254 on one network), frame
error kinds, message types and validation fields from fixed lists.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import structlog
from aiohttp import web
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    InfoMetricFamily,
)
from prometheus_client.registry import Collector, CollectorRegistry

from gateway.api import schema
from gateway.api.handlers import GatewayState
from gateway.api.listener import ListenerLimits, serve
from gateway.config import MetricsConfig
from gateway.core.addresses import is_loopback, parse_host_port

PHASES = ("disconnected", "probing", "starting", "running", "recovering")
ROBOT_STATES = ("online", "stale", "offline")
PARSER_ERRORS = ("bad_fcs", "bad_length", "stale_partial")
FIX_MODES = (1, 3)  # a POSE's mode: 1 no fix (held: joining or relocalizing), 3 a fix

log = structlog.get_logger("zigloc.metrics")


def _counter(name: str, doc: str, value: float, labels: dict[str, str] | None = None) -> Any:
    m = CounterMetricFamily(name, doc, labels=list(labels or {}))
    m.add_metric(list((labels or {}).values()), value)
    return m


def _state_files(state: dict[str, Any]) -> Iterator[Any]:
    """The state directory's writers (journal, snapshot): failing or not, errors, bytes lost."""
    failing = GaugeMetricFamily(
        "zigloc_state_write_failing", "1 while writes of the file fail (e.g. a full disk)",
        labels=["file"],
    )  # fmt: skip
    errors = CounterMetricFamily(
        "zigloc_state_write_errors_total", "failed writes", labels=["file"]
    )
    dropped = CounterMetricFamily(
        "zigloc_state_dropped_bytes_total", "bytes not written", labels=["file"]
    )
    for name, w in sorted(state.items()):
        failing.add_metric([name], 1.0 if w.get("state") == "failing" else 0.0)
        errors.add_metric([name], w.get("write_errors", 0))
        dropped.add_metric([name], w.get("dropped_bytes", 0))
    yield from (failing, errors, dropped)


class GatewayCollector(Collector):
    """Metric families of the gateway's state, read once per ``collect`` (on the event loop)."""

    def __init__(
        self,
        state: GatewayState,
        latency: Any = None,
        latency_parts: dict[str, Any] | None = None,
    ) -> None:
        self.state = state
        self.latency = latency  # a core.counters.Histogram (runtime.feed), read at scrape time
        # The pose latency's parts (runtime.feed.LATENCY_PARTS): name -> Histogram (seconds)
        self.latency_parts = latency_parts or {}

    def collect(self) -> Iterator[Any]:
        st, robots, poses = self.state.status(), self.state.robots(), self.state.poses()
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
        yield from _radio(c)
        yield from _messages(c)
        yield from self._robots(robots, {p["robot"]: p for p in poses})
        yield from self._estimator(c.get("feed", {}))
        yield from _outputs(c)

    def _estimator(self, feed: dict[str, Any]) -> Iterator[Any]:
        """The estimator's queue, drops, backlog and the pose latency histograms."""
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
        yield _counter(
            "zigloc_estimator_newest_first_total",
            "observations applied after their robot's newer ones (late, aged) while behind",
            feed.get("newest_first", 0),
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
        fix = GaugeMetricFamily(
            "zigloc_robot_fix", "1 for the pose's mode (1 held, no fix; 3 fix)",
            labels=["robot", "mode"],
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
            if p is None:
                continue
            for mode in FIX_MODES:
                fix.add_metric([rid[0], str(mode)], 1.0 if p.get("mode") == mode else 0.0)
            cov = p.get("cov")
            if cov is not None:  # a held robot has no covariance: no sigma
                sd.add_metric(rid, math.sqrt(max(0.0, (cov[0] + cov[4]) / 2)))
        yield from (lqi, rssi, state, age, lost, dup, sd, fix)


class MetricsServer:
    """``/metrics`` over aiohttp on the daemon's event loop, behind the listener limits."""

    def __init__(
        self,
        cfg: MetricsConfig,
        state: GatewayState,
        latency: Any = None,
        latency_parts: dict[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.registry = CollectorRegistry()
        self.collector = GatewayCollector(state, latency, latency_parts)
        self.registry.register(self.collector)
        self.limits = ListenerLimits(cfg.max_connections, cfg.header_timeout_s)
        self._runner: web.AppRunner | None = None
        self._server: Any = None
        self.address = ""

    async def start(self) -> None:
        host, port = parse_host_port(self.cfg.listen)
        if not self.cfg.allow_remote and not is_loopback(host):
            raise ValueError(
                f"metrics.listen {self.cfg.listen!r} is not loopback; set "
                "metrics.allow_remote = true to bind another address"
            )
        app = web.Application(middlewares=[self.limits.middleware])
        app.router.add_get("/metrics", self._scrape)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        self._server = await serve(self._runner, host, port, self.limits)
        self.address = f"{host}:{self._server.sockets[0].getsockname()[1]}"

    async def _scrape(self, request: web.Request) -> web.Response:
        try:
            body = generate_latest(self.registry)
        except Exception:  # a fault in the collector: logged, counted, answered 500
            self.limits.counters["scrape_failures"] += 1
            log.exception("metrics_scrape_failed")
            return web.Response(status=500, text="scrape failed; see the gateway's log\n")
        return web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST})

    def report(self) -> dict[str, int]:
        return self.limits.report()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._runner is not None:
            await self._runner.cleanup()
        if self._server is not None:
            for t in list(self.limits.open):
                t.abort()
            await self._server.wait_closed()


def _radio(c: dict[str, Any]) -> Iterator[Any]:
    """The radio link: frames in and out, bad frames, skipped bytes, link events."""
    client, parser, link = c.get("client", {}), c.get("parser", {}), c.get("link", {})
    yield _counter(
        "zigloc_frames_in_total", "frames read from the radio", client.get("frames_in", 0)
    )
    yield _counter(
        "zigloc_frames_out_total", "frames written to the radio", client.get("frames_out", 0)
    )
    errs = CounterMetricFamily("zigloc_frame_errors_total", "bad frames by kind", labels=["kind"])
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


def _messages(c: dict[str, Any]) -> Iterator[Any]:
    """Robot messages rejected (by field) and accepted (by type)."""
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


def _outputs(c: dict[str, Any]) -> Iterator[Any]:
    """The socket's clients, the state files and (when on) the MQTT bridge."""
    server = c.get("server", {})
    yield GaugeMetricFamily(
        "zigloc_socket_clients", "socket API clients", value=server.get("clients", 0)
    )
    yield _counter(
        "zigloc_socket_dropped_messages_total", "objects dropped for slow clients",
        server.get("dropped_messages", 0),
    )  # fmt: skip
    yield from _state_files(c.get("state", {}))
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
