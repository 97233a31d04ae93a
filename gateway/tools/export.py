"""``zigloc export JOURNAL --mcap OUT.mcap``: a raw journal replayed through the real pipeline
and estimator (as ``zigloc replay`` does, on the journal's clock) into an MCAP file with the
live Foxglove channels (``gateway.outputs.foxglove.channels``): poses, transforms, scene,
estimates, links and the map once a second of journal time, faults. ``raw``: also every
decoded ZNP frame and every robot message as JSON (protocol debugging). Stamps are fleet
time (the journal's monotonic clock times the clock scale), not Unix time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from gateway.api import schema
from gateway.config import load_config
from gateway.core.bus import (
    CoordinatorReset,
    InvalidMessage,
    RobotLeft,
    RobotSighted,
    StateBus,
)
from gateway.core.registry import Registry
from gateway.outputs.foxglove.channels import ChannelBuilder, Message, fault_log
from gateway.outputs.foxglove.recording import McapFile
from gateway.tools.replay import feed_journal, journal_feed
from protocol.frame import Decoded, Frame
from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_ENDPOINT, RobotMessageError, decode_message

STATE_PERIOD_S = 1.0  # journal seconds between links / map messages


@contextlib.contextmanager
def _mcap_or_nothing(out: Path) -> Iterator[McapFile]:
    """``out`` as an MCAP file, closed at the end; removed if the export fails midway."""
    mcap = McapFile(out)
    try:
        yield mcap
    except BaseException:
        mcap.close()
        out.unlink(missing_ok=True)
        raise
    mcap.close()


def _write(mcap: McapFile, msgs: list[Message]) -> None:
    for m in msgs:
        mcap.write(m.topic, m.schema, m.data(), m.stamp_ns)


def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes | bytearray):
        return bytes(v).hex()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if hasattr(v, "value") and hasattr(v, "name"):
        return v.name.lower()
    return v


def frame_json(fr: Frame, dec: Decoded) -> dict[str, Any]:
    """A decoded frame as ``zigloc decode`` prints it."""
    sub = fr.subsystem
    obj: dict[str, Any] = {
        "type": fr.type.name,
        "subsystem": sub.name if hasattr(sub, "name") else sub,
        "command": dec.command.name if dec.command else None,
        "cmd0": fr.cmd0,
        "cmd1": fr.cmd1,
        "payload": fr.payload.hex(),
    }
    if dec.fields is not None:
        obj["fields"] = _jsonable(dec.fields)
    elif dec.error:
        obj["error"] = dec.error
    return obj


def robot_json(fields: dict[str, Any]) -> dict[str, Any] | None:
    """An AF_INCOMING_MSG's robot message (or why it is invalid), with its radio source."""
    if (
        fields.get("dst_endpoint") != ZIGLOC_ENDPOINT
        or fields.get("cluster_id") != ZIGLOC_CLUSTER_ID
    ):
        return None
    msg = decode_message(fields["data"])
    out: dict[str, Any] = {"nwk": fields["src_addr"], "lqi": fields.get("link_quality")}
    if isinstance(msg, RobotMessageError):
        out["robot_error"] = {"field": msg.field, "reason": msg.reason}
    else:
        out["robot"] = _jsonable(msg.model_dump(mode="json"))
        out["type"] = type(msg).__name__
    return out


class _Exporter:
    """The journal's state as messages, written to one MCAP file."""

    def __init__(self, out: McapFile, registry: Registry, scale: float, raw: bool) -> None:
        self.out = out
        self.registry = registry
        self.scale = scale
        self.raw = raw
        self.builder = ChannelBuilder(epoch_s=0.0)
        self.clock = [0.0]
        self.next_state = -1.0
        self.feed: Any = None

    def t(self) -> float:
        return self.clock[0] * self.scale

    def write(self, msgs: list[Message]) -> None:
        _write(self.out, msgs)

    def poses(self, poses: list[dict[str, Any]]) -> None:
        """One estimator step's poses: one tick of the pose channels (every pose kept)."""
        self.write(self.builder.pose_tick(poses))

    def event(self, ev: Any) -> None:
        if isinstance(ev, RobotSighted):
            self.write(self.builder.sightings([(ev.robot, list(ev.seen))], self.t()))
        elif (fault := fault_log(ev)) is not None:
            self.write(self.builder.log(*fault, self.t()))

    def frame(self, fr: Frame, dec: Decoded, now: float) -> None:
        self.write(self.builder.raw_frame(frame_json(fr, dec), now * self.scale))
        if dec.fields is not None and dec.command and dec.command.full_name == "AF_INCOMING_MSG":
            rob = robot_json(dec.fields)
            if rob is not None:
                self.write(self.builder.raw_robot(rob, now * self.scale))

    def after_record(self) -> None:
        t = self.t()
        if t < self.next_state:
            return
        self.next_state = t + STATE_PERIOD_S
        now = self.clock[0]
        robots = [
            schema.robot_object(link, self.registry.state(link, now), now)
            for link in self.registry.links()
        ]
        self.write(self.builder.links(schema.robots_object(robots), t))
        self.write(self.builder.landmarks(schema.map_object(self.feed.landmark_map()), t))


def export_journal(
    journal: Path,
    out: Path,
    estimator: str | None = None,
    config: str | None = None,
    clock_scale: float | None = None,
    raw: bool = False,
) -> dict[str, Any]:
    """Write ``out``; returns what was replayed and written. ``ValueError`` (one line) for a
    file that is not a journal or has no records."""
    cfg = load_config(config)
    name = estimator or cfg.estimator.name
    scale = clock_scale if clock_scale is not None else cfg.estimator.clock_scale
    with journal.open("rb") as f:
        head = f.read(4)
    if not head:
        raise ValueError(f"{journal} is empty: no records to export")
    registry = Registry(cfg.registry.stale_after_s, cfg.registry.offline_after_s)
    with _mcap_or_nothing(out) as mcap:
        ex = _Exporter(mcap, registry, scale, raw)
        feed = journal_feed(cfg, name, registry, ex.poses, scale, ex.clock)
        ex.feed = feed
        bus = StateBus()
        bus.subscribe("export", ex.event, RobotSighted, InvalidMessage, RobotLeft, CoordinatorReset)
        r = feed_journal(
            journal, registry, feed, scale, ex.after_record, bus=bus,
            on_frame=ex.frame if raw else None, clock=ex.clock,
        )  # fmt: skip
        ex.next_state = -1.0
        ex.after_record()  # the final links and map
    return {
        "journal": {"records": r.journal.records, "skipped_bytes": r.journal.skipped},
        "messages": mcap.messages,
        "bytes": out.stat().st_size,
        "robots": sorted(ex.builder.poses),
    }


def export_dataset(
    directory: Path,
    out: Path,
    estimator: str,
    cfg: Any,
    duration: float | None = None,
    robots: list[int] | None = None,
) -> dict[str, Any]:
    """An MRCLAM directory through the evaluation (``zigloc eval mrclam``: the same events,
    estimator and sampling) into ``out``: each sample of each robot's estimate (the poses
    ``--trajectory-dir`` writes as TUM, unrounded), its ground truth on
    ``/truth/robots/<id>/pose`` at the same times, and the final map. Stamps are data-set
    seconds (Unix time, as MRCLAM's logs)."""
    from gateway.tools.evaluate import run_mrclam

    res = run_mrclam(directory, estimator, cfg, robots, duration)
    tracks, truth, est = res["_tracks"], res["_truth"], res["_estimator"]
    ticks: dict[float, list[tuple[int, int]]] = {}
    for rid, tr in tracks.items():
        for i, t in enumerate(tr.t):
            ticks.setdefault(t, []).append((rid, i))
    builder = ChannelBuilder(epoch_s=0.0)
    with _mcap_or_nothing(out) as mcap:
        for t in sorted(ticks):
            poses = []
            for rid, i in sorted(ticks[t]):
                m, c = tracks[rid].mean[i], tracks[rid].cov[i]
                poses.append({"robot": rid, "time": t, "mode": 3, "x": float(m[0]),
                              "y": float(m[1]), "yaw": float(m[2]),
                              "cov": [float(v) for v in np.asarray(c).reshape(-1)]})  # fmt: skip
            _write(mcap, builder.pose_tick(poses))
            true = {str(rid): truth[rid][i].tolist() for rid, i in ticks[t]}
            _write(mcap, builder.truth({"robots": true}, t))
        lms = [schema.landmark_object(k, m, c) for k, (m, c) in sorted(est.landmarks().items())]
        _write(mcap, builder.landmarks(schema.map_object(lms), max(ticks, default=0.0)))
    return {
        "dataset": str(directory),
        "rmse_position_m": res.get("rmse_position_m"),
        "messages": mcap.messages,
        "bytes": out.stat().st_size,
        "robots": sorted(tracks),
    }
