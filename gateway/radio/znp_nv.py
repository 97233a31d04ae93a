"""Z-Stack NV over ZNP: read the network the coordinator holds, write one into it.

``NvAccess`` wraps the SYS NV commands (OSAL items: LENGTH, READ_EXT paged, ITEM_INIT +
WRITE_EXT in 244-byte pieces, DELETE; the Z-Stack 3.x extended tables: NV_LENGTH / READ /
WRITE by sub id). ``read_network`` turns the items into ``NetworkSettings`` (None when no
network is formed); ``write_network`` forms a network with given settings the way Z-Stack
accepts it (the procedure zigpy-znp and zigbee-herdsman use, notes/znp_network.md section 2):

1. clear the formation flags, STARTUP_OPTION = ClearState | ClearConfig, soft reset;
2. form a temporary network (PAN 0xFFFF = any, a random extended PAN id and key, the target
   channel), start it, reset; an energy scan can pick the channel while it runs;
3. patch the NIB and write the key, extended PAN id, channel, coordinator address, frame
   counter and the address-manager rows; set HAS_CONFIGURED; reset.

Struct layouts come from ``protocol.nv``: packed on Home 1.2 (CC253x), aligned on 3.x.
"""

from __future__ import annotations

import secrets
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any

import structlog

from gateway.network.settings import Device, LinkKey, NetworkSettings
from gateway.radio.znp_client import ZnpClient
from protocol import nv
from protocol.nv import ExNv, OsalNv

log = structlog.get_logger("zigloc.radio")

WRITE_CHUNK_BYTES = 244  # what one SYS_OSAL_NV_WRITE_EXT carries (zigpy-znp uses the same)
NV_ITEM_UNINIT = 0x09
STATE_COORDINATOR = 9
BDB_MODE_FORMATION = 0x04
FORMING_TIMEOUT_S = 30.0  # the temporary network's formation (an energy scan on a CC2531)
ENERGY_SCAN_DURATION = 3  # (2^3 + 1) x 15.36 ms a channel: 2.2 s for all 16
ENERGY_SCAN_TIMEOUT_S = 10.0
MAX_ROWS = 256  # a sanity bound on an extended table


class NvError(RuntimeError):
    """The coordinator refused an NV operation; the message names the item."""


class NvAccess:
    def __init__(self, client: ZnpClient, z3: bool, aligned: bool, timeout_s: float) -> None:
        self.c = client
        self.z3 = z3
        self.aligned = aligned
        self.t = timeout_s

    async def length(self, item: int) -> int:
        rsp = await self.c.request("SYS_OSAL_NV_LENGTH", id=item, timeout=self.t)
        return rsp["item_len"]

    async def read(self, item: int) -> bytes | None:
        n = await self.length(item)
        if n == 0:
            return None
        data = b""
        while len(data) < n:
            rsp = await self.c.request(
                "SYS_OSAL_NV_READ_EXT", id=item, offset=len(data), timeout=self.t
            )
            if rsp["status"] != 0 or not rsp["value"]:
                raise NvError(f"NV item 0x{item:04x}: read refused (status 0x{rsp['status']:02x})")
            data += rsp["value"]
        return data[:n]

    async def write(self, item: int, value: bytes) -> None:
        n = await self.length(item)
        if n != len(value):
            if n:
                await self.delete(item, n)
            rsp = await self.c.request(
                "SYS_OSAL_NV_ITEM_INIT",
                id=item,
                item_len=len(value),
                value=value[:WRITE_CHUNK_BYTES],
                timeout=self.t,
            )
            if rsp["status"] not in (0, NV_ITEM_UNINIT):
                raise NvError(f"NV item 0x{item:04x}: create refused (0x{rsp['status']:02x})")
        for off in range(0, len(value), WRITE_CHUNK_BYTES):
            rsp = await self.c.request(
                "SYS_OSAL_NV_WRITE_EXT",
                id=item,
                offset=off,
                value=value[off : off + WRITE_CHUNK_BYTES],
                timeout=self.t,
            )
            if rsp["status"] != 0:
                raise NvError(f"NV item 0x{item:04x}: write refused (0x{rsp['status']:02x})")

    async def delete(self, item: int, n: int | None = None) -> None:
        n = await self.length(item) if n is None else n
        if n:
            await self.c.request("SYS_OSAL_NV_DELETE", id=item, item_len=n, timeout=self.t)

    # --- Z-Stack 3.x extended tables -------------------------------------------------------
    async def ex_read(self, item: int, sub: int) -> bytes | None:
        key = {"sys_id": nv.SYS_ID_ZSTACK, "item_id": item, "sub_id": sub}
        n = (await self.c.request("SYS_NV_LENGTH", timeout=self.t, **key))["length"]
        if n == 0:
            return None
        data = b""
        while len(data) < n:
            rsp = await self.c.request(
                "SYS_NV_READ",
                offset=len(data),
                length=min(n - len(data), 240),
                timeout=self.t,
                **key,
            )
            if rsp["status"] != 0 or not rsp["value"]:
                raise NvError(f"NV table {item} row {sub}: read refused")
            data += rsp["value"]
        return data

    async def ex_rows(self, item: int) -> list[bytes]:
        rows = []
        for sub in range(MAX_ROWS):
            row = await self.ex_read(item, sub)
            if row is None:
                break
            rows.append(row)
        return rows

    async def ex_write(self, item: int, sub: int, value: bytes) -> None:
        rsp = await self.c.request(
            "SYS_NV_WRITE",
            sys_id=nv.SYS_ID_ZSTACK,
            item_id=item,
            sub_id=sub,
            offset=0,
            value=value,
            timeout=self.t,
        )
        if rsp["status"] != 0:
            raise NvError(f"NV table {item} row {sub}: write refused (0x{rsp['status']:02x})")


# --- reading ---------------------------------------------------------------------------------
async def _frame_counter(acc: NvAccess, epid: str) -> int:
    if not acc.z3:
        raw = await acc.read(OsalNv.NWKKEY)
        return nv.NWK_ACTIVE_KEY_ITEMS.decode(raw, acc.aligned)["FrameCounter"] if raw else 0
    fallback = 0
    for raw in await acc.ex_rows(ExNv.NWK_SEC_MATERIAL_TABLE):
        row = nv.NWK_SEC_MATERIAL.decode(raw, acc.aligned)
        if row["ExtendedPanID"] == epid:
            return row["FrameCounter"]
        if row["ExtendedPanID"] == nv.EMPTY_IEEE:
            fallback = row["FrameCounter"]
    return fallback


async def _addr_entries(acc: NvAccess) -> list[dict[str, Any]]:
    if acc.z3:
        rows = await acc.ex_rows(ExNv.ADDRMGR)
        return [nv.ADDR_MGR_ENTRY.decode(r, acc.aligned) for r in rows]
    raw = await acc.read(OsalNv.ADDRMGR)
    return nv.ADDR_MGR_ENTRY.decode_array(raw, acc.aligned) if raw else []


async def read_devices(acc: NvAccess, seed: bytes | None) -> tuple[Device, ...]:
    devices: dict[str, Device] = {}
    for e in await _addr_entries(acc):
        if e["extAddr"] in (nv.EMPTY_IEEE, nv.ZERO_IEEE) or e["type"] in (0x00, 0xFF):
            continue
        if e["type"] & (nv.ADDR_ASSOC | nv.ADDR_SECURITY):
            nwk = None if e["nwkAddr"] in (0xFFFE, 0xFFFF) else e["nwkAddr"]
            devices[e["extAddr"]] = Device(e["extAddr"], nwk, bool(e["type"] & nv.ADDR_ASSOC))
    if acc.z3 and seed is not None:
        for raw in await acc.ex_rows(ExNv.TCLK_TABLE):
            row = nv.TCLK_DEV_ENTRY.decode(raw, acc.aligned)
            d = devices.get(row["extAddr"])
            if d is None:
                continue
            key = nv.hashed_link_key(seed, row["extAddr"], row["SeedShift_IcIndex"])
            devices[d.ieee] = replace(d, link_key=LinkKey(key, row["txFrmCntr"], row["rxFrmCntr"]))
    return tuple(devices.values())


async def read_network(acc: NvAccess) -> NetworkSettings | None:
    """The network in the coordinator's NV; None when none is formed."""
    raw = await acc.read(OsalNv.NIB)
    if raw is None:
        return None
    nib = nv.NIB.decode(raw, acc.aligned, trailing=True)
    if nib["nwkLogicalChannel"] == 0 or not nib["nwkKeyLoaded"]:
        return None
    if acc.z3 and await acc.read(OsalNv.BDBNODEISONANETWORK) != b"\x01":
        return None
    key_raw = await acc.read(OsalNv.NWK_ACTIVE_KEY_INFO)
    ieee_raw = await acc.read(OsalNv.EXTADDR)
    if key_raw is None or ieee_raw is None:
        return None
    key = nv.NWK_KEY_DESC.decode(key_raw[:17], acc.aligned)
    seed = (await acc.read(OsalNv.TCLK_SEED)) if acc.z3 else None
    epid = nib["extendedPANID"]
    try:
        return NetworkSettings(
            pan_id=nib["nwkPanId"],
            extended_pan_id=epid,
            channel=nib["nwkLogicalChannel"],
            channel_mask=tuple(nv.channels_of(nib["channelList"])),
            network_key=key["Key"],
            key_seq=key["KeySeqNum"],
            frame_counter=await _frame_counter(acc, epid),
            nwk_update_id=nib["nwkUpdateId"],
            security_level=nib["SecurityLevel"],
            coordinator_ieee=":".join(f"{b:02x}" for b in ieee_raw[::-1]),
            devices=await read_devices(acc, seed[:16] if seed else None),
            tclk_seed=seed[:16] if seed else None,
        )
    except ValueError as exc:  # a half-formed NV (PAN 0xFFFE, channel 0)
        log.info("nv_network_incomplete", error=str(exc))
        return None


# --- writing ---------------------------------------------------------------------------------
async def _start(client: ZnpClient, z3: bool, timeout: float) -> None:
    up = client.expect("ZDO_STATE_CHANGE_IND", lambda f: f["state"] == STATE_COORDINATOR)
    if z3:
        done = client.expect("APP_CNF_BDB_COMMISSIONING_NOTIFICATION")
        await client.request("APP_CNF_BDB_START_COMMISSIONING", mode=BDB_MODE_FORMATION)
        await client.wait(done, timeout)
        up.future.cancel()
    else:
        await client.request("ZDO_STARTUP_FROM_APP", start_delay=100)
        await client.wait(up, timeout)


async def soft_reset(client: ZnpClient, timeout: float) -> None:
    w = client.expect("SYS_RESET_IND")
    client.send("SYS_RESET_REQ", type=1)
    await client.wait(w, timeout)


async def energy_scan(client: ZnpClient, channels: tuple[int, ...]) -> dict[int, int]:
    """Energy (ED 0-255) on each channel, measured by the coordinator of a running network."""
    mask = nv.mask_of(channels)
    w = client.expect("ZDO_MGMT_NWK_UPDATE_NOTIFY")
    await client.request(
        "ZDO_MGMT_NWK_UPDATE_REQ",
        dst_addr=0,
        dst_addr_mode=0x02,
        channels=mask,
        scan_duration=ENERGY_SCAN_DURATION,
        scan_count=1,
        nwk_manager_addr=0,
    )
    f = await client.wait(w, ENERGY_SCAN_TIMEOUT_S)
    scanned = nv.channels_of(f["scanned_channels"])
    return dict(zip(scanned, f["energy_values"], strict=False))


ChannelChooser = Callable[[ZnpClient], Awaitable[int]]


async def write_network(
    acc: NvAccess,
    s: NetworkSettings,
    reset_timeout_s: float,
    choose_channel: ChannelChooser | None = None,
) -> NetworkSettings:
    """Form ``s`` on the coordinator (``choose_channel``: pick the channel on the temporary
    network, e.g. by energy scan); returns the settings written."""
    c, a = acc.c, acc.aligned
    for item in (OsalNv.HAS_CONFIGURED_ZSTACK1, OsalNv.HAS_CONFIGURED_ZSTACK3,
                 OsalNv.ZIGPY_ZNP_MIGRATION_ID, OsalNv.BDBNODEISONANETWORK):  # fmt: skip
        await acc.delete(item)
    await acc.write(
        OsalNv.STARTUP_OPTION, bytes([nv.STARTUP_CLEAR_CONFIG | nv.STARTUP_CLEAR_STATE])
    )
    await soft_reset(c, reset_timeout_s)
    temp_mask = nv.mask_of(s.channel_mask or (s.channel,))
    for item, value in (
        (OsalNv.PANID, (0xFFFF).to_bytes(2, "little")),
        (OsalNv.APS_USE_EXT_PANID, secrets.token_bytes(8)),
        (OsalNv.PRECFGKEY, secrets.token_bytes(16)),
        (OsalNv.PRECFGKEYS_ENABLE, b"\x00"),
        (OsalNv.CHANLIST, temp_mask.to_bytes(4, "little")),
    ):
        await acc.write(item, value)
    if acc.z3:
        await c.request("APP_CNF_BDB_SET_CHANNEL", is_primary=1, channel=temp_mask)
        await c.request("APP_CNF_BDB_SET_CHANNEL", is_primary=0, channel=0)
    await _start(c, acc.z3, FORMING_TIMEOUT_S)
    if choose_channel is not None:
        ch = await choose_channel(c)
        s = replace(s, channel=ch, channel_mask=(ch,))
    await soft_reset(c, reset_timeout_s)
    nib = nv.NIB.decode(await acc.read(OsalNv.NIB) or b"", a, trailing=True)
    nib.update(
        nwkDevAddress=0,
        nwkPanId=s.pan_id,
        extendedPANID=s.extended_pan_id,
        nwkUpdateId=s.nwk_update_id,
        nwkLogicalChannel=s.channel,
        channelList=nv.mask_of(s.channel_mask or (s.channel,)),
        SecurityLevel=s.security_level,
        nwkManagerAddr=0,
        nwkCoordAddress=0,
        nwkKeyLoaded=1,
    )
    epid = bytes.fromhex(s.extended_pan_id.replace(":", ""))[::-1]
    key_desc = nv.NWK_KEY_DESC.encode({"KeySeqNum": s.key_seq, "Key": s.network_key}, a)
    items: list[tuple[int, bytes]] = [
        (OsalNv.NIB, nv.NIB.encode(nib, a)),
        (OsalNv.APS_USE_EXT_PANID, epid),
        (OsalNv.EXTENDED_PAN_ID, epid),
        (OsalNv.PRECFGKEY, s.network_key),
        (OsalNv.CHANLIST, nv.mask_of(s.channel_mask or (s.channel,)).to_bytes(4, "little")),
        (OsalNv.EXTADDR, bytes.fromhex(s.coordinator_ieee.replace(":", ""))[::-1]),
        (OsalNv.LOGICAL_TYPE, b"\x00"),
        (OsalNv.NWK_ACTIVE_KEY_INFO, key_desc),
        (OsalNv.NWK_ALTERN_KEY_INFO, key_desc),
    ]
    seed = s.tclk_seed or secrets.token_bytes(16)
    if acc.z3:
        items.append((OsalNv.TCLK_SEED, seed))
    else:
        items.append(
            (
                OsalNv.TCLK_SEED,
                nv.TC_LINK_KEY_12.encode({"ExtAddr": nv.EMPTY_IEEE, "Key": nv.TC_LINK_KEY}, a),
            )
        )
    for item, value in items:
        await acc.write(item, value)
    await _write_frame_counter(acc, s)
    await _write_devices(acc, s, seed)
    flag = OsalNv.HAS_CONFIGURED_ZSTACK3 if acc.z3 else OsalNv.HAS_CONFIGURED_ZSTACK1
    await acc.write(flag, bytes([nv.CONFIGURED_FLAG]))
    await soft_reset(c, reset_timeout_s)
    return replace(s, tclk_seed=seed if acc.z3 else None)


async def _write_frame_counter(acc: NvAccess, s: NetworkSettings) -> None:
    a = acc.aligned
    if not acc.z3:
        await acc.write(
            OsalNv.NWKKEY,
            nv.NWK_ACTIVE_KEY_ITEMS.encode(
                {"KeySeqNum": s.key_seq, "Key": s.network_key, "FrameCounter": s.frame_counter}, a
            ),
        )
        return
    for sub in range(MAX_ROWS):
        if await acc.ex_read(ExNv.NWK_SEC_MATERIAL_TABLE, sub) is None:
            break
        row = (
            {"FrameCounter": s.frame_counter, "ExtendedPanID": s.extended_pan_id}
            if sub == 0
            else {}
        )
        await acc.ex_write(ExNv.NWK_SEC_MATERIAL_TABLE, sub, nv.NWK_SEC_MATERIAL.encode(row, a))


def _key_shift(seed: bytes, d: Device) -> int | None:
    if d.link_key is None:
        return None
    return next(
        (n for n in range(16) if nv.hashed_link_key(seed, d.ieee, n) == d.link_key.key), None
    )


async def _write_devices(acc: NvAccess, s: NetworkSettings, seed: bytes) -> None:
    a = acc.aligned
    rows = []
    keyed = []
    for d in s.devices:
        shift = _key_shift(seed, d) if acc.z3 else None
        if d.link_key is not None and shift is None:
            log.warning("link_key_not_restorable", ieee=d.ieee, stack="3.x" if acc.z3 else "1.2")
        kind = (nv.ADDR_ASSOC if d.is_child else 0) | (nv.ADDR_SECURITY if shift is not None else 0)
        rows.append(
            {
                "type": kind or nv.ADDR_ASSOC,
                "nwkAddr": 0xFFFE if d.nwk is None else d.nwk,
                "extAddr": d.ieee,
            }
        )
        if shift is not None and d.link_key is not None:
            keyed.append(
                {
                    "txFrmCntr": d.link_key.tx_counter,
                    "rxFrmCntr": d.link_key.rx_counter,
                    "extAddr": d.ieee,
                    "keyAttributes": nv.KEY_VERIFIED,
                    "keyType": 0,
                    "SeedShift_IcIndex": shift,
                }
            )
    empty = nv.empty_addr_entry(acc.z3)
    if acc.z3:
        for sub in range(MAX_ROWS):
            if await acc.ex_read(ExNv.ADDRMGR, sub) is None:
                break
            row = rows[sub] if sub < len(rows) else empty
            await acc.ex_write(ExNv.ADDRMGR, sub, nv.ADDR_MGR_ENTRY.encode(row, a))
        for sub in range(MAX_ROWS):
            if await acc.ex_read(ExNv.TCLK_TABLE, sub) is None:
                break
            row = keyed[sub] if sub < len(keyed) else {"keyAttributes": nv.KEY_DEFAULT}
            await acc.ex_write(ExNv.TCLK_TABLE, sub, nv.TCLK_DEV_ENTRY.encode(row, a))
        return
    old = await acc.read(OsalNv.ADDRMGR) or b""
    n = len(old) // nv.ADDR_MGR_ENTRY.size(a)
    if len(rows) > n:
        raise NvError(f"{len(rows)} devices do not fit the coordinator's table of {n}")
    table = rows + [empty] * (n - len(rows))
    await acc.write(OsalNv.ADDRMGR, b"".join(nv.ADDR_MGR_ENTRY.encode(r, a) for r in table))


async def address_table_size(acc: NvAccess) -> int:
    """How many devices the coordinator's address manager holds."""
    return len(await _addr_entries(acc))
