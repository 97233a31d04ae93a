"""A real third-party host library (zigpy-znp, GPL-3.0, test-only) accepts the fake CC2530:
probe, ping, version, NV read/write, AF_REGISTER, with and without the bootloader wait."""

from __future__ import annotations

import asyncio

import pytest

from tests.conftest import Rig

zigpy_znp_api = pytest.importorskip("zigpy_znp.api")
c = pytest.importorskip("zigpy_znp.commands")
zt = pytest.importorskip("zigpy_znp.types")
conf = pytest.importorskip("zigpy_znp.config")


async def _session(path: str) -> dict:
    config = conf.CONFIG_SCHEMA(
        {conf.CONF_DEVICE: {conf.CONF_DEVICE_PATH: path, "baudrate": 115200, "flow_control": None}}
    )
    znp = zigpy_znp_api.ZNP(config)
    await asyncio.wait_for(znp.connect(), 20)
    try:
        ping = await znp.request(c.SYS.Ping.Req())
        version = await znp.request(c.SYS.Version.Req())
        nv = await znp.request(c.SYS.OSALNVRead.Req(Id=0x008F, Offset=0))
        w = await znp.request(
            c.SYS.OSALNVWrite.Req(Id=0x008F, Offset=0, Value=zt.ShortBytes(b"\x01"))
        )
        nv2 = await znp.request(c.SYS.OSALNVRead.Req(Id=0x008F, Offset=0))
        reg = await znp.request(
            c.AF.Register.Req(
                Endpoint=0x0A,
                ProfileId=0xC25D,
                DeviceId=1,
                DeviceVersion=1,
                LatencyReq=c.af.LatencyReq.NoLatencyReqs,
                InputClusters=[0xFC10],
                OutputClusters=[0xFC10],
            )
        )
        dup = await znp.request(
            c.AF.Register.Req(
                Endpoint=0x0A,
                ProfileId=0xC25D,
                DeviceId=1,
                DeviceVersion=1,
                LatencyReq=c.af.LatencyReq.NoLatencyReqs,
                InputClusters=[],
                OutputClusters=[],
            )
        )
        return {
            "ping": ping,
            "version": version,
            "nv": nv,
            "write": w,
            "nv2": nv2,
            "reg": reg,
            "dup": dup,
            "zstack": znp.version,
        }
    finally:
        znp.close()


@pytest.mark.parametrize("bootloader", [False, True], ids=["app", "bootloader-wait"])
def test_zigpy_znp_probe_and_requests(rig: Rig, bootloader: bool) -> None:
    args = ["--world", "sim:paper-small-noise", "--duration", "2"]
    rig.start_fake(*args, *(["--bootloader"] if bootloader else []))
    r = asyncio.run(_session(str(rig.tty)))
    assert r["ping"].Capabilities & 0x0001  # SYS
    assert (r["version"].MajorRel, r["version"].MinorRel, r["version"].MaintRel) == (2, 6, 3)
    assert r["nv"].Status == zt.Status.SUCCESS and r["nv"].Value == b"\x00"
    assert r["write"].Status == zt.Status.SUCCESS
    assert r["nv2"].Value == b"\x01"
    assert r["reg"].Status == zt.Status.SUCCESS
    assert r["dup"].Status == 0xB8  # already registered
    assert r["zstack"] == 1.2
