"""Range-only robots of the worlds the fake coordinator plays: MRCLAM with the bearings
dropped, the RSSI world's frames, and frames as ranges messages (SPEC.md 3.6)."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.estimator.events import RangeReading
from gateway.worlds.ranges import range_batches, rssi_frames
from gateway.worlds.world import mrclam_world, parse_world
from protocol.robot import (
    MAX_RANGES,
    Observations,
    Odometry,
    RangeQuality,
    Ranges,
    SubjectKind,
    decode_message,
)
from tests.conftest import MRCLAM


def test_mrclam_range_only_sends_every_sighting_as_a_range() -> None:
    full = mrclam_world(MRCLAM, duration=60.0)
    ranged = parse_world(f"mrclam:{MRCLAM}", duration=60.0, range_only=True)
    sightings = [
        (p.robot, p.message.t, o.subject, o.kind, o.range)
        for p in full.packets
        if isinstance(p.message, Observations)
        for o in p.message.items
    ]
    ranges = [
        (p.robot, p.message.t, o.subject, o.kind, o.range)
        for p in ranged.packets
        if isinstance(p.message, Ranges)
        for o in p.message.items
    ]
    assert ranges == sightings and len(ranges) > 500
    assert any(k == SubjectKind.ROBOT for *_, k, _ in ranges)  # robot-robot ranges kept
    assert not any(isinstance(p.message, Observations) for p in ranged.packets)
    odo = [p.message.samples for p in full.packets if isinstance(p.message, Odometry)]
    assert odo == [p.message.samples for p in ranged.packets if isinstance(p.message, Odometry)]
    for p in ranged.packets:  # what goes on the air is what the codec reads back
        if isinstance(p.message, Ranges):
            assert decode_message(p.payload) == p.message
            assert p.message.quality == RangeQuality.NONE


def test_range_batches_split_by_quality_kind_and_size() -> None:
    readings = [RangeReading(100 + i, False, 1.0 + i, 0.1, None) for i in range(14)]
    readings += [RangeReading(3, True, 2.5, None, -70.123)]
    readings += [RangeReading(4, True, 80.0, None, -200.0)]
    readings += [RangeReading(300, False, 1.0, None, None)]  # no id on the wire: not sent
    batches = range_batches(readings)
    assert [len(b) for b in batches] == [MAX_RANGES, 3, 2]
    assert {i.quality for i in batches[0] + batches[1]} == {RangeQuality.SIGMA}
    assert batches[2][0].rssi == -70.12 and batches[2][0].kind == SubjectKind.ROBOT
    assert batches[2][1].range == 65.534 and batches[2][1].rssi == -150.0  # clipped to the wire


def test_range_only_is_for_mrclam_worlds() -> None:
    with pytest.raises(ValueError, match="range-only"):
        parse_world("sim:paper-multi", range_only=True)


class ExactPathLoss:
    """Log-distance path loss with no shadowing: the inverted range is the true distance."""

    p0_dbm, exponent = -45.0, 2.5

    def sample_rssi(self, d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.p0_dbm - 10 * self.exponent * np.log10(np.maximum(d, 0.01))

    def range_from_rssi(self, rssi_dbm: np.ndarray) -> np.ndarray:
        return 10 ** ((self.p0_dbm - np.asarray(rssi_dbm)) / (10 * self.exponent))


def test_rssi_frames_range_to_heard_anchors_and_robots() -> None:
    t = np.linspace(0.0, 10.0, 101)
    truth = {
        1: np.column_stack([t, 0.1 * t, np.zeros_like(t), np.zeros_like(t)]),
        2: np.column_stack([t, np.full_like(t, 3.0), np.full_like(t, 4.0), np.zeros_like(t)]),
    }
    anchors = {101: np.array([0.0, 0.0]), 102: np.array([200.0, 0.0])}  # 102: far, not heard
    frames = rssi_frames(truth, anchors, ExactPathLoss(), np.random.default_rng(1), 0.5, -95.0)
    assert {f.robot for f in frames} == {1, 2} and len(frames) >= 2 * 19
    for f in frames:
        me = truth[f.robot]
        x, y = np.interp(f.t, me[:, 0], me[:, 1]), np.interp(f.t, me[:, 0], me[:, 2])
        subjects = {(r.subject, r.is_robot) for r in f.items}
        assert subjects == {(101, False), (3 - f.robot, True)}  # -45 - 25 log10(200) < -95
        for r in f.items:
            other = truth[r.subject] if r.is_robot else None
            tx, ty = (
                (np.interp(f.t, other[:, 0], other[:, 1]), np.interp(f.t, other[:, 0], other[:, 2]))
                if other is not None
                else anchors[r.subject]
            )
            assert r.range == pytest.approx(np.hypot(tx - x, ty - y), abs=1e-9)
            assert r.rssi == pytest.approx(ExactPathLoss().sample_rssi(r.range, None))
            assert r.sigma is None
    # On the wire: one RSSI-quality message per frame, RSSI to 0.01 dBm.
    items = range_batches(frames[0].items)
    assert len(items) == 1 and all(i.quality == RangeQuality.RSSI for i in items[0])
