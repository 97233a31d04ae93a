"""``zigloc decode`` as a real process on captured bytes (ZNP and AT)."""

from __future__ import annotations

import json
import subprocess
import sys

from protocol.at import encode_event
from protocol.frame import encode_frame
from protocol.robot import (
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Observation,
    Observations,
    RangeItem,
    Ranges,
    encode_message,
)
from protocol.znp import request
from tests.conftest import ROOT, h


def run_decode(data: bytes, *args: str) -> tuple[list[dict], dict]:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "decode", "-", *args],
        input=data,
        capture_output=True,
        cwd=ROOT,
        check=True,
        timeout=60,
    )
    lines = [json.loads(x) for x in p.stdout.decode().splitlines()]
    return lines, json.loads(p.stderr.decode().strip().splitlines()[-1])["summary"]


def robot_payload() -> bytes:
    return encode_message(
        Observations(
            robot_id=3,
            seq=7,
            t=1.5,
            items=[Observation(subject=6, kind=0, range=1.682, bearing=0.032)],
        )
    )


def test_decode_znp_stream_with_robot_message_noise_and_unknown() -> None:
    af = request(
        "AF_INCOMING_MSG",
        group_id=0,
        cluster_id=ZIGLOC_CLUSTER_ID,
        src_addr=0x1003,
        src_endpoint=ZIGLOC_ENDPOINT,
        dst_endpoint=ZIGLOC_ENDPOINT,
        was_broadcast=0,
        link_quality=200,
        security_use=0,
        timestamp=1234,
        trans_seq_number=1,
        data=robot_payload(),
        mac_src_addr=0x1003,
        radius=0x1D,
    ).to_bytes()
    bad_robot = request(
        "AF_INCOMING_MSG",
        group_id=0,
        cluster_id=ZIGLOC_CLUSTER_ID,
        src_addr=0x1003,
        src_endpoint=10,
        dst_endpoint=10,
        was_broadcast=0,
        link_quality=200,
        security_use=0,
        timestamp=1,
        trans_seq_number=2,
        data=b"\x02\x03",
        mac_src_addr=0x1003,
        radius=1,
    ).to_bytes()
    stream = (
        h("FE 00 21 01 20")
        + b"\x00\x01garbage"
        + af
        + encode_frame(0x47, 0x77, b"\x05")
        + h("FE 02 61 01 11 00 74")
        + bad_robot
    )
    out, summary = run_decode(stream)
    assert [o["command"] for o in out] == ["PING", "INCOMING_MSG", None, "INCOMING_MSG"]
    assert out[0] == {
        "type": "SREQ",
        "subsystem": "SYS",
        "command": "PING",
        "cmd0": 33,
        "cmd1": 1,
        "payload": "",
        "fields": {},
    }
    assert out[1]["type"] == "AREQ" and out[1]["cmd0"] == 68 and out[1]["cmd1"] == 129
    assert out[1]["fields"]["link_quality"] == 200
    assert out[1]["robot"]["type"] == "observations" and out[1]["robot"]["robot_id"] == 3
    assert out[2]["command"] is None and out[2]["error"] == "unknown command"
    assert out[3]["robot_error"]["field"] == "header"
    assert summary["bad_fcs"] == 1 and summary["frames"] == 4
    assert summary["skipped_bytes"] >= 9


def test_decode_at_lines() -> None:
    data = (
        b"OK\r\n"
        + encode_event(
            "RX",
            src_addr=0x1003,
            endpoint=10,
            cluster_id=0xFC10,
            link_quality=150,
            data=robot_payload(),
        )
        + b"ERROR:60\n\x01\x02noise\r\n"
    )
    out, summary = run_decode(data, "--format", "at")
    assert [o["type"] for o in out] == ["OK", "EVENT", "ERROR", "MALFORMED"]
    assert out[1]["robot"]["items"][0]["range"] == 1.682
    assert out[2]["code"] == 60
    assert summary["noise"] == 1


def ranges_payload(patch: dict[int, int] | None = None) -> bytes:
    """A ranges message, with the bytes at the keys of ``patch`` replaced."""
    msg = Ranges(
        robot_id=4,
        seq=9,
        t=2.25,
        items=[
            RangeItem(subject=105, kind=0, range=2.955, rssi=-61.5),
            RangeItem(subject=2, kind=1, range=1.25, rssi=-55.0),
        ],
    )
    raw = bytearray(encode_message(msg))
    for offset, value in (patch or {}).items():
        raw[offset] = value
    return bytes(raw)


def test_decode_ranges_over_znp_and_at() -> None:
    """A range-only message (type 5) decodes with its items' RSSI; a bad one names its field,
    over both transports."""
    af = [
        request(
            "AF_INCOMING_MSG",
            group_id=0,
            cluster_id=ZIGLOC_CLUSTER_ID,
            src_addr=0x1004,
            src_endpoint=ZIGLOC_ENDPOINT,
            dst_endpoint=ZIGLOC_ENDPOINT,
            was_broadcast=0,
            link_quality=180,
            security_use=0,
            timestamp=7,
            trans_seq_number=n,
            data=payload,
            mac_src_addr=0x1004,
            radius=1,
        ).to_bytes()
        for n, payload in enumerate([ranges_payload(), ranges_payload({10: 7})])
    ]
    out, _ = run_decode(b"".join(af))
    robot = out[0]["robot"]
    assert robot["type"] == "ranges" and robot["robot_id"] == 4
    assert robot["items"][0] == {
        "subject": 105,
        "kind": 0,
        "range": 2.955,
        "sigma": None,
        "rssi": -61.5,
    }
    assert robot["items"][1]["kind"] == 1 and robot["items"][1]["rssi"] == -55.0
    assert out[1]["robot_error"]["field"] == "quality_kind"
    at = b"".join(
        encode_event("RX", src_addr=0x1004, endpoint=10, cluster_id=0xFC10, link_quality=99, data=p)
        for p in (ranges_payload(), ranges_payload({13: 0xFF, 14: 0xFF}))
    )
    out, _ = run_decode(at, "--format", "at")
    assert out[0]["robot"]["items"][0]["rssi"] == -61.5
    assert out[1]["robot_error"]["field"] == "items[0].range_mm"


def test_the_at_md_ranges_example_decodes() -> None:
    line = next(
        ln.strip() for ln in (ROOT / "firmware_spec" / "AT.md").read_text().splitlines()
        if ln.strip().startswith("+RX:1004")
    )  # fmt: skip
    out, _ = run_decode(line.encode() + b"\r\n", "--format", "at")
    assert out[0]["robot"]["type"] == "ranges"
    assert [i["rssi"] for i in out[0]["robot"]["items"]] == [-61.5, -55.0]
