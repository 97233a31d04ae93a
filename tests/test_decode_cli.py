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
