"""The gateway's range limits (SPEC.md section 5) on decoded ranges messages."""

from __future__ import annotations

from gateway.core.ranges import RangeLimits
from protocol.robot import RangeItem, Ranges


def ranges(*items: tuple[int, int, float], robot: int = 2) -> Ranges:
    return Ranges(
        robot_id=robot,
        seq=0,
        t=0.0,
        items=[RangeItem(subject=s, kind=k, range=r, sigma=0.1) for s, k, r in items],
    )


def test_a_plausible_frame_passes() -> None:
    msg = ranges((6, 0, 2.0), (3, 1, 4.5), (7, 0, 0.0))
    assert RangeLimits(anchors=frozenset({6, 7})).check(msg, announced_max_m=6.0) is None
    assert RangeLimits().check(msg, announced_max_m=None) is None  # no map: any anchor


def test_each_rule_names_the_item_and_field() -> None:
    lim = RangeLimits(max_range_m=20.0, anchors=frozenset({6, 7}))
    beyond = lim.check(ranges((6, 0, 2.0), (7, 0, 6.5)), announced_max_m=6.0)
    assert beyond and beyond.field == "items[1].range_mm" and "max range" in beyond.reason
    absurd = lim.check(ranges((6, 0, 21.0)), announced_max_m=0.0)  # 0: not announced
    assert absurd and absurd.field == "items[0].range_mm" and "absurd" in absurd.reason
    unknown = lim.check(ranges((6, 0, 1.0), (9, 0, 1.0)), announced_max_m=None)
    assert unknown and unknown.field == "items[1].subject_id" and "unknown anchor" in unknown.reason
    itself = lim.check(ranges((2, 1, 1.0), robot=2), announced_max_m=None)
    assert itself and itself.field == "items[0].subject_id" and "itself" in itself.reason
    # A robot subject is never checked against the anchors.
    assert lim.check(ranges((9, 1, 1.0)), announced_max_m=None) is None
