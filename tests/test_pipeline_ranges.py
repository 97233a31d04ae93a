"""Ranges messages through the real pipeline (codec, registry, range limits) into estimator
events: valid frames become ``RangeReading``s, bad ones are refused whole and counted per
field, changing nothing downstream."""

from __future__ import annotations

from gateway.core.bus import InvalidMessage, StateBus
from gateway.core.pipeline import Pipeline
from gateway.core.ranges import RangeLimits
from gateway.core.registry import Registry
from gateway.estimator.events import EstimatorEvent, RangeReading, Ranges
from protocol.at import AtEvent
from protocol.robot import (
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    RangeItem,
    encode_message,
)
from protocol.robot import (
    Ranges as RangesMessage,
)


class ListSink:
    """The estimator feed's interface, keeping what it is given: (event, arrival s)."""

    def __init__(self) -> None:
        self.events: list[tuple[EstimatorEvent, float]] = []

    def put(self, event: EstimatorEvent, arrival: float) -> bool:
        self.events.append((event, arrival))
        return True


def rx(pipe: Pipeline, payload: bytes, nwk: int, now: float) -> None:
    fields = {"endpoint": ZIGLOC_ENDPOINT, "cluster_id": ZIGLOC_CLUSTER_ID, "src_addr": nwk,
              "link_quality": 200, "data": payload}  # fmt: skip
    pipe.handle_at(AtEvent(name="RX", fields=fields, raw=""), now)


def ranges(robot: int, seq: int, t: float, *items: RangeItem) -> bytes:
    return encode_message(RangesMessage(robot_id=robot, seq=seq, t=t, items=list(items)))


def test_ranges_become_range_readings_and_bad_ones_change_nothing() -> None:
    sink, bus = ListSink(), StateBus()
    invalid: list[InvalidMessage] = []
    bus.subscribe("test", invalid.append, InvalidMessage)
    pipe = Pipeline(Registry(), sink, bus=bus, range_limits=RangeLimits(anchors=frozenset({6, 7})))
    hello = Hello(robot_id=2, seq=0, t=0.0, fw_version=1, max_range_m=8.0, fov_rad=6.283,
                  odom_rate_hz=50, start_pose=(0.0, 0.0, 0.0))  # fmt: skip
    rx(pipe, encode_message(hello), 0x2002, 100.0)
    uwb = RangeItem(subject=6, kind=0, range=2.5, sigma=0.08)
    rx(pipe, ranges(2, 1, 0.5, uwb, RangeItem(subject=3, kind=1, range=1.25, sigma=0.1)),
       0x2002, 100.5)  # fmt: skip
    rx(pipe, ranges(2, 2, 0.7, RangeItem(subject=7, kind=0, range=4.0, rssi=-71.5)), 0x2002, 100.7)
    good = [(e, at) for e, at in sink.events if isinstance(e, Ranges)]
    assert [e.items for e, _ in good] == [
        (RangeReading(6, False, 2.5, 0.08, None), RangeReading(3, True, 1.25, 0.1, None)),
        (RangeReading(7, False, 4.0, None, -71.5),),
    ]
    (first, arrival), (second, _) = good
    assert first.robot == 2 and abs(second.t - first.t - 0.2) < 1e-9 and arrival == 100.5

    before = len(sink.events)
    bad = [
        (ranges(2, 3, 0.9, uwb, RangeItem(subject=9, kind=0, range=1.0, sigma=0.1)),
         "items[1].subject_id"),  # an anchor not in the surveyed map
        (ranges(2, 4, 1.0, RangeItem(subject=6, kind=0, range=8.5, sigma=0.1)),
         "items[0].range_mm"),  # beyond the 8 m the robot announced
        (ranges(2, 5, 1.1, RangeItem(subject=2, kind=1, range=1.0, sigma=0.1)),
         "items[0].subject_id"),  # to itself
        (ranges(2, 6, 1.2, uwb)[:-1], "items"),  # malformed: a byte short
        (ranges(2, 7, 1.3, uwb)[:9] + b"\x01\x07" + ranges(2, 7, 1.3, uwb)[11:], "quality_kind"),
    ]  # fmt: skip
    for k, (payload, _) in enumerate(bad):
        rx(pipe, payload, 0x2002, 101.0 + k)
    assert len(sink.events) == before  # nothing reached the estimator
    fields = [f for _, f in bad]
    assert [e.field for e in invalid] == fields and all(e.robot == 2 for e in invalid)
    by_field = pipe.counters.to_json()["errors_by_field"]
    assert {f: by_field[f] for f in fields} == {
        "items[1].subject_id": 1, "items[0].range_mm": 1, "items[0].subject_id": 1,
        "items": 1, "quality_kind": 1,
    }  # fmt: skip
    assert pipe.counters["robot_errors"] == len(bad)
    assert pipe.registry.robots[2].invalid == len(bad)
    # The robot's stream goes on: the next good frame is fed.
    rx(pipe, ranges(2, 8, 1.5, uwb), 0x2002, 106.0)
    last = sink.events[-1][0]
    assert isinstance(last, Ranges) and last.items[0].subject == 6


def test_without_a_surveyed_map_any_anchor_is_a_new_landmark() -> None:
    sink = ListSink()
    pipe = Pipeline(Registry(), sink)
    rx(pipe, ranges(4, 0, 0.0, RangeItem(subject=200, kind=0, range=3.0)), 0x2004, 1.0)
    assert sink.events[-1][0].items == (RangeReading(200, False, 3.0, None, None),)
