"""``zigloc backup --device`` and ``zigloc restore FILE --device``: the coordinator's network
read or written directly on its port, with no daemon running (it would hold the port).

A restore checks everything before it writes anything: the file (``read_backup``), the
coordinator (it must answer and be one whose table holds the backup's devices, and a Home 1.2
chip cannot take link keys), then writes the network with its frame counter advanced by the
margin, and records it as zigloc's network in the state directory.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from gateway.api.schema import RELEASE
from gateway.config import RadioConfig
from gateway.network.backup import BackupError, check_restorable, read_backup, to_backup
from gateway.network.settings import FRAME_COUNTER_MARGIN
from gateway.network.store import NetworkStore
from gateway.radio.forming import stack_info, struct_alignment
from gateway.radio.ports import open_port, parse_device
from gateway.radio.znp_client import ZnpClient
from gateway.radio.znp_nv import NvAccess, address_table_size, read_network, write_network
from gateway.radio.znp_session import CAP_APP_CNF, probe

SOURCE = f"zigloc@{RELEASE}"


async def _connect(device: str, timeout: float) -> tuple[Any, ZnpClient, NvAccess]:
    transport, client = await open_port(parse_device(device), lambda: ZnpClient(lambda f, d: None))
    cfg = RadioConfig(probe_total_s=timeout)
    info = await probe(client, cfg)
    ping = await client.request("SYS_PING")
    z3 = bool(ping["capabilities"] & CAP_APP_CNF)
    acc = NvAccess(client, z3, await struct_alignment(client, 2.0), 2.0)
    del info
    return transport, client, acc


async def _backup(device: str, timeout: float) -> dict[str, Any]:
    transport, _, acc = await _connect(device, timeout)
    try:
        s = await read_network(acc)
        if s is None:
            raise BackupError(f"{device}: the coordinator holds no network")
        return to_backup(s, SOURCE, stack_info(acc))
    finally:
        transport.close()


async def _restore(
    path: str, device: str, state_dir: str | None, margin: int, timeout: float
) -> dict[str, Any]:
    s = read_backup(path).advanced(margin)
    transport, _, acc = await _connect(device, timeout)
    try:
        check_restorable(s, acc.z3, await address_table_size(acc), Path(path).name)
        written = await write_network(acc, s, 30.0)
    finally:
        transport.close()
    if state_dir is not None:
        NetworkStore(state_dir, SOURCE).save_network(written, stack_info(acc))
    return written.public() | {"frame_counter": written.frame_counter}


def backup(device: str, timeout: float = 10.0) -> dict[str, Any]:
    return asyncio.run(_backup(device, timeout))


def restore(
    path: str,
    device: str,
    state_dir: str | None,
    margin: int = FRAME_COUNTER_MARGIN,
    timeout: float = 10.0,
) -> dict[str, Any]:
    return asyncio.run(_restore(path, device, state_dir, margin, timeout))
