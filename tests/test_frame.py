"""ZNP framing: byte-exact vectors, resynchronisation, stale partial frames, properties."""

from __future__ import annotations

import random
from collections.abc import Callable

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.frame import MAX_PAYLOAD, Frame, FrameParser, encode_frame, fcs
from protocol.znp import request, response, rpc_error
from tests.conftest import h

# Byte-exact frames (TI SWRA198 section 2 examples, zigpy-znp 1.1.1 encoders; see znp.md).
VECTORS = {
    "FE 00 21 01 20": ("SYS_PING", False, {}),
    "FE 02 61 01 11 00 73": ("SYS_PING", True, {"capabilities": 0x0011}),
    "FE 05 61 02 02 00 02 06 03 63": (
        "SYS_VERSION",
        True,
        {"transport_rev": 2, "product_id": 0, "major_rel": 2, "minor_rel": 6, "maint_rel": 3},
    ),
    "FE 01 41 00 01 41": ("SYS_RESET_REQ", False, {"type": 1}),
    "FE 06 41 80 00 02 00 02 06 03 C2": (
        "SYS_RESET_IND",
        False,
        {
            "reason": 0,
            "transport_rev": 2,
            "product_id": 0,
            "major_rel": 2,
            "minor_rel": 6,
            "maint_rel": 3,
        },
    ),
    "FE 02 25 40 64 00 03": ("ZDO_STARTUP_FROM_APP", False, {"start_delay": 100}),
    "FE 01 65 40 00 24": ("ZDO_STARTUP_FROM_APP", True, {"state": 0}),
    "FE 01 45 C0 09 8D": ("ZDO_STATE_CHANGE_IND", False, {"state": 9}),
    "FE 0B 24 00 01 04 01 05 00 00 00 01 00 00 00 2F": (
        "AF_REGISTER",
        False,
        {
            "endpoint": 1,
            "profile_id": 0x0104,
            "device_id": 5,
            "device_version": 0,
            "latency_req": 0,
            "input_clusters": [0],
            "output_clusters": [],
        },
    ),
    "FE 0C 24 01 34 12 01 01 06 00 07 10 1E 02 AA BB 13": (
        "AF_DATA_REQUEST",
        False,
        {
            "dst_addr": 0x1234,
            "dst_endpoint": 1,
            "src_endpoint": 1,
            "cluster_id": 6,
            "trans_id": 7,
            "options": 0x10,
            "radius": 0x1E,
            "data": b"\xaa\xbb",
        },
    ),
    "FE 01 64 01 00 64": ("AF_DATA_REQUEST", True, {"status": 0}),
    "FE 03 44 80 00 01 07 C1": (
        "AF_DATA_CONFIRM",
        False,
        {"status": 0, "endpoint": 1, "trans_id": 7},
    ),
    "FE 17 44 81 00 00 06 00 34 12 01 01 00 9C 00 EF CD AB 00 2A 03 01 02 03 34 12 1D F5": (
        "AF_INCOMING_MSG",
        False,
        {
            "group_id": 0,
            "cluster_id": 6,
            "src_addr": 0x1234,
            "src_endpoint": 1,
            "dst_endpoint": 1,
            "was_broadcast": 0,
            "link_quality": 0x9C,
            "security_use": 0,
            "timestamp": 0x00ABCDEF,
            "trans_seq_number": 0x2A,
            "data": b"\x01\x02\x03",
            "mac_src_addr": 0x1234,
            "radius": 0x1D,
        },
    ),
    "FE 0D 45 C1 34 12 34 12 04 03 02 01 00 4B 12 00 80 54": (
        "ZDO_END_DEVICE_ANNCE_IND",
        False,
        {
            "src_addr": 0x1234,
            "nwk_addr": 0x1234,
            "ieee_addr": "00:12:4b:00:01:02:03:04",
            "capabilities": 0x80,
        },
    ),
    "FE 0D 45 C9 34 12 04 03 02 01 00 4B 12 00 00 00 00 FA": (
        "ZDO_LEAVE_IND",
        False,
        {
            "src_addr": 0x1234,
            "ext_addr": "00:12:4b:00:01:02:03:04",
            "request": 0,
            "remove": 0,
            "rejoin": 0,
        },
    ),
    "FE 03 25 31 00 00 00 17": ("ZDO_MGMT_LQI_REQ", False, {"dst_addr": 0, "start_index": 0}),
    "FE 00 27 00 27": ("UTIL_GET_DEVICE_INFO", False, {}),
}


def test_vectors_decode_and_encode_byte_exact() -> None:
    for hexstr, (name, is_rsp, fields) in VECTORS.items():
        raw = h(hexstr)
        frames = FrameParser().feed(raw)
        assert len(frames) == 1, hexstr
        dec = frames[0].decode()
        assert dec.command is not None and dec.command.full_name == name
        assert dec.is_response == is_rsp
        assert dec.fields == fields, name
        built = response(name, **fields) if is_rsp else request(name, **fields)
        assert built.to_bytes() == raw, name


def test_rpc_error_and_lqi_rsp() -> None:
    assert rpc_error(2, 0x21, 0x01).to_bytes() == h("FE 03 60 00 02 21 01 41")
    raw = h(
        "FE 1C 45 B1 00 00 00 01 00 01"
        + " DD" * 8
        + " 04 03 02 01 00 4B 12 00 34 12 12 00 01 C8 48"
    )
    (f,) = FrameParser().feed(raw)
    d = f.decode()
    assert d.command.full_name == "ZDO_MGMT_LQI_RSP"
    (nb,) = d.fields["neighbor_table_list"]
    assert nb["extended_address"] == "00:12:4b:00:01:02:03:04"
    assert nb["network_address"] == 0x1234 and nb["lqi"] == 0xC8


def test_fcs_is_xor_over_len_cmd_data() -> None:
    assert fcs(b"\x00\x21\x01") == 0x20
    body = bytes(range(200))
    x = 0
    for b in body:
        x ^= b
    assert fcs(body) == x


def test_resync_after_bad_fcs_starts_at_next_sof_after_failed_start() -> None:
    good = encode_frame(0x61, 0x01, b"\x11\x00")
    # A corrupted frame whose claimed length swallows the start of a good one.
    bad = bytes([0xFE, 10, 0x45, 0xC0, 0x09])  # claims 10 bytes of data
    p = FrameParser()
    frames = p.feed(bad + good + good)
    assert frames == [Frame(0x61, 0x01, b"\x11\x00")] * 2
    assert p.bad_fcs == 1


def test_bad_length_and_garbage_counted() -> None:
    good = encode_frame(0x45, 0xC0, b"\x09")
    p = FrameParser()
    assert p.feed(b"\x01\x02\xfe\xff" + good) == [Frame(0x45, 0xC0, b"\x09")]
    assert p.bad_length == 1
    assert p.skipped_bytes == 3  # 01 02 before FE, then FF after the bad start
    assert p.pending == 0


def test_stale_partial_frame_is_abandoned_after_timeout() -> None:
    good = encode_frame(0x45, 0xC0, b"\x09")
    p = FrameParser(partial_timeout_s=0.1)
    assert p.feed(b"\xfe\xf0", now=0.0) == []  # stray FE + plausible length 240
    assert p.feed(good, now=0.01) == []  # swallowed as the partial's body, for now
    assert p.expire(0.05) == []
    assert p.expire(0.2) == []  # silent past the timeout: marked, the reader gets a turn first
    assert p.expire(0.25) == [Frame(0x45, 0xC0, b"\x09")]
    assert p.stale_partial == 1


def test_frame_cut_at_a_read_boundary_survives_a_late_reader() -> None:
    """A busy event loop reads the rest of a frame long after its start: nothing is lost."""
    a, b = encode_frame(0x44, 0x81, bytes(40)), encode_frame(0x45, 0xC0, b"\x09")
    p = FrameParser(partial_timeout_s=0.1)
    assert p.feed(a + b[:3], now=0.0) == [Frame(0x44, 0x81, bytes(40))]
    assert p.feed(b[3:] + a[:7], now=0.5) == [Frame(0x45, 0xC0, b"\x09")]
    # The timer runs before the late reader: it only marks; the rest then completes the frame.
    assert p.expire(0.9) == []
    assert p.feed(a[7:], now=0.9) == [Frame(0x44, 0x81, bytes(40))]
    assert p.stale_partial == 0 and p.skipped_bytes == 0 and p.pending == 0


def test_bytes_between_two_timer_calls_keep_the_partial() -> None:
    a = encode_frame(0x44, 0x81, bytes(40))
    p = FrameParser(partial_timeout_s=0.1)
    p.feed(a[:5], now=0.0)
    assert p.expire(0.3) == []
    p.feed(a[5:9], now=0.3)
    assert p.expire(0.35) == []  # bytes came 50 ms ago: not silent
    assert p.expire(0.45) == []  # silent again: marked anew
    assert p.feed(a[9:], now=0.46) == [Frame(0x44, 0x81, bytes(40))]
    assert p.stale_partial == 0


def test_partial_frame_completes_across_chunks_without_timeout() -> None:
    good = encode_frame(0x44, 0x81, bytes(40))
    p = FrameParser()
    assert p.feed(good[:10], now=0.0) == []
    assert p.feed(good[10:], now=0.05) == [Frame(0x44, 0x81, bytes(40))]


def test_unknown_command_and_misfit_payload_decode_to_reasons() -> None:
    d = Frame(0x47, 0x77, b"\x01").decode()
    assert d.command is None and d.error == "unknown command"
    d = Frame(0x45, 0xC0, b"").decode()  # STATE_CHANGE_IND without its state byte
    assert d.fields is None and "bad payload" in d.error
    d = Frame(0x45, 0xC0, b"\x09\x00").decode()
    assert "trailing" in d.error
    assert Frame(0x47, 0x77).name == "AREQ:UTIL:0x77"


frames_st = st.builds(
    Frame,
    st.sampled_from([0x21, 0x41, 0x44, 0x45, 0x61, 0x64, 0x65, 0x67, 0x60, 0x4F, 0x2F]),
    st.integers(0, 255),
    st.binary(max_size=MAX_PAYLOAD),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(frames_st, max_size=8), st.lists(st.integers(0, 2000), max_size=10))
def test_any_chunking_gives_same_frames(frames: list[Frame], cuts: list[int]) -> None:
    stream = b"".join(f.to_bytes() for f in frames)
    points = sorted({c % (len(stream) + 1) for c in cuts})
    p = FrameParser()
    got = []
    prev = 0
    for c in [*points, len(stream)]:
        got += p.feed(stream[prev:c])
        prev = c
    assert got == frames


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.floats(0, 1), max_size=5))
def test_no_input_makes_parser_raise(data: bytes, times: list[float]) -> None:
    p = FrameParser()
    now = 0.0
    for i in range(0, len(data), 37):
        now += times[i % len(times)] if times else 0.01
        p.feed(data[i : i + 37], now=now)
        p.expire(now + 1.0)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_a_compiled_layout_decodes_every_payload_as_the_field_list_does(data) -> None:
    """``Layout.decode`` (fixed-width runs by one ``struct`` each) gives the values and the
    errors of ``decode_fields``, for any command's payload: whole, cut short, with trailing
    bytes, or random."""
    from protocol.commands import LAYOUTS, decode_fields, encode_fields
    from protocol.wire import PayloadError

    layout = data.draw(st.sampled_from(sorted(LAYOUTS.values(), key=lambda x: x.command.name)))
    rng = random.Random(data.draw(st.integers(0, 2**32)))
    whole = encode_fields(layout.fields, {k: t.example(rng) for k, t in layout.fields})
    payload = data.draw(
        st.one_of(
            st.just(whole),
            st.integers(0, len(whole)).map(lambda n: whole[:n]),
            st.binary(max_size=4).map(lambda b: whole + b),
            st.binary(max_size=60),
        )
    )

    def result(decode: Callable[[], dict]) -> tuple:
        try:
            return ("ok", list(decode().items()))
        except PayloadError as exc:
            return ("error", str(exc))

    want = result(lambda: decode_fields(layout.fields, payload, layout.optional_tail))
    assert result(lambda: layout.decode(payload)) == want
