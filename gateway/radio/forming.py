"""The network step of the ZNP start-up: read what the coordinator holds, decide with
``gateway.network.plan`` (resume, form, restore, refuse), carry it out through
``gateway.radio.znp_nv``, and after the network is up, read it back and hand it to the keeper
(the daemon's ``NetworkKeeper``: state directory, backups, bindings).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import structlog

from gateway.config import RadioConfig
from gateway.network.backup import BackupError, check_restorable
from gateway.network.plan import Action, plan
from gateway.network.settings import NetworkSettings, generate, quietest_channel
from gateway.radio.znp_client import ZnpClient, ZnpTimeout
from gateway.radio.znp_nv import (
    NvAccess,
    address_table_size,
    energy_scan,
    read_network,
    write_network,
)
from protocol.nv import OsalNv

log = structlog.get_logger("zigloc.radio")

PACKED_DEVICE_BYTES = 28  # UTIL_ASSOC_FIND_DEVICE reply: a CC253x packs its structs
ALIGNED_DEVICE_BYTES = 36  # ARM (CC2538, CC26xx/CC13xx) aligns them
NV_TIMEOUT_S = 6.0  # NV reads at start-up: a busy CC2530 also forwards every robot's frames
PERMIT_JOIN_BROADCAST = 0xFFFC  # all routers and the coordinator
ADDR_MODE_BROADCAST = 0x0F


class SessionFatal(RuntimeError):
    """Start-up must not be retried (e.g. a foreign network that is not to be overwritten)."""


class NetworkKeeper(Protocol):
    form_new: bool
    channel: int | None
    scan_channels: tuple[int, ...]
    margin: int

    def ours(self) -> NetworkSettings | None: ...
    def latest_backup(self) -> NetworkSettings | None: ...
    def writing_onto(self) -> str | None: ...
    def begin_writing(self, coordinator_ieee: str, action: str) -> None: ...
    def adopt(self, s: NetworkSettings, action: str, stack: dict[str, Any]) -> None: ...


@dataclass
class NetworkStep:
    acc: NvAccess
    action: Action
    expected: NetworkSettings | None


async def struct_alignment(client: ZnpClient, timeout: float) -> bool:
    rsp = await client.request("UTIL_ASSOC_FIND_DEVICE", index=0, timeout=timeout)
    return len(rsp["device"]) >= ALIGNED_DEVICE_BYTES


def stack_info(acc: NvAccess) -> dict[str, Any]:
    return {"zstack": {"version": 3.30 if acc.z3 else 1.2, "aligned": acc.aligned}}


async def prepare_network(
    client: ZnpClient, cfg: RadioConfig, z3: bool, keeper: NetworkKeeper
) -> NetworkStep:
    """Before the network starts: make the coordinator hold zigloc's network (or refuse)."""
    timeout = max(cfg.sreq_timeout_s, NV_TIMEOUT_S)
    aligned = await struct_alignment(client, timeout)
    acc = NvAccess(client, z3, aligned, timeout)
    current = await read_network(acc)
    ieee_raw = await acc.read(OsalNv.EXTADDR) or bytes(8)
    hw_ieee = ":".join(f"{b:02x}" for b in ieee_raw[::-1])
    unfinished = keeper.writing_onto() == hw_ieee
    p = plan(current, keeper.ours(), keeper.latest_backup(), keeper.form_new, unfinished)
    log.info("network_plan", action=p.action.value, reason=p.reason)
    if p.action is Action.REFUSE:
        raise SessionFatal(p.reason)
    if p.action is Action.RESUME:
        return NetworkStep(acc, p.action, p.settings)
    keeper.begin_writing(hw_ieee, p.action.value)  # cleared by adopt() once the network runs
    if p.action is Action.FORM:
        chosen = keeper.channel

        async def scan(c: ZnpClient) -> int:
            energies = await energy_scan(c, keeper.scan_channels)
            ch = quietest_channel(energies, keeper.scan_channels)
            log.info("energy_scan", energies=energies, channel=ch)
            return ch

        s = generate(chosen or keeper.scan_channels[0], hw_ieee)
        s = await write_network(acc, s, cfg.startup_timeout_s, None if chosen else scan)
        log.warning("network_formed", **s.public())
        return NetworkStep(acc, p.action, s)
    assert p.settings is not None
    s = p.settings.advanced(keeper.margin)
    try:
        check_restorable(s, z3, await address_table_size(acc), "zigloc's latest backup")
    except BackupError as exc:
        raise SessionFatal(f"cannot restore onto this coordinator: {exc}") from None
    s = await write_network(acc, s, cfg.startup_timeout_s)
    log.warning("network_restored", frame_counter=s.frame_counter, **s.public())
    return NetworkStep(acc, p.action, s)


async def confirm_network(
    client: ZnpClient, step: NetworkStep, keeper: NetworkKeeper
) -> NetworkSettings:
    """After start-up: the coordinator runs the network expected; joining closed; keep it."""
    s = await read_network(step.acc)
    if s is None or (step.expected is not None and not s.same_network(step.expected)):
        raise SessionFatal("the coordinator did not keep the network written to it")
    await permit_join(client, 0)
    keeper.adopt(s, step.action.value, stack_info(step.acc))
    return s


async def permit_join(client: ZnpClient, seconds: int) -> None:
    """Open joining for ``seconds`` (1-254) on every router, or close it (0)."""
    await client.request(
        "ZDO_MGMT_PERMIT_JOIN_REQ",
        addr_mode=ADDR_MODE_BROADCAST,
        dst_addr=PERMIT_JOIN_BROADCAST,
        duration=max(0, min(254, int(seconds))),
        tc_significance=1,
    )


async def ask_to_leave(client: ZnpClient, nwk: int, ieee: str) -> None:
    """ZDO_MGMT_LEAVE_REQ: the node at ``nwk`` leaves (without rejoining)."""
    await client.request(
        "ZDO_MGMT_LEAVE_REQ", dst_addr=nwk, device_addr=ieee, remove_children_rejoin=0
    )


LQI_TIMEOUT_S = 3.0  # a router answers in tens of ms; an absent one never does
MAX_LQI_PAGES = 32


async def lqi_table(
    client: ZnpClient, dst: int, timeout: float = LQI_TIMEOUT_S
) -> list[dict[str, Any]]:
    """Every neighbour record of the device at ``dst`` (paged, as ZDO_MGMT_LQI_RSP returns 3 a
    page); ``ZnpTimeout`` if it does not answer."""
    out: list[dict[str, Any]] = []
    for _ in range(MAX_LQI_PAGES):
        w = client.expect("ZDO_MGMT_LQI_RSP", lambda f, d=dst: f["src_addr"] == d)
        await client.request("ZDO_MGMT_LQI_REQ", dst_addr=dst, start_index=len(out))
        f = await client.wait(w, timeout)
        page = f.get("neighbor_table_list", []) if f.get("status") == 0 else []
        out += page
        if not page or len(out) >= f.get("neighbor_table_entries", 0):
            break
    return out


async def walk_lqi(client: ZnpClient) -> tuple[dict[int, list[dict[str, Any]]], list[int]]:
    """The coordinator's table, then every router's found in them (end devices are not asked:
    they sleep and keep no table). Returns (tables by NWK, routers that did not answer)."""
    tables: dict[int, list[dict[str, Any]]] = {}
    unreachable: list[int] = []
    todo = [0]
    while todo:
        dst = todo.pop(0)
        try:
            tables[dst] = await lqi_table(client, dst)
        except ZnpTimeout:
            unreachable.append(dst)
            continue
        for r in tables[dst]:
            nwk = r["network_address"]
            if r["device_type_rx_relation"] & 0x03 == 1 and nwk not in tables and nwk not in todo:
                todo.append(nwk)
    return tables, unreachable
