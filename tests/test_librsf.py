"""libRSF text data sets (Labyrinth UWB) and MRCLAM with its bearings dropped."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from gateway.datasets import librsf, mrclam
from gateway.estimator.events import Observations, Ranges

LAB = Path("../shared/datasets/labyrinth-uwb")
MRCLAM = Path("../shared/datasets/mrclam7")


def test_labyrinth_loads() -> None:
    d = librsf.load(LAB / "Indoor_UWB_Input.txt", LAB / "Indoor_UWB_GT.txt")
    assert len(d.ranges) == 233 and len(d.odometry) == 233
    assert sorted(d.anchors) == [105, 107, 108, 109]
    assert d.anchors[108] == pytest.approx([2.385, 2.36])
    assert d.ranges[0, 3] == pytest.approx(0.1)  # sigma from the variance 0.01
    _t0, pose = d.initial_pose()
    assert pose[:2] == pytest.approx([1.652, 2.219], abs=1e-3)
    assert abs(abs(pose[2]) - np.pi) < 0.1  # it drives towards -x first
    evs = librsf.events(d)
    assert sum(isinstance(e, Ranges) for e in evs) == 233
    assert all(a.t <= b.t for a, b in itertools.pairwise(evs))


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("range2 1.0 -2.0 0.01 0 0 105 0", "negative range"),
        ("range2 1.0 2.0 0.01 0 0 105", "at least 7 numbers"),
        ("range2 1.0 2.0 0.01 0 zero 105 0", "not a number"),
        ("range3 1.0 2.0 0.01 0 0 0 105 0", "unknown measurement type 'range3'"),
        ("odom2diff 1.0 0.1 0.1 0 0 0.1 0.1 0.1", "wheel distance"),
        ("range2 1.0 2.0 0.01 5 5 105 0", "does not move"),
        ("range2 1.0 nan 0.01 0 0 105 0", "finite"),
    ],
)
def test_bad_line_is_named(tmp_path: Path, line: str, message: str) -> None:
    good = "odom2diff 0.5 0 0 0 0.0785 0.0001 0.0001 0.0001\nrange2 0.5 2.0 0.01 0 0 105 0\n"
    f = tmp_path / "in.txt"
    f.write_text(good + "# a comment\n\n" + line + "\n")
    with pytest.raises(librsf.LibrsfError, match=message) as err:
        librsf.load(f)
    assert f"{f}:5:" in str(err.value)


def test_mrclam_range_only_drops_bearings() -> None:
    data = mrclam.load(MRCLAM, robots=[1, 2], duration=20.0)
    full = [e for e in mrclam.events(data) if isinstance(e, Observations)]
    ro = [e for e in mrclam.events(data, range_only=True) if isinstance(e, Ranges)]
    assert len(full) == len(ro) > 0
    assert [(o.subject, o.range) for o in full[0].items] == [
        (o.subject, o.range) for o in ro[0].items
    ]
    assert all(o.sigma is None and o.rssi is None for e in ro for o in e.items)
