"""The site, sans-I/O: floor plan placement, zone polygons, and the zone tracker's hysteresis
and dwell (poses and times in, frozen ``ZoneEvent`` values out). No sockets, no daemon."""

from __future__ import annotations

import dataclasses
import itertools
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from gateway.config import ConfigError, load_config
from gateway.core.timespec import TimeFormatError, parse_time
from gateway.site.plan import PlanError, load_plan
from gateway.site.tracker import ZoneEvent, ZoneTracker, membership
from gateway.site.zones import ZoneError, make_zone, zones_from_geojson

SQUARE = [[0, 0], [4, 0], [4, 4], [0, 4]]


def png(path: Path, w: int, h: int) -> Path:
    raw = b"".join(b"\x00" + b"\xff" * (w * 3) for _ in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    return path


# --- floor plan ------------------------------------------------------------------------------
def test_two_reference_points_place_the_plan_by_similarity(tmp_path: Path) -> None:
    refs = [{"pixel": [0, 0], "map": [10.0, 20.0]}, {"pixel": [200, 0], "map": [10.0, 24.0]}]
    p = load_plan(png(tmp_path / "p.png", 200, 100), refs)
    # +u runs along map +y (the image turned 90 degrees CCW), 2 cm a pixel; unmirrored, so
    # v (down in the image) is +u turned clockwise: map +x.
    assert p.to_map(0, 0) == pytest.approx((10.0, 20.0))
    assert p.to_map(200, 0) == pytest.approx((10.0, 24.0))
    assert p.to_map(0, 100) == pytest.approx((12.0, 20.0))  # down in the image = +x here
    assert p.metres_per_pixel == pytest.approx(0.02)
    assert (p.width_px, p.height_px, p.media_type) == (200, 100, "image/png")


def test_three_points_and_scale_origin_rotation_agree(tmp_path: Path) -> None:
    f = png(tmp_path / "p.png", 300, 200)
    three = load_plan(f, [{"pixel": [0, 0], "map": [-1, 2]}, {"pixel": [300, 0], "map": [2, 2]},
                          {"pixel": [300, 200], "map": [2, 0]}])  # fmt: skip
    scaled = load_plan(f, metres_per_pixel=0.01, origin_pixel=(100, 200), rotation_deg=0)
    for u, v in ((0, 0), (300, 200), (17, 151)):
        assert three.to_map(u, v) == pytest.approx(scaled.to_map(u, v))
    rot = load_plan(f, metres_per_pixel=0.01, origin_pixel=(0, 0), rotation_deg=90)
    assert rot.to_map(100, 0) == pytest.approx((0.0, 1.0))  # +u along map +y


def test_svg_size_from_width_height_or_viewbox(tmp_path: Path) -> None:
    a = tmp_path / "a.svg"
    a.write_text('<svg xmlns="http://www.w3.org/2000/svg" width="640px" height="480"/>')
    b = tmp_path / "b.svg"
    b.write_text(
        '<?xml version="1.0"?><svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 50 25"/>'
    )
    pts = [{"pixel": [0, 0], "map": [0, 0]}, {"pixel": [10, 0], "map": [1, 0]}]
    assert (load_plan(a, pts).width_px, load_plan(a, pts).height_px) == (640, 480)
    assert (load_plan(b, pts).width_px, load_plan(b, pts).height_px) == (50, 25)


@pytest.mark.parametrize(
    ("placement", "message"),
    [
        (
            {
                "reference_points": [
                    {"pixel": [5, 5], "map": [0, 0]},
                    {"pixel": [5, 5], "map": [1, 1]},
                ]
            },
            "coincide",
        ),
        (
            {
                "reference_points": [
                    {"pixel": [0, 0], "map": [0, 0]},
                    {"pixel": [9, 0], "map": [0, 0]},
                ]
            },
            "coincide",
        ),
        (
            {
                "reference_points": [
                    {"pixel": [0, 0], "map": [0, 0]},
                    {"pixel": [10, 10], "map": [1, 1]},
                    {"pixel": [20, 20], "map": [3, 0]},
                ]
            },
            "one line",
        ),
        ({"reference_points": [{"pixel": [0, 0], "map": [0, 0]}]}, "2 or 3"),
        (
            {
                "reference_points": [
                    {"pixel": [0, 0], "map": [0, 0]},
                    {"pixel": [10, 0], "map": [1, 0]},
                    {"pixel": [0, 10], "map": [0, 1]},
                ]
            },
            "mirrors",
        ),  # v down -> y up
        ({"metres_per_pixel": 0.0}, "must be > 0"),
        ({}, "place it with"),
    ],
)
def test_degenerate_placements_are_one_line_errors(tmp_path: Path, placement, message) -> None:
    with pytest.raises(PlanError, match=message) as exc:
        load_plan(png(tmp_path / "p.png", 40, 40), **placement)
    assert "\n" not in str(exc.value)


def test_bad_plan_files_are_refused(tmp_path: Path) -> None:
    pts = [{"pixel": [0, 0], "map": [0, 0]}, {"pixel": [10, 0], "map": [1, 0]}]
    (tmp_path / "x.png").write_bytes(b"not an image at all")
    (tmp_path / "y.svg").write_text("<svg><unclosed></svg>")
    (tmp_path / "z.svg").write_text('<svg xmlns="http://www.w3.org/2000/svg"/>')
    for name, msg in (("x.png", "not a PNG or SVG"), ("y.svg", "not well-formed"),
                      ("z.svg", "gives no size"), ("missing.png", "no such file")):  # fmt: skip
        with pytest.raises(PlanError, match=msg):
            load_plan(tmp_path / name, pts)


def test_config_reads_the_site_relative_to_the_file_and_fails_in_one_line(tmp_path: Path) -> None:
    png(tmp_path / "plan.png", 100, 100)
    ring = [[5, 5], [6, 5], [6, 6], [5, 6], [5, 5]]
    dock = {"type": "Feature", "properties": {"name": "dock"},
            "geometry": {"type": "Polygon", "coordinates": [ring]}}  # fmt: skip
    (tmp_path / "z.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "features": [dock]})
    )
    cfg = tmp_path / "z.toml"
    cfg.write_text(
        '[site]\nfloorplan = "plan.png"\nmetres_per_pixel = 0.05\nzones_file = "z.geojson"\n'
        '[[site.zones]]\nname = "bay"\npoints = [[0, 0], [2, 0], [2, 2], [0, 2]]\n'
    )
    c = load_config(cfg, env={})
    assert [z.name for z in c.site.zone_list()] == ["bay", "dock"]
    assert c.site.plan().corners()[2] == pytest.approx((5.0, -5.0))
    cfg.write_text('[[site.zones]]\nname = "bow"\npoints = [[0, 0], [2, 2], [2, 0], [0, 2]]\n')
    with pytest.raises(ConfigError, match="intersects itself") as exc:
        load_config(cfg, env={})
    assert "\n" not in str(exc.value) and str(cfg) in str(exc.value)
    cfg.write_text('[site]\nfloorplan = "plan.png"\nmetres_per_pixel = -1\n')
    with pytest.raises(ConfigError, match="metres_per_pixel must be > 0"):
        load_config(cfg, env={})


# --- zones -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("points", "message"),
    [
        ([[0, 0], [1, 1]], "at least 3 corners"),
        ([[0, 0], [1, 0], [0, 0]], "at least 3 corners"),  # a closed ring of 2 corners
        ([[0, 0], [2, 2], [2, 0], [0, 2]], "intersects itself"),  # a bow tie
        ([[0, 0], [1, 1], [2, 2]], "no area"),
        ([[0, 0], [1, 0], ["a", 1]], "pairs in metres"),
        ([[0, 0], [1, 0], [float("nan"), 1]], "finite"),
        ([[0, 0], [4, 0], [4, 4], [2, -1], [0, 4]], "intersects itself"),
    ],
)
def test_bad_polygons_say_what_is_wrong(points, message) -> None:
    with pytest.raises(ZoneError, match=message):
        make_zone("z", points)


def test_contains_handles_a_concave_polygon() -> None:
    ell = make_zone("L", [[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]])
    inside = ell.contains(np.array([0.5, 2.0, 0.5, 2.0]), np.array([0.5, 0.5, 2.0, 2.0]))
    assert inside.tolist() == [True, True, True, False]
    assert ell.area_m2 == pytest.approx(5.0)


def test_geojson_refuses_holes_and_non_polygons(tmp_path: Path) -> None:
    f = tmp_path / "z.geojson"
    hole = [[[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]], [[1, 1], [2, 1], [2, 2], [1, 1]]]
    f.write_text(json.dumps({"type": "Polygon", "coordinates": hole}))
    with pytest.raises(ZoneError, match="holes"):
        zones_from_geojson(f)
    f.write_text(
        json.dumps({"type": "Feature", "geometry": {"type": "Point", "coordinates": [1, 2]}})
    )
    with pytest.raises(ZoneError, match="not a Polygon"):
        zones_from_geojson(f)
    f.write_text("{not json")
    with pytest.raises(ZoneError, match="not JSON"):
        zones_from_geojson(f)


# --- membership and the tracker --------------------------------------------------------------
def test_membership_uses_the_covariance() -> None:
    z = make_zone("sq", SQUARE)
    on_edge = np.array([4.0, 2.0])
    assert membership(z, on_edge, np.eye(2) * 1e-4) == pytest.approx(0.5, abs=0.02)
    assert membership(z, [3.9, 2.0], np.eye(2) * 1e-6) == 1.0
    # 0.1 m inside with sigma 0.1 m across the edge: P(inside) = Phi(1) = 0.84
    assert membership(z, [3.9, 2.0], np.diag([0.01, 1e-6])) == pytest.approx(0.84, abs=0.04)
    # the same offset with the uncertainty along the edge: certain
    assert membership(z, [3.9, 2.0], np.diag([1e-6, 0.01])) == 1.0
    assert membership(z, [40.0, 2.0], np.eye(2)) == 0.0


def run(tracker: ZoneTracker, track, robot: int = 1) -> list[ZoneEvent]:
    out = []
    for t, x, y, s in track:
        out += tracker.update(robot, t, np.array([x, y]), np.eye(2) * s * s, robot_time=t)
    return out


def test_a_crossing_gives_one_event_dated_when_it_happened() -> None:
    tr = ZoneTracker([make_zone("sq", SQUARE)], dwell_s=0.5)
    # 0.5 m/s along y = 2 from x = -2 to x = 6 at 10 Hz, sigma 3 cm: in at x = 0, out at x = 4
    track = [(k * 0.1, -2 + 0.05 * k, 2.0, 0.03) for k in range(161)]
    ev = run(tr, track)
    assert [(e.kind, e.zone) for e in ev] == [("entered", "sq"), ("left", "sq")]
    assert ev[0].time == pytest.approx(4.0, abs=0.15) and ev[0].decided >= ev[0].time + 0.5
    assert ev[1].time == pytest.approx(12.0, abs=0.15)
    assert ev[0].robot_time == ev[0].time and ev[0].probability >= 0.7
    with pytest.raises(dataclasses.FrozenInstanceError):
        ev[0].kind = "left"  # type: ignore[misc]
    assert tr.zones_of(1) == [] and tr.occupancy() == {"sq": []}


def test_a_crossing_between_sparse_poses_is_dated_between_them() -> None:
    # A busy daemon publishes a robot's pose only every 0.8 s: at 0.1 m/s across x = 0 the
    # first pose inside comes up to 0.8 s after the crossing at t = 20 s; the event is dated
    # where the probability crossed 0.5 between the last pose outside and the first inside.
    tr = ZoneTracker([make_zone("sq", SQUARE)], dwell_s=0.5)
    track = [(0.3 + k * 0.8, -2 + 0.1 * (0.3 + k * 0.8), 2.0, 0.02) for k in range(40)]
    ev = run(tr, track)
    assert [e.kind for e in ev] == ["entered"]
    assert ev[0].time == pytest.approx(20.0, abs=0.15) and ev[0].robot_time == ev[0].time
    # poses further apart than INTERPOLATE_MAX_S: the crossing is dated at the later pose
    tr = ZoneTracker([make_zone("sq", SQUARE)], dwell_s=0.0)
    ev = run(tr, [(0.0, -1.0, 2.0, 0.02), (10.0, 1.0, 2.0, 0.02)])
    assert [(e.kind, e.time) for e in ev] == [("entered", 10.0)]


def test_a_robot_parked_on_the_boundary_does_not_flap() -> None:
    rng = np.random.default_rng(1)
    tr = ZoneTracker([make_zone("sq", SQUARE)], dwell_s=2.0)
    # parked astride x = 4 for 120 s at 20 Hz, its estimate wandering +-5 cm around the edge
    track = [(k * 0.05, 4.0 + rng.normal(0, 0.05), 2.0, 0.05) for k in range(2400)]
    ev = run(tr, track)
    gaps = np.diff([e.decided for e in ev])
    assert len(ev) <= 120 / 2.0 and (gaps >= 2.0).all()
    assert all(a.kind != b.kind for a, b in itertools.pairwise(ev))


def test_hysteresis_holds_between_the_thresholds() -> None:
    tr = ZoneTracker([make_zone("sq", SQUARE)], enter=0.8, leave=0.2, dwell_s=0.0)
    inside = run(tr, [(0.0, 2.0, 2.0, 0.01)])
    assert [e.kind for e in inside] == ["entered"]
    # P(inside) about 0.5 (on the edge): between the thresholds, it stays inside
    assert run(tr, [(1.0 + k, 4.0, 2.0, 0.2) for k in range(5)]) == []
    assert tr.zones_of(1) == ["sq"]
    assert [e.kind for e in run(tr, [(9.0, 5.0, 2.0, 0.01)])] == ["left"]


def test_robots_and_zones_are_tracked_independently() -> None:
    a, b = make_zone("a", SQUARE), make_zone("b", [[3, 0], [8, 0], [8, 4], [3, 4]])
    tr = ZoneTracker([a, b], dwell_s=0.0)
    ev = run(tr, [(0.0, 3.5, 2.0, 0.01)], robot=7) + run(tr, [(0.0, 1.0, 1.0, 0.01)], robot=8)
    assert {(e.robot, e.zone) for e in ev} == {(7, "a"), (7, "b"), (8, "a")}
    assert tr.occupancy() == {"a": [7, 8], "b": [7]}
    assert [e.kind for e in tr.forget(7, 5.0)] == ["left", "left"]


def test_a_robot_whose_position_is_unknown_leaves_its_zones_at_once() -> None:
    a, b = make_zone("a", SQUARE), make_zone("b", [[3, 0], [8, 0], [8, 4], [3, 4]])
    tr = ZoneTracker([a, b], dwell_s=0.5)
    run(tr, [(k * 0.1, 3.5, 2.0, 0.01) for k in range(10)], robot=7)  # in both from t = 0
    assert tr.zones_of(7) == ["a", "b"]
    gone = tr.forget(7, 30.0, "offline")
    assert [(e.kind, e.zone, e.reason, e.probability) for e in gone] == [
        ("left", "a", "offline", 0.0), ("left", "b", "offline", 0.0)]  # fmt: skip
    assert gone[0].time == pytest.approx(0.9) and gone[0].robot_time == pytest.approx(0.9)
    assert gone[0].decided == 30.0  # when it was last seen inside; when it was decided
    assert tr.robots() == [] and tr.occupancy() == {"a": [], "b": []}
    assert tr.forget(7, 31.0) == []  # forgotten once
    back = run(tr, [(40.0 + k * 0.1, 1.0, 1.0, 0.01) for k in range(7)], robot=7)
    assert [(e.kind, e.zone, e.reason) for e in back] == [("entered", "a", None)]  # after a dwell
    with pytest.raises(ValueError, match="reason must be one of"):
        tr.forget(7, 50.0, "bored")


def test_the_site_service_forgets_robots_offline_gone_or_without_a_fix() -> None:
    from gateway.config import SiteConfig
    from gateway.core.bus import PosesEstimated, RobotLeft, StateBus, ZoneCrossed
    from gateway.runtime.site import SiteService

    bus, got, links = StateBus(), [], {1: "online", 2: "online", 3: "online"}
    bus.subscribe("test", got.append, ZoneCrossed)
    site = SiteService(SiteConfig(zones=[{"name": "a", "points": SQUARE}], min_dwell_s=0.0),
                       bus, links.__getitem__, lambda: 99.0)  # fmt: skip
    cov = [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3]
    bus.publish(PosesEstimated(poses=tuple(
        {"robot": r, "mode": 3, "time": 5.0, "x": 1.0, "y": 1.0, "yaw": 0.0, "cov": cov}
        for r in (1, 2, 3))))  # fmt: skip
    assert [(e.robot, e.kind) for e in got] == [(1, "entered"), (2, "entered"), (3, "entered")]
    got.clear()
    site.check_links()
    assert got == []  # all online
    links[1] = "offline"
    site.check_links()
    bus.publish(RobotLeft(nwk=0x1234, robot=2, rejoin=True))  # a rejoin: still there
    bus.publish(RobotLeft(nwk=0x1235, robot=2))
    bus.publish(PosesEstimated(poses=({"robot": 3, "mode": 1, "time": 7.0, "frame": "world"},)))
    assert [(e.robot, e.zone, e.kind, e.reason, e.decided) for e in got] == [
        (1, "a", "left", "offline", 99.0), (2, "a", "left", "left_network", 99.0),
        (3, "a", "left", "no_fix", 7.0)]  # fmt: skip
    assert site.zones()["robots"] == [] and site.counters["forgotten"] == 3
    site.check_links()
    assert len(got) == 3  # each robot once


def test_time_formats() -> None:
    now = 1_800_000_000.0
    assert parse_time("now", now) == now
    assert parse_time("-10m", now) == now - 600
    assert parse_time("1765980000.5", now) == 1765980000.5
    assert parse_time("2026-12-17T14:02:00Z", now) == 1797516120.0
    assert parse_time("2026-12-17T15:02:00+01:00", now) == 1797516120.0
    for bad in ("yesterday", "14:61", "12/17/2026", "", "-3w"):
        with pytest.raises(TimeFormatError, match="unknown time format"):
            parse_time(bad, now)
