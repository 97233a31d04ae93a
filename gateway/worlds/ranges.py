"""Range-only robots for the fake coordinator: range readings as the ranges messages firmware
sends (SPEC.md 3.6), and the RSSI world's readings (robots ranging to ZigBee anchor nodes, and
to each other, by the received signal strength of their frames).

Units: metres, seconds (world time), dBm.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Protocol

import numpy as np

from gateway.estimator.events import EstimatorEvent, Observations, RangeReading, Ranges
from protocol.robot import MAX_RANGES, RangeItem, SubjectKind

MAX_WIRE_RANGE_M = 65.534  # range_mm 0..65534
MIN_WIRE_SIGMA_M, MAX_WIRE_SIGMA_M = 0.001, 32.767
MIN_WIRE_RSSI_DBM, MAX_WIRE_RSSI_DBM = -150.0, 30.0


def range_item(r: RangeReading) -> RangeItem:
    """The wire item for a reading: the range clipped to what the wire holds (0..65.534 m), as
    firmware clips its sensor's output; sigma and RSSI rounded into their wire ranges."""
    sigma = (
        r.sigma if r.sigma is None else round(_clip(r.sigma, MIN_WIRE_SIGMA_M, MAX_WIRE_SIGMA_M), 3)
    )
    rssi = (
        r.rssi if r.rssi is None else round(_clip(r.rssi, MIN_WIRE_RSSI_DBM, MAX_WIRE_RSSI_DBM), 2)
    )
    return RangeItem(
        subject=r.subject,
        kind=SubjectKind.ROBOT if r.is_robot else SubjectKind.LANDMARK,
        range=round(_clip(r.range, 0.0, MAX_WIRE_RANGE_M), 3),
        sigma=sigma,
        rssi=rssi,
    )


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(float(x), lo), hi)


def range_batches(readings: Iterable[RangeReading]) -> list[list[RangeItem]]:
    """One sensor frame's readings as the items of its ranges messages: one quality kind per
    message (σ, RSSI or none), at most :data:`MAX_RANGES` items each, in reading order."""
    by_kind: dict[int, list[RangeItem]] = {}
    for r in readings:
        if 0 <= r.subject <= 255:
            item = range_item(r)
            by_kind.setdefault(int(item.quality), []).append(item)
    return [
        items[c : c + MAX_RANGES]
        for _, items in sorted(by_kind.items())
        for c in range(0, len(items), MAX_RANGES)
    ]


class PathLossLike(Protocol):
    """A log-distance path-loss model: simulated RSSI (dBm) at distances (m), and its inverse."""

    def sample_rssi(self, d: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...

    def range_from_rssi(self, rssi_dbm: np.ndarray) -> np.ndarray: ...


def drop_bearings(events: Iterable[EstimatorEvent]) -> list[EstimatorEvent]:
    """A range+bearing event stream as a range-only fleet would report it: every sighting's
    bearing dropped, its range kept (robot-robot ranges too), with no σ of its own (the sensor
    model's); every other event unchanged."""
    out: list[EstimatorEvent] = []
    for e in events:
        if isinstance(e, Observations):
            items = tuple(RangeReading(o.subject, o.is_robot, o.range, None, None) for o in e.items)
            e = Ranges(e.t, e.robot, items)
        out.append(e)
    return out


def rssi_frames(
    truth: dict[int, np.ndarray],
    anchors: dict[int, np.ndarray],
    model: PathLossLike,
    rng: np.random.Generator,
    period_s: float = 0.5,
    sensitivity_dbm: float = -95.0,
    robot_ranges: bool = True,
) -> list[Ranges]:
    """Every ``period_s`` (each robot at its own phase) a robot hears every anchor, and with
    ``robot_ranges`` every other robot, whose frame arrives above ``sensitivity_dbm``: RSSI
    drawn from ``model`` at the true distance, range = the model inverted (what a robot's
    firmware computes from its own path-loss parameters). ``truth``: robot -> (T, 4) t, x, y,
    theta; ``anchors``: id -> (x, y) m."""
    ids = sorted(truth)
    t0 = max(float(truth[r][0, 0]) for r in ids)
    t1 = min(float(truth[r][-1, 0]) for r in ids)
    anchor_ids = sorted(anchors)
    anchor_xy = np.array([anchors[a] for a in anchor_ids], float).reshape(-1, 2)
    frames = []
    for rid in ids:
        times = np.round(np.arange(t0 + rng.uniform(0, period_s), t1, period_s), 3)  # ms clock
        xy = _positions(truth[rid], times)
        others = [o for o in ids if o != rid] if robot_ranges else []
        subjects = [*((a, False) for a in anchor_ids), *((o, True) for o in others)]
        targets = np.concatenate(
            [np.broadcast_to(anchor_xy, (len(times), *anchor_xy.shape)),
             np.stack([_positions(truth[o], times) for o in others], axis=1)
             if others else np.zeros((len(times), 0, 2))],
            axis=1,
        )  # fmt: skip
        d = np.hypot(*(targets - xy[:, None, :]).transpose(2, 0, 1))
        rssi = model.sample_rssi(d, rng)
        rng_m = model.range_from_rssi(rssi)
        for k, t in enumerate(times):
            heard = np.flatnonzero(rssi[k] >= sensitivity_dbm)
            readings = tuple(
                RangeReading(
                    subjects[j][0], subjects[j][1], float(rng_m[k, j]), None, float(rssi[k, j])
                )
                for j in heard
            )
            if readings:
                frames.append(Ranges(float(t), rid, readings))
    frames.sort(key=lambda f: (f.t, f.robot))
    return frames


def _positions(tr: np.ndarray, times: Sequence[float] | np.ndarray) -> np.ndarray:
    return np.column_stack(
        [np.interp(times, tr[:, 0], tr[:, 1]), np.interp(times, tr[:, 0], tr[:, 2])]
    )
