"""The command table, walked; and a cross-implementation check against zigpy-znp (GPL-3.0,
test-only: the product never imports it)."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.commands import COMMANDS, LAYOUTS, CommandType, decode_fields, encode_fields
from protocol.frame import Frame, FrameParser

zigpy_cmds = pytest.importorskip("zigpy_znp.commands")
zigpy_frames = pytest.importorskip("zigpy_znp.frames")
zigpy_uart = pytest.importorskip("zigpy_znp.uart")

REQUIRED = {
    "SYS_PING",
    "SYS_VERSION",
    "SYS_RESET_REQ",
    "SYS_RESET_IND",
    "SYS_OSAL_NV_READ",
    "SYS_OSAL_NV_WRITE",
    "ZDO_STARTUP_FROM_APP",
    "ZDO_STATE_CHANGE_IND",
    "ZDO_MSG_CB_REGISTER",
    "ZDO_END_DEVICE_ANNCE_IND",
    "ZDO_LEAVE_IND",
    "ZDO_MGMT_LQI_REQ",
    "ZDO_MGMT_LQI_RSP",
    "AF_REGISTER",
    "AF_DATA_REQUEST",
    "AF_DATA_CONFIRM",
    "AF_INCOMING_MSG",
    "UTIL_GET_DEVICE_INFO",
    "APP_CNF_BDB_START_COMMISSIONING",
    "APP_CNF_BDB_COMMISSIONING_NOTIFICATION",
}


def test_table_is_complete_unique_and_paired() -> None:
    names = [c.full_name for c in COMMANDS]
    assert len(names) == len(set(names))
    assert set(names) >= REQUIRED
    for c in COMMANDS:
        assert LAYOUTS[(c.cmd0, c.cmd_id)].command is c
        if c.type == CommandType.SREQ:
            assert c.srsp_cmd0 == c.cmd0 + 0x40
            assert LAYOUTS[(c.srsp_cmd0, c.cmd_id)].is_response
    assert (0x60, 0x00) in LAYOUTS  # RPC error


def _zigpy_class(cmd0: int, cmd1: int):
    from zigpy_znp.types.commands import CommandHeader

    return zigpy_cmds.COMMANDS_BY_ID.get(CommandHeader(cmd0 | (cmd1 << 8)))


def _layouts_both_declare():
    out = []
    for key, layout in LAYOUTS.items():
        cls = _zigpy_class(*key)
        if cls is not None:
            out.append((key, layout, cls))
    return out


def test_both_sides_declare_the_core_commands() -> None:
    both = {lay.command.full_name for _, lay, _ in _layouts_both_declare()}
    assert both >= REQUIRED - {"APP_CNF_BDB_COMMISSIONING_NOTIFICATION"}


def _norm(v):
    """zigpy-znp values -> plain Python for comparison with zigloc's."""
    if isinstance(v, bytes | bytearray):
        return bytes(v)
    if hasattr(v, "serialize") and type(v).__name__ in ("EUI64", "ExtendedPanId"):
        return str(v).lower()
    if isinstance(v, int):
        return int(v)
    if isinstance(v, list | tuple):
        return [_norm(x) for x in v]
    return v


def test_cross_implementation_random_instances() -> None:
    rng = random.Random(1234)
    checked = 0
    for _key, layout, cls in _layouts_both_declare():
        for _ in range(30):
            values = {name: t.example(rng) for name, t in layout.fields}
            payload = encode_fields(layout.fields, values)
            # zigpy-znp decodes zigloc's encoding ...
            zframe = zigpy_frames.GeneralFrame(cls.header, payload)
            zcmd = cls.from_frame(zframe)
            # ... to the same values (flat fields compared positionally) ...
            zvals = [v for v in zcmd.as_dict().values() if v is not None]
            flat = [(n, values[n]) for n, _ in layout.fields]
            if len(zvals) == len(flat) and layout.command.full_name != "ZDO_MGMT_LQI_RSP":
                for (name, ours), theirs in zip(flat, zvals, strict=True):
                    if isinstance(ours, int | bytes | str):
                        assert _norm(theirs) == ours, (layout.command.full_name, name)
            # ... and re-encodes it byte for byte; zigloc decodes zigpy-znp's encoding back.
            again = zcmd.to_frame().data
            assert again == payload, layout.command.full_name
            assert decode_fields(layout.fields, again, layout.optional_tail) == values
            checked += 1
    assert checked >= 30 * 18


class _Collector:
    def __init__(self) -> None:
        self.frames = []

    def frame_received(self, frame) -> None:
        self.frames.append((int(frame.header) & 0xFF, int(frame.header) >> 8, bytes(frame.data)))


def _zigpy_parse(stream: bytes) -> list[tuple[int, int, bytes]]:
    col = _Collector()
    proto = zigpy_uart.ZnpMtProtocol(col)
    for i in range(0, len(stream), 64):
        proto.data_received(stream[i : i + 64])
    return col.frames


frames_st = st.builds(
    Frame,
    st.sampled_from([0x21, 0x44, 0x45, 0x61, 0x64, 0x41]),
    st.integers(0, 255),
    st.binary(max_size=60),
)
noise_st = st.one_of(
    st.binary(max_size=30),
    st.builds(
        lambda f, i: f.to_bytes()[: max(1, i % len(f.to_bytes()))], frames_st, st.integers(1, 100)
    ),  # truncated copy
    st.builds(lambda f: f.to_bytes()[:-1] + bytes([f.to_bytes()[-1] ^ 0x55]), frames_st),  # bad FCS
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(noise_st, frames_st), max_size=8))
def test_loses_no_frame_zigpy_znp_recovers(pairs) -> None:
    stream = b"".join(n + f.to_bytes() for n, f in pairs)
    ours = [(f.cmd0, f.cmd1, f.payload) for f in FrameParser().feed(stream)]
    theirs = _zigpy_parse(stream)
    # Every frame zigpy-znp recovers, zigloc recovers too (in order).
    it = iter(ours)
    assert all(any(x == t for x in it) for t in theirs), (theirs, ours)
