"""``zigloc replay FILE``: a raw-traffic journal fed back through the live pipeline.

Bytes go through the same FrameParser, Pipeline, Registry and estimator feed as in the daemon,
with the journal's timestamps as the clock, so a field capture reproduces the daemon's state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gateway.config import load_config
from gateway.core.bus import StateBus
from gateway.core.pipeline import Pipeline
from gateway.core.registry import Registry
from gateway.estimator.metrics import Track
from gateway.runtime.daemon import surveyed_map
from gateway.runtime.feed import EstimatorFeed
from gateway.runtime.journal import JournalReader
from gateway.tools.tum import write_tum
from protocol.frame import Decoded, Frame, FrameParser


@dataclass
class Replayed:
    """What a journal went through: its reader (records, skips), the parser and pipeline."""

    journal: JournalReader
    parser: FrameParser
    pipeline: Pipeline


def feed_journal(
    path: Path,
    registry: Registry,
    feed: EstimatorFeed,
    clock_scale: float,
    after_record: Callable[[], None] | None = None,
    bus: StateBus | None = None,
    on_frame: Callable[[Frame, Decoded, float], None] | None = None,
    clock: list[float] | None = None,
) -> Replayed:
    """Every record of the journal at ``path`` through a frame parser and the pipeline into
    ``feed``, processed record by record with the journal's timestamps as the clock;
    ``after_record`` runs after each. The feed is flushed at the end. ``bus`` gets what the
    pipeline publishes, ``on_frame`` every decoded frame, ``clock[0]`` the record's time (s)."""
    pipeline = Pipeline(registry, feed, clock_scale, bus)
    feed.clock_scale = clock_scale
    parser = FrameParser()
    journal = JournalReader(path)
    for t_ns, data in journal:
        now = t_ns / 1e9
        if clock is not None:
            clock[0] = now
        for f in parser.feed(data, now=now):
            dec = f.decode()
            if on_frame is not None:
                on_frame(f, dec, now)
            pipeline.handle(f, dec, now)
        feed.process_pending()
        if after_record is not None:
            after_record()
    feed.flush()
    return Replayed(journal, parser, pipeline)


def journal_feed(
    cfg: Any,
    estimator: str,
    registry: Registry,
    publish: Callable[[list[dict[str, Any]]], None],
    clock_scale: float,
    clock: list[float],
) -> EstimatorFeed:
    """An estimator feed as the daemon builds it, on the journal's clock (``clock[0]``, s):
    poses are published at ``publish_hz`` per robot of journal time, carry ``robot_time``,
    and what is published does not depend on how fast the replay runs."""
    feed = EstimatorFeed(
        cfg.estimator.filter_config(),
        estimator,
        10**9,
        publish,
        cfg.estimator.publish_hz,
        clock=lambda: clock[0],
        surveyed=surveyed_map(cfg),
        reorder_window_s=cfg.estimator.reorder_window_s,
    )
    feed.fleet_now = lambda: clock[0] * clock_scale

    def robot_time(rid: int, t: float) -> float | None:
        link = registry.robots.get(rid)
        if link is None or link.clock.offset is None:
            return None
        return t - link.clock.offset

    feed.robot_time = robot_time
    return feed


def replay_journal(
    path: Path,
    estimator: str | None = None,
    config: str | None = None,
    clock_scale: float | None = None,
    trajectory_dir: Path | None = None,
) -> dict[str, Any]:
    """``trajectory_dir``: every pose published (mode 3), one TUM file per robot."""
    cfg = load_config(config)
    name = estimator or cfg.estimator.name
    scale = clock_scale if clock_scale is not None else cfg.estimator.clock_scale
    registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
    tracks: dict[int, Track] = {}

    def publish(poses: list[dict[str, Any]]) -> None:
        for p in poses:
            if p.get("mode") == 3:
                tr = tracks.setdefault(p["robot"], Track.empty())
                tr.add(
                    p["time"], np.array([p["x"], p["y"], p["yaw"]]), np.reshape(p["cov"], (3, 3))
                )

    clock = [0.0]
    feed = journal_feed(cfg, name, registry, publish, scale, clock)
    r = feed_journal(path, registry, feed, scale, clock=clock)
    if trajectory_dir is not None:
        for rid, tr in sorted(tracks.items()):
            write_tum(Path(trajectory_dir) / f"robot{rid}.tum", tr)
    journal, parser, pipeline = r.journal, r.parser, r.pipeline
    return {
        "journal": {
            "records": journal.records,
            "skipped_bytes": journal.skipped,
            "gaps": journal.gaps,
        },
        "parser": parser.counters,
        "registry": registry.totals(),
        "pipeline": {
            "af_messages": pipeline.counters["af_messages"],
            "robot_errors": pipeline.counters["robot_errors"],
        },
        "estimator": vars(feed.est.counters),
        "poses": feed.current_poses(),
        "landmarks": len(feed.landmark_map()),
    }
