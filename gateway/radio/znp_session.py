"""The coordinator session: probe, start-up state machine, and health (ZNP).

Probe (bounded by ``probe_total_s``): SYS_PING with a short timeout; if silent, the skip-bootloader
burst (256 x 0xEF, which also flushes a device parser stuck after a stray 0xFE), wait, ping again
until the bound; the error names what was seen (silence or undecodable bytes).

Start-up (each step bounded; errors name the step): NV writes (logical type coordinator,
ZDO_DIRECT_CB) -> soft reset -> SYS_RESET_IND -> SYS_VERSION -> network start (Home 1.2:
ZDO_STARTUP_FROM_APP until ZDO_STATE_CHANGE_IND reports 9 = coordinator; Z-Stack 3.x, detected by
the APP_CNF capability: BDB commissioning) -> AF_REGISTER of zigloc's endpoint (0xB8, already
registered, is fine) -> ZDO_MSG_CB_REGISTER.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import time
from dataclasses import dataclass
from typing import Any

import structlog

from gateway.config import RadioConfig
from gateway.network.settings import NetworkSettings
from gateway.radio.forming import NetworkKeeper, confirm_network, prepare_network
from gateway.radio.znp_client import ZnpClient, ZnpRpcError, ZnpTimeout
from gateway.radio.znp_nv import NvError
from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_DEVICE_ID, ZIGLOC_ENDPOINT, ZIGLOC_PROFILE_ID

log = structlog.get_logger("zigloc.radio")

SKIP_BOOTLOADER_BURST = bytes([0xEF]) * 256
CAP_APP_CNF = 0x0400
NV_LOGICAL_TYPE = 0x0087
NV_ZDO_DIRECT_CB = 0x008F
STATE_COORDINATOR = 9
AF_ALREADY_REGISTERED = 0xB8
BDB_MODE_NETWORK_FORMATION = 0x04


class Phase(enum.Enum):
    DISCONNECTED = "disconnected"
    PROBING = "probing"
    STARTING = "starting"
    RUNNING = "running"
    RECOVERING = "recovering"


class SessionError(RuntimeError):
    """Start-up or probe failed; the message names the step."""


@dataclass
class RadioInfo:
    capabilities: int = 0
    version: dict[str, Any] | None = None
    z_stack_3: bool = False
    bootloader_skipped: bool = False
    ieee_addr: str | None = None
    network: NetworkSettings | None = None  # the network it runs (when zigloc keeps one)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "capabilities": self.capabilities,
            "z_stack_3": self.z_stack_3,
            "bootloader_skipped": self.bootloader_skipped,
        }
        if self.version:
            v = self.version
            out["firmware"] = f"{v['major_rel']}.{v['minor_rel']}.{v['maint_rel']}"
            out["product_id"] = v["product_id"]
            if "code_revision" in v:
                out["code_revision"] = v["code_revision"]
        if self.ieee_addr:
            out["ieee_addr"] = self.ieee_addr
        if self.network is not None:
            out["network"] = self.network.public()
        return out


async def probe(client: ZnpClient, cfg: RadioConfig) -> RadioInfo:
    """Find a live ZNP application on the port, skipping a waiting bootloader."""
    info = RadioInfo()
    deadline = time.monotonic() + cfg.probe_total_s
    try:
        rsp = await client.request("SYS_PING", timeout=cfg.probe_ping_timeout_s)
        info.capabilities = rsp["capabilities"]
        return info
    except (ZnpTimeout, ZnpRpcError):
        pass
    log.info("probe_silent_sending_skip_bootloader")
    client.write_raw(SKIP_BOOTLOADER_BURST)
    info.bootloader_skipped = True
    await asyncio.sleep(min(cfg.skip_bootloader_wait_s, max(0.0, deadline - time.monotonic())))
    while time.monotonic() < deadline:
        try:
            rsp = await client.request("SYS_PING", timeout=min(1.0, cfg.probe_ping_timeout_s * 2))
            info.capabilities = rsp["capabilities"]
            return info
        except ZnpTimeout:
            continue
        except ZnpRpcError as exc:
            raise SessionError(f"probe: radio rejects SYS_PING ({exc})") from None
    seen = client.parser.counters
    if client.counters["frames_in"] or seen["skipped_bytes"] or seen["bad_fcs"]:
        raise SessionError(
            f"probe: bytes but no ZNP answer within {cfg.probe_total_s:g} s (parser {seen}); "
            'wrong baud rate, AT-mode firmware (try radio.protocol = "at"), or RTS/CTS mismatch'
        )
    raise SessionError(
        f"probe: the port is silent for {cfg.probe_total_s:g} s; check the device path, power, "
        "the P2.0 UART/SPI strap, and radio rtscts"
    )


async def start_network(
    client: ZnpClient, cfg: RadioConfig, info: RadioInfo, keeper: NetworkKeeper | None = None
) -> None:
    """Bring the coordinator up (holding zigloc's network when a ``keeper`` is given: formed,
    restored or resumed, joining closed) and register zigloc's endpoint."""
    step = "nv_write"
    try:
        await client.request(
            "SYS_OSAL_NV_WRITE",
            id=NV_LOGICAL_TYPE,
            offset=0,
            value=b"\x00",
            timeout=cfg.sreq_timeout_s,
        )
        await client.request(
            "SYS_OSAL_NV_WRITE",
            id=NV_ZDO_DIRECT_CB,
            offset=0,
            value=b"\x01",
            timeout=cfg.sreq_timeout_s,
        )
        if cfg.soft_reset_on_start:
            step = "soft_reset"
            w = client.expect("SYS_RESET_IND")
            client.send("SYS_RESET_REQ", type=1)
            await client.wait(w, cfg.startup_timeout_s)
        step = "version"
        info.version = await client.request("SYS_VERSION", timeout=cfg.sreq_timeout_s)
        ping = await client.request("SYS_PING", timeout=cfg.sreq_timeout_s)
        info.capabilities = ping["capabilities"]
        info.z_stack_3 = bool(info.capabilities & CAP_APP_CNF)
        step = "network"
        net = await prepare_network(client, cfg, info.z_stack_3, keeper) if keeper else None
        step = "network_start"
        up = client.expect("ZDO_STATE_CHANGE_IND", lambda f: f["state"] == STATE_COORDINATOR)
        if info.z_stack_3:
            done = client.expect("APP_CNF_BDB_COMMISSIONING_NOTIFICATION")
            await client.request(
                "APP_CNF_BDB_START_COMMISSIONING",
                mode=BDB_MODE_NETWORK_FORMATION,
                timeout=cfg.sreq_timeout_s,
            )
            await client.wait(done, cfg.startup_timeout_s)
            up.future.cancel()
        else:
            rsp = await client.request(
                "ZDO_STARTUP_FROM_APP", start_delay=100, timeout=cfg.sreq_timeout_s
            )
            if rsp["state"] == 0:  # restored an existing network: may already be up
                with contextlib.suppress(ZnpTimeout):
                    await client.wait(up, 1.0)
            else:
                await client.wait(up, cfg.startup_timeout_s)
        step = "device_info"
        dev = await client.request("UTIL_GET_DEVICE_INFO", timeout=cfg.sreq_timeout_s)
        info.ieee_addr = dev.get("ieee_addr")
        step = "af_register"
        rsp = await client.request(
            "AF_REGISTER",
            endpoint=ZIGLOC_ENDPOINT,
            profile_id=ZIGLOC_PROFILE_ID,
            device_id=ZIGLOC_DEVICE_ID,
            device_version=1,
            latency_req=0,
            input_clusters=[ZIGLOC_CLUSTER_ID],
            output_clusters=[ZIGLOC_CLUSTER_ID],
            timeout=cfg.sreq_timeout_s,
        )
        if rsp["status"] not in (0, AF_ALREADY_REGISTERED):
            raise SessionError(f"af_register: status 0x{rsp['status']:02x}")
        step = "msg_cb_register"
        await client.request("ZDO_MSG_CB_REGISTER", cluster_id=0xFFFF, timeout=cfg.sreq_timeout_s)
        if keeper is not None and net is not None:
            step = "network_check"
            info.network = await confirm_network(client, net, keeper)
    except (ZnpTimeout, ZnpRpcError, NvError) as exc:
        raise SessionError(f"startup step {step}: {exc}") from None
