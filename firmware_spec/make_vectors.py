"""Regenerate ``vectors/*.json`` from the reference codec (run by hand, review the diff).

Valid vectors: ``{"name", "endpoint", "cluster_id", "hex", "message"}``; invalid ones carry
``"error": {"field", "reason"}`` instead of ``"message"`` (``reason`` is informative; the
``field`` is normative). Usage: ``python firmware_spec/make_vectors.py``.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.robot import (
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    Observation,
    Observations,
    Odometry,
    OdomSample,
    RangeItem,
    Ranges,
    RobotMessageError,
    Status,
    decode_message,
    encode_message,
)

OUT = Path(__file__).resolve().parent / "vectors"


def valid() -> list[tuple[str, object]]:
    obs = [
        Observation(subject=6 + i, kind=0, range=1.0 + 0.25 * i, bearing=round(-1.5 + 0.3 * i, 3))
        for i in range(11)
    ]
    return [
        (
            "hello_basic",
            Hello(
                robot_id=1,
                seq=0,
                t=0.0,
                fw_version=0x0100,
                max_range_m=6.0,
                fov_rad=1.047,
                odom_rate_hz=67,
            ),
        ),
        (
            "hello_with_start_pose",
            Hello(
                robot_id=2,
                seq=1,
                t=12.5,
                fw_version=0x0203,
                max_range_m=30.0,
                fov_rad=6.283,
                odom_rate_hz=40,
                flags=1,
                start_pose=(3.697, 2.905, -2.033),
            ),
        ),
        (
            "hello_negative_start",
            Hello(
                robot_id=254,
                seq=65535,
                t=4294967.295,
                fw_version=0,
                max_range_m=0.0,
                fov_rad=0.0,
                odom_rate_hz=0,
                start_pose=(-100.0, -0.001, -3.142),
            ),
        ),
        (
            "odometry_one_sample",
            Odometry(robot_id=1, seq=2, t=1.0, samples=[OdomSample(dt=0.0, v=0.086, w=-0.398)]),
        ),
        (
            "odometry_stopped",
            Odometry(robot_id=3, seq=10, t=5.0, samples=[OdomSample(dt=0.0, v=0.0, w=0.0)] * 3),
        ),
        (
            "odometry_batch_10",
            Odometry(
                robot_id=4,
                seq=11,
                t=100.123,
                samples=[
                    OdomSample(
                        dt=round(0.015 * i, 3),
                        v=round(0.05 + 0.001 * i, 3),
                        w=round(0.1 - 0.05 * i, 3),
                    )
                    for i in range(10)
                ],
            ),
        ),
        (
            "odometry_max_samples",
            Odometry(
                robot_id=5,
                seq=12,
                t=200.0,
                samples=[OdomSample(dt=round(0.01 * i, 3), v=-0.2, w=0.57) for i in range(11)],
            ),
        ),
        (
            "odometry_extremes",
            Odometry(
                robot_id=6,
                seq=13,
                t=0.001,
                samples=[
                    OdomSample(dt=65.535, v=32.767, w=-32.767),
                    OdomSample(dt=65.535, v=-32.767, w=32.767),
                ],
            ),
        ),
        (
            "observations_landmark",
            Observations(
                robot_id=1,
                seq=3,
                t=7.249,
                items=[Observation(subject=61, kind=0, range=1.682, bearing=0.032)],
            ),
        ),
        (
            "observations_robot",
            Observations(
                robot_id=2,
                seq=4,
                t=9.119,
                items=[Observation(subject=5, kind=1, range=2.5, bearing=-0.785)],
            ),
        ),
        (
            "observations_mixed",
            Observations(
                robot_id=3,
                seq=5,
                t=10.0,
                items=[
                    Observation(subject=11, kind=0, range=3.3, bearing=0.5),
                    Observation(subject=1, kind=1, range=0.9, bearing=3.142),
                    Observation(subject=20, kind=0, range=0.0, bearing=-3.142),
                ],
            ),
        ),
        ("observations_max_items", Observations(robot_id=4, seq=6, t=11.0, items=obs)),
        (
            "observations_long_range",
            Observations(
                robot_id=4,
                seq=7,
                t=12.0,
                items=[Observation(subject=135, kind=0, range=65.534, bearing=0.001)],
            ),
        ),
        (
            "status_ok",
            Status(
                robot_id=1,
                seq=8,
                t=60.0,
                battery_mv=14400,
                error_flags=0,
                odom_dropped=0,
                tx_retries=0,
            ),
        ),
        (
            "status_errors",
            Status(
                robot_id=2,
                seq=9,
                t=3600.0,
                battery_mv=11000,
                error_flags=0x8001,
                odom_dropped=17,
                tx_retries=65535,
            ),
        ),
        (
            "ranges_anchors_sigma",
            Ranges(
                robot_id=1,
                seq=14,
                t=20.25,
                items=[
                    RangeItem(subject=a, kind=0, range=r, sigma=0.1)
                    for a, r in ((1, 1.204), (2, 2.5), (3, 3.141), (4, 0.35))
                ],
            ),
        ),
        (
            "ranges_robot_and_anchor_rssi",
            Ranges(
                robot_id=2,
                seq=15,
                t=21.0,
                items=[
                    RangeItem(subject=3, kind=1, range=4.217, rssi=-67.5),
                    RangeItem(subject=101, kind=0, range=12.0, rssi=-90.0),
                ],
            ),
        ),
        (
            "ranges_no_quality",
            Ranges(robot_id=3, seq=16, t=22.0, items=[RangeItem(subject=7, kind=0, range=0.0)]),
        ),
        (
            "ranges_sigma_extremes",
            Ranges(
                robot_id=4,
                seq=17,
                t=23.0,
                items=[
                    RangeItem(subject=0, kind=0, range=65.534, sigma=0.001),
                    RangeItem(subject=255, kind=1, range=0.001, sigma=32.767),
                ],
            ),
        ),
        (
            "ranges_rssi_extremes",
            Ranges(
                robot_id=5,
                seq=18,
                t=24.0,
                items=[
                    RangeItem(subject=9, kind=0, range=30.0, rssi=-150.0),
                    RangeItem(subject=10, kind=0, range=0.2, rssi=30.0),
                    RangeItem(subject=11, kind=0, range=1.0, rssi=-0.01),
                ],
            ),
        ),
        (
            "ranges_max_items",
            Ranges(
                robot_id=6,
                seq=19,
                t=25.0,
                items=[
                    RangeItem(
                        subject=1 + i,
                        kind=i % 2,
                        range=0.5 + 0.75 * i,
                        sigma=round(0.05 + 0.01 * i, 3),
                    )
                    for i in range(11)
                ],
            ),
        ),
        (
            "seq_wrap",
            Odometry(robot_id=7, seq=65535, t=42.0, samples=[OdomSample(dt=0.0, v=0.1, w=0.0)]),
        ),
    ]


def _hdr(version: int = 1, mtype: int = 3, rid: int = 1, seq: int = 0, t_ms: int = 0) -> bytes:
    return struct.pack("<BBBHI", version, mtype, rid, seq, t_ms)


def invalid() -> list[tuple[str, bytes]]:
    obs1 = struct.pack("<BBHh", 6, 0, 1000, 100)
    odo1 = struct.pack("<Hhh", 0, 100, 0)
    hello = struct.pack("<HHHBBiih", 0x100, 6000, 1047, 67, 0, 0, 0, 0)
    return [
        ("empty", b""),
        ("truncated_header", _hdr()[:5]),
        ("wrong_version", _hdr(version=2) + b"\x01" + obs1),
        ("version_zero", _hdr(version=0) + b"\x01" + obs1),
        ("unknown_type", _hdr(mtype=9) + b"\x00"),
        ("robot_id_zero", _hdr(rid=0) + b"\x01" + obs1),
        ("robot_id_255", _hdr(rid=255) + b"\x01" + obs1),
        ("observations_truncated", _hdr() + b"\x02" + obs1),
        ("observations_trailing_bytes", _hdr() + b"\x01" + obs1 + b"\x00"),
        ("observations_count_zero", _hdr() + b"\x00"),
        ("observations_oversized_count", _hdr() + b"\x0c" + obs1 * 2),
        ("observations_unknown_kind", _hdr() + b"\x01" + struct.pack("<BBHh", 6, 2, 1000, 0)),
        ("observations_range_invalid", _hdr() + b"\x01" + struct.pack("<BBHh", 6, 0, 0xFFFF, 0)),
        ("observations_bearing_nan", _hdr() + b"\x01" + struct.pack("<BBHh", 6, 0, 10, -32768)),
        (
            "observations_bearing_out_of_range",
            _hdr() + b"\x01" + struct.pack("<BBHh", 6, 0, 10, 3200),
        ),
        ("odometry_v_nan", _hdr(mtype=2) + b"\x01" + struct.pack("<Hhh", 0, -32768, 0)),
        ("odometry_w_nan", _hdr(mtype=2) + b"\x01" + struct.pack("<Hhh", 0, 0, -32768)),
        (
            "odometry_offsets_decrease",
            _hdr(mtype=2) + b"\x02" + struct.pack("<Hhh", 10, 0, 0) + struct.pack("<Hhh", 5, 0, 0),
        ),
        ("odometry_count_missing", _hdr(mtype=2)),
        ("odometry_oversized_count", _hdr(mtype=2) + b"\x0c" + odo1 * 2),
        ("hello_truncated", _hdr(mtype=1) + hello[:-1]),
        ("hello_trailing", _hdr(mtype=1) + hello + b"\x00"),
        (
            "hello_fov_too_wide",
            _hdr(mtype=1) + struct.pack("<HHHBBiih", 0x100, 6000, 7000, 67, 0, 0, 0, 0),
        ),
        (
            "hello_partial_start_pose",
            _hdr(mtype=1) + struct.pack("<HHHBBiih", 0x100, 6000, 100, 67, 0, -(2**31), 0, 0),
        ),
        ("status_truncated", _hdr(mtype=4) + b"\x00\x00\x00"),
        ("over_80_bytes", _hdr() + b"\x0b" + obs1 * 11 + b"\x00" * 5),
        *invalid_ranges(),
    ]


def invalid_ranges() -> list[tuple[str, bytes]]:
    def rng(subject: int = 1, kind: int = 0, mm: int = 1500, quality: int = 100) -> bytes:
        return struct.pack("<BBHh", subject, kind, mm, quality)

    head = _hdr(mtype=5)
    return [
        ("ranges_count_zero", head + b"\x00\x01"),
        ("ranges_count_missing", head),
        ("ranges_quality_kind_missing", head + b"\x01"),
        ("ranges_oversized_count", head + b"\x0c\x01" + rng() * 2),
        ("ranges_truncated", head + b"\x02\x01" + rng()),
        ("ranges_trailing_bytes", head + b"\x01\x01" + rng() + b"\x00"),
        ("ranges_unknown_quality_kind", head + b"\x01\x03" + rng()),
        ("ranges_unknown_kind", head + b"\x01\x01" + rng(kind=2)),
        ("ranges_range_invalid", head + b"\x01\x01" + rng(mm=0xFFFF)),
        ("ranges_sigma_zero", head + b"\x01\x01" + rng(quality=0)),
        ("ranges_sigma_negative", head + b"\x02\x01" + rng() + rng(quality=-5)),
        ("ranges_rssi_too_low", head + b"\x01\x02" + rng(quality=-15001)),
        ("ranges_rssi_too_high", head + b"\x01\x02" + rng(quality=3001)),
        ("ranges_rssi_nan_sentinel", head + b"\x01\x02" + rng(quality=-32768)),
        ("ranges_no_quality_but_value", head + b"\x01\x00" + rng(quality=7)),
        ("ranges_over_80_bytes", head + b"\x0b\x01" + rng() * 11 + b"\x00" * 4),
    ]


def main() -> None:
    OUT.mkdir(exist_ok=True)
    v = []
    for name, msg in valid():
        raw = encode_message(msg)  # type: ignore[arg-type]
        assert decode_message(raw) == msg, name
        v.append(
            {
                "name": name,
                "endpoint": ZIGLOC_ENDPOINT,
                "cluster_id": ZIGLOC_CLUSTER_ID,
                "hex": raw.hex(),
                "message": msg.model_dump(mode="json"),
            }
        )  # type: ignore[attr-defined]
    bad = []
    for name, raw in invalid():
        err = decode_message(raw)
        assert isinstance(err, RobotMessageError), name
        bad.append(
            {
                "name": name,
                "endpoint": ZIGLOC_ENDPOINT,
                "cluster_id": ZIGLOC_CLUSTER_ID,
                "hex": raw.hex(),
                "error": {"field": err.field, "reason": err.reason},
            }
        )
    (OUT / "valid.json").write_text(json.dumps(v, indent=1) + "\n")
    (OUT / "invalid.json").write_text(json.dumps(bad, indent=1) + "\n")
    print(f"{len(v)} valid, {len(bad)} invalid vectors written to {OUT}")


if __name__ == "__main__":
    main()
