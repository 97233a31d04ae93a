"""Robot messages (firmware_spec): shared vectors both ways, round-trip properties, sizes."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.robot import (
    MAX_MESSAGE_BYTES,
    MAX_OBSERVATIONS,
    MAX_ODOM_SAMPLES,
    MAX_RANGES,
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    Observation,
    Observations,
    Odometry,
    OdomSample,
    RangeItem,
    Ranges,
    RobotEncodeError,
    RobotMessageError,
    Status,
    decode_message,
    encode_message,
)

SPEC = Path(__file__).resolve().parents[1] / "firmware_spec"
VALID = json.loads((SPEC / "vectors" / "valid.json").read_text())
INVALID = json.loads((SPEC / "vectors" / "invalid.json").read_text())
MODELS = {
    "hello": Hello,
    "odometry": Odometry,
    "observations": Observations,
    "status": Status,
    "ranges": Ranges,
}


def test_vector_counts() -> None:
    assert len(VALID) >= 15 and len(INVALID) >= 15
    assert {v["message"]["type"] for v in VALID} == set(MODELS)


@pytest.mark.parametrize("vec", VALID, ids=[v["name"] for v in VALID])
def test_valid_vectors_both_ways(vec: dict) -> None:
    assert (vec["endpoint"], vec["cluster_id"]) == (ZIGLOC_ENDPOINT, ZIGLOC_CLUSTER_ID)
    raw = bytes.fromhex(vec["hex"])
    msg = MODELS[vec["message"]["type"]].model_validate(vec["message"])
    assert decode_message(raw) == msg
    assert encode_message(msg) == raw
    assert len(raw) <= MAX_MESSAGE_BYTES


@pytest.mark.parametrize("vec", INVALID, ids=[v["name"] for v in INVALID])
def test_invalid_vectors_name_the_field(vec: dict) -> None:
    err = decode_message(bytes.fromhex(vec["hex"]))
    assert isinstance(err, RobotMessageError)
    assert err.field == vec["error"]["field"]


def test_worst_case_sizes_as_listed_in_spec() -> None:
    full_obs = Observations(
        robot_id=1,
        seq=0,
        t=0,
        items=[Observation(subject=255, kind=1, range=65.534, bearing=-3.142)] * MAX_OBSERVATIONS,
    )
    full_odo = Odometry(
        robot_id=1,
        seq=0,
        t=0,
        samples=[OdomSample(dt=65.535, v=-32.767, w=32.767)] * MAX_ODOM_SAMPLES,
    )
    hello = Hello(
        robot_id=1,
        seq=0,
        t=0,
        fw_version=1,
        max_range_m=1,
        fov_rad=1,
        odom_rate_hz=1,
        start_pose=(1.0, 2.0, 3.0),
    )
    status = Status(
        robot_id=1, seq=0, t=0, battery_mv=1, error_flags=1, odom_dropped=1, tx_retries=1
    )
    full_ranges = Ranges(
        robot_id=1,
        seq=0,
        t=0,
        items=[RangeItem(subject=255, kind=1, range=65.534, rssi=-150.0)] * MAX_RANGES,
    )
    sizes = {
        "observations": len(encode_message(full_obs)),
        "ranges": len(encode_message(full_ranges)),
        "odometry": len(encode_message(full_odo)),
        "hello": len(encode_message(hello)),
        "status": len(encode_message(status)),
    }
    assert sizes == {"observations": 76, "ranges": 77, "odometry": 76, "hello": 27, "status": 17}
    spec = (SPEC / "SPEC.md").read_text()
    for kind, n in sizes.items():
        assert f"| {kind} | {n} |" in spec, kind
    # The msgpack alternative for the same full observation message (ints in mm/mrad; the
    # cheapest msgpack layout) against the same budget, as SPEC.md section 4 reports.
    packed = msgpack.packb(
        [1, 3, 1, 0xFFFF, 0xFFFFFFFF, [[255, 1, 65534, -3142] for _ in range(MAX_OBSERVATIONS)]]
    )
    assert len(packed) > MAX_MESSAGE_BYTES
    assert f"msgpack: {len(packed)} bytes" in spec


def test_encoder_rejects_unrepresentable_values() -> None:
    bad = Odometry.model_construct(
        robot_id=1,
        seq=0,
        t=0.0,
        type="odometry",
        samples=[OdomSample.model_construct(dt=0.0, v=float("nan"), w=0.0)],
    )
    with pytest.raises(RobotEncodeError, match="v is not finite"):
        encode_message(bad)


finite = dict(allow_nan=False, allow_infinity=False)
hdr = dict(
    robot_id=st.integers(1, 254),
    seq=st.integers(0, 0xFFFF),
    t=st.integers(0, 2**32 - 1).map(lambda ms: ms / 1000),
)
mm = st.integers(-32767, 32767).map(lambda v: v / 1000)
obs_st = st.builds(
    Observation,
    subject=st.integers(0, 255),
    kind=st.integers(0, 1),
    range=st.integers(0, 65534).map(lambda v: v / 1000),
    bearing=st.integers(-3142, 3142).map(lambda v: v / 1000),
)
quality_st = st.sampled_from(
    [
        {},
        {"sigma": st.integers(1, 32767).map(lambda v: v / 1000)},
        {"rssi": st.integers(-15000, 3000).map(lambda v: v / 100)},
    ]
)
ranges_st = quality_st.flatmap(
    lambda q: st.builds(
        Ranges,
        **hdr,
        items=st.lists(
            st.builds(
                RangeItem,
                subject=st.integers(0, 255),
                kind=st.integers(0, 1),
                range=st.integers(0, 65534).map(lambda v: v / 1000),
                **q,
            ),
            min_size=1,
            max_size=MAX_RANGES,
        ),
    )
)
msg_st = st.one_of(
    ranges_st,
    st.builds(
        Hello,
        **hdr,
        fw_version=st.integers(0, 0xFFFF),
        max_range_m=st.integers(0, 65534).map(lambda v: v / 1000),
        fov_rad=st.integers(0, 6283).map(lambda v: v / 1000),
        odom_rate_hz=st.integers(0, 255),
        flags=st.integers(0, 255),
        start_pose=st.none()
        | st.tuples(
            st.integers(-(10**6), 10**6).map(lambda v: v / 1000),
            st.integers(-(10**6), 10**6).map(lambda v: v / 1000),
            st.integers(-3142, 3142).map(lambda v: v / 1000),
        ),
    ),
    st.builds(
        Odometry,
        **hdr,
        samples=st.lists(st.integers(0, 65535), min_size=1, max_size=MAX_ODOM_SAMPLES).flatmap(
            lambda offs: st.tuples(
                *[st.builds(OdomSample, dt=st.just(o / 1000), v=mm, w=mm) for o in sorted(offs)]
            ).map(list)
        ),
    ),
    st.builds(Observations, **hdr, items=st.lists(obs_st, min_size=1, max_size=MAX_OBSERVATIONS)),
    st.builds(
        Status,
        **hdr,
        battery_mv=st.integers(0, 0xFFFF),
        error_flags=st.integers(0, 0xFFFF),
        odom_dropped=st.integers(0, 0xFFFF),
        tx_retries=st.integers(0, 0xFFFF),
    ),
)


@settings(max_examples=400, deadline=None)
@given(msg_st)
def test_round_trip_all_message_types(msg) -> None:
    raw = encode_message(msg)
    assert len(raw) <= MAX_MESSAGE_BYTES
    assert decode_message(raw) == msg


def test_ranges_items_share_one_quality_kind() -> None:
    with pytest.raises(ValueError, match="one quality kind"):
        Ranges(
            robot_id=1,
            seq=0,
            t=0.0,
            items=[
                RangeItem(subject=1, kind=0, range=1.0, sigma=0.1),
                RangeItem(subject=2, kind=0, range=1.0, rssi=-60.0),
            ],
        )
    with pytest.raises(ValueError, match="not both"):
        RangeItem(subject=1, kind=0, range=1.0, sigma=0.1, rssi=-60.0)


def test_ranges_layout_is_the_specs() -> None:
    """Section 3.6 byte by byte: count, quality kind, then subject, kind, range, quality."""
    msg = Ranges(
        robot_id=7,
        seq=258,
        t=1.5,
        items=[RangeItem(subject=4, kind=1, range=2.049, rssi=-71.25)],
    )
    raw = encode_message(msg)
    assert raw == bytes([1, 5, 7, 2, 1, 0xDC, 0x05, 0, 0, 1, 2, 4, 1]) + (2049).to_bytes(
        2, "little"
    ) + (-7125).to_bytes(2, "little", signed=True)
    assert decode_message(raw) == msg


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=120))
def test_arbitrary_bytes_never_raise(data: bytes) -> None:
    out = decode_message(data)
    assert isinstance(out, RobotMessageError) or encode_message(out) == data


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_c_library_header_compiles(tmp_path: Path) -> None:
    src = tmp_path / "t.c"
    src.write_text('#include "zigloc_msg.h"\nint main(void) { return 0; }\n')
    subprocess.run(
        [
            "gcc",
            "-fsyntax-only",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-std=c99",
            "-I",
            str(SPEC / "c"),
            str(src),
        ],
        check=True,
    )
