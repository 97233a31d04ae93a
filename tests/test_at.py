"""The AT dialect codec: line endings, replies, events, noise, overlong lines."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.at import (
    MAX_LINE,
    AtError,
    AtEvent,
    AtLineParser,
    AtMalformed,
    AtOk,
    AtValue,
    encode_command,
    encode_event,
    encode_value,
)


def test_commands_encode_from_table() -> None:
    assert encode_command("RESET") == b"AT+RESET\r\n"
    assert encode_command("VER", query=True) == b"AT+VER?\r\n"
    assert encode_command("PJOIN", 60) == b"AT+PJOIN=60\r\n"
    assert (
        encode_command("SEND", 0x1001, 10, 0xFC10, b"\x01\xab") == b"AT+SEND=1001,10,FC10,01AB\r\n"
    )


def test_all_line_endings_and_reply_forms() -> None:
    p = AtLineParser()
    out = p.feed(b"OK\rERROR:60\nERR 3\r\nERR,4\n\rERROR\r\n\r\n+VER=1.2,1\r\n")
    assert out == [
        AtOk(),
        AtError(code=60),
        AtError(code=3),
        AtError(code=4),
        AtError(code=None),
        AtValue(name="VER", fields={"firmware": "1.2", "spec": 1}, raw="+VER=1.2,1"),
    ]


def test_rx_event_decodes_fields_and_split_chunks() -> None:
    line = encode_event(
        "RX", src_addr=0x1001, endpoint=10, cluster_id=0xFC10, link_quality=156, data=b"\x01\x02"
    )
    p = AtLineParser()
    got = p.feed(line[:7]) + p.feed(line[7:])
    assert got == [
        AtEvent(
            name="RX",
            fields={
                "src_addr": 0x1001,
                "endpoint": 10,
                "cluster_id": 0xFC10,
                "link_quality": 156,
                "data": b"\x01\x02",
            },
            raw=line.decode().strip(),
        )
    ]
    join = p.feed(encode_event("JOIN", nwk_addr=0x1001, ieee_addr="00:12:4b:00:00:00:00:01"))
    assert join[0].fields == {"nwk_addr": 0x1001, "ieee_addr": "00:12:4b:00:00:00:00:01"}
    info = p.feed(encode_value("NETINFO", role="COORD", channel=11, pan_id=0x1A62, short_addr=0))
    assert info[0].fields["pan_id"] == 0x1A62


def test_noise_overlong_and_malformed_are_counted_not_raised() -> None:
    p = AtLineParser()
    out = p.feed(
        b"\x00\xff\x13garbage\r\n"
        + b"X" * (MAX_LINE + 50)
        + b"\r\nOK\r\n"
        + b"+RX:zz,1,2,3,00\r\nhello\r\n+NOSEP\r\n"
    )
    assert out[0] == AtMalformed(line="\x00\xff\x13garbage", reason="binary noise")
    assert out[1] == AtOk()
    assert isinstance(out[2], AtMalformed) and "invalid literal" in out[2].reason
    assert isinstance(out[3], AtMalformed)
    assert isinstance(out[4], AtMalformed)
    assert p.counters["overlong"] == 1 and p.counters["noise"] == 1
    assert p.counters["malformed"] == 3


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_any_bytes_never_raise(data: bytes) -> None:
    p = AtLineParser()
    for i in range(0, len(data), 50):
        p.feed(data[i : i + 50])
