"""The fake CC2530, sans-I/O: bootloader, commands from the table, RPC errors, data requests
with BUFFER_FULL and MAC failures, Z-Stack 3.x commissioning."""

from __future__ import annotations

from gateway.fake.radio import Z_STACK_3, FakeRadio
from protocol.frame import Frame, FrameParser
from protocol.znp import request


def frames(out: list[tuple[float, bytes]]) -> list[Frame]:
    return FrameParser().feed(b"".join(b for _, b in out))


def test_bootloader_waits_for_skip_byte_then_boots() -> None:
    r = FakeRadio(bootloader=True)
    assert r.receive(request("SYS_PING").to_bytes()) == []
    (ind,) = frames(r.receive(b"\xef" * 256))
    assert ind.decode().command.full_name == "SYS_RESET_IND"
    (rsp,) = frames(r.receive(request("SYS_PING").to_bytes()))
    assert rsp.decode().fields["capabilities"] & 0x0001


def test_unknown_sreq_gets_rpc_error_and_unknown_areq_vanishes() -> None:
    r = FakeRadio()
    (err,) = frames(r.receive(Frame(0x27, 0x77).to_bytes()))  # UTIL, unknown id
    assert err.decode().fields == {"error_code": 2, "req_cmd0": 0x27, "req_cmd1": 0x77}
    (err,) = frames(r.receive(Frame(0x3A, 0x01).to_bytes()))  # unknown subsystem
    assert err.decode().fields["error_code"] == 1
    assert r.receive(Frame(0x47, 0x77).to_bytes()) == []
    (err,) = frames(r.receive(Frame(0x21, 0x08, b"\x01").to_bytes()))  # NV read, too short
    assert err.decode().fields["error_code"] == 3


def _data_request(trans_id: int) -> bytes:
    return request(
        "AF_DATA_REQUEST",
        dst_addr=0x1001,
        dst_endpoint=10,
        src_endpoint=10,
        cluster_id=0xFC10,
        trans_id=trans_id,
        options=0,
        radius=30,
        data=b"\x01",
    ).to_bytes()


def test_data_request_confirm_buffer_full_and_mac_failure() -> None:
    r = FakeRadio()
    srsp, conf = frames(r.receive(_data_request(1)))
    assert srsp.decode().fields == {"status": 0}
    assert conf.decode().fields == {"status": 0, "endpoint": 10, "trans_id": 1}
    r.faults.buffer_full = 1
    (srsp,) = frames(r.receive(_data_request(2)))
    assert srsp.decode().fields == {"status": 0x11}
    r.faults.mac_failures = 1
    srsp, conf = frames(r.receive(_data_request(3)))
    assert srsp.decode().fields["status"] == 0 and conf.decode().fields["status"] == 0xE9


def test_z_stack_3_bdb_commissioning_and_capability() -> None:
    r = FakeRadio(product=Z_STACK_3)
    (ping,) = frames(r.receive(request("SYS_PING").to_bytes()))
    assert ping.decode().fields["capabilities"] & 0x0400  # APP_CNF: the 3.x detection rule
    out = frames(r.receive(request("APP_CNF_BDB_START_COMMISSIONING", mode=4).to_bytes()))
    names = [f.decode().command.full_name for f in out]
    assert names == [
        "APP_CNF_BDB_START_COMMISSIONING",
        "ZDO_STATE_CHANGE_IND",
        "APP_CNF_BDB_COMMISSIONING_NOTIFICATION",
    ]
    home = FakeRadio()
    (err,) = frames(home.receive(request("APP_CNF_BDB_START_COMMISSIONING", mode=4).to_bytes()))
    assert err.decode().command.name == "COMMAND_NOT_RECOGNIZED"
