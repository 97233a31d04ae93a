"""The fake coordinator's range-only robots: MRCLAM with the bearings dropped, frames as
ranges messages (SPEC.md 3.6)."""

from __future__ import annotations

import pytest

from gateway.estimator.events import RangeReading
from gateway.fake.ranges import range_batches
from gateway.fake.worlds import mrclam_world, parse_world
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
