"""``zigloc replay FILE``: a raw-traffic journal fed back through the live pipeline.

Bytes go through the same FrameParser, Pipeline, Registry and estimator feed as in the daemon,
with the journal's timestamps as the clock, so a field capture reproduces the daemon's state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.config import load_config
from gateway.core.pipeline import Pipeline
from gateway.core.registry import Registry
from gateway.runtime.feed import EstimatorFeed
from gateway.runtime.journal import JournalReader
from protocol.frame import FrameParser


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
) -> Replayed:
    """Every record of the journal at ``path`` through a frame parser and the pipeline into
    ``feed``, processed record by record with the journal's timestamps as the clock;
    ``after_record`` runs after each. The feed is flushed at the end."""
    pipeline = Pipeline(registry, feed, clock_scale)
    parser = FrameParser()
    journal = JournalReader(path)
    for t_ns, data in journal:
        now = t_ns / 1e9
        for f in parser.feed(data, now=now):
            pipeline.handle(f, f.decode(), now)
        feed.process_pending()
        if after_record is not None:
            after_record()
    feed.flush()
    return Replayed(journal, parser, pipeline)


def replay_journal(
    path: Path,
    estimator: str | None = None,
    config: str | None = None,
    clock_scale: float | None = None,
) -> dict[str, Any]:
    cfg = load_config(config)
    name = estimator or cfg.estimator.name
    scale = clock_scale if clock_scale is not None else cfg.estimator.clock_scale
    registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
    feed = EstimatorFeed(
        cfg.estimator.filter_config(),
        name,
        10**9,
        lambda poses: None,
        cfg.estimator.publish_hz,
        surveyed=cfg.map.surveyed(),
    )
    r = feed_journal(path, registry, feed, scale)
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
