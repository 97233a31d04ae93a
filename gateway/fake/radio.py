"""A CC2530 running Z-Stack Home 1.2 (or 3.x) as the host sees it over UART, sans-I/O.

``FakeRadio.receive(data)`` takes host bytes and returns ``[(delay_s, bytes), ...]`` to write
back; ``incoming(...)`` builds the AF_INCOMING_MSG a robot's packet becomes. Every frame it
reads or writes comes from the command table in ``protocol/``.

Modelled: the NV memory (``gateway.fake.zstack``: the items a backup reads and writes, Home
1.2 and 3.x, with Z-Stack's reset and formation behaviour), permit-join, leave requests, energy
scans and LQI tables (the nodes themselves live in ``gateway.fake.nodes``), the serial
bootloader that waits for the 0xEF skip byte (then boots, sending SYS_RESET_IND),
SYS_PING/VERSION/RESET_REQ, ZDO_STARTUP_FROM_APP with the state-change callbacks 8 then 9,
BDB commissioning on 3.x, AF_REGISTER (0xB8 for a duplicate endpoint), AF_DATA_REQUEST with
SRSP then AF_DATA_CONFIRM, UTIL_GET_DEVICE_INFO, ZDO_MGMT_LQI,
and the RPC error SRSP for any SREQ it does not know. Bad-FCS frames are dropped silently;
AREQs it does not know vanish (as MT_UART does).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from gateway.fake.nv_commands import NvCommands
from gateway.fake.zstack import NetworkView, ZStackNv
from protocol.commands import LAYOUTS, CommandType, decode_fields
from protocol.frame import Frame, FrameParser
from protocol.nv import channels_of
from protocol.wire import PayloadError
from protocol.znp import request, response, rpc_error

SKIP_BOOTLOADER = 0xEF
IEEE = "00:12:4b:00:1c:a1:b2:c3"
BDB_FORMATION_FAILURE = 0x08  # what BDB answers when the network already exists (resumed)
ZDO_NOT_SUPPORTED = 0x84
BOOT_DELAY_S = 0.05  # app start after the skip byte or a reset
STATE_DELAYS_S = (0.02, 0.05)  # STATE 8 (starting) then 9 (coordinator up)
CONFIRM_DELAY_S = 0.005
Z_STACK_HOME = 0
Z_STACK_3 = 1


Out = list[tuple[float, bytes]]


@dataclass
class FaultState:
    frozen: bool = False  # stops answering anything
    buffer_full: int = 0  # next N AF_DATA_REQUESTs answer 0x11 BUFFER_FULL
    mac_failures: int = 0  # next N confirms report 0xE9 MAC_NO_ACK


class Air(Protocol):
    """The nodes around the coordinator (``gateway.fake.nodes.Nodes``)."""

    def network_up(self, net: NetworkView) -> list[bytes]: ...
    def leave(self, nwk: int, ieee: str, rejoin: bool) -> list[bytes]: ...
    def lqi_table(self, dst: int) -> list[dict[str, Any]] | None: ...


@dataclass
class FakeRadio(NvCommands):
    product: int = Z_STACK_HOME
    bootloader: bool = False  # waits for 0xEF before the app runs
    version: tuple[int, int, int, int, int] = (2, 0, 2, 6, 3)
    nv: ZStackNv | None = None  # None: a factory-fresh chip
    endpoints: dict[int, dict[str, Any]] = field(default_factory=dict)
    state: int = 0
    in_app: bool = True
    faults: FaultState = field(default_factory=FaultState)
    counters: dict[str, int] = field(default_factory=dict)
    energies: dict[int, int] = field(default_factory=dict)  # channel -> ED value (0-255)
    clock: Callable[[], float] = time.monotonic
    air: Air | None = None
    permit_until: float = 0.0  # clock time joining closes
    network: NetworkView | None = None  # while the network is up

    def __post_init__(self) -> None:
        self.in_app = not self.bootloader
        self.parser = FrameParser()
        if self.nv is None:
            self.nv = ZStackNv.blank(self.product != Z_STACK_HOME, IEEE)

    @property
    def permit_open(self) -> bool:
        return self.network_up and self.clock() < self.permit_until

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    @property
    def network_up(self) -> bool:
        return self.state == 9

    # --- host -> device ------------------------------------------------------------------
    def receive(self, data: bytes) -> Out:
        if self.faults.frozen:
            self._count("ignored_frozen")
            return []
        if not self.in_app:
            if SKIP_BOOTLOADER in data:
                self.in_app = True
                self._count("bootloader_skipped")
                return [(BOOT_DELAY_S, self._reset_ind(reason=0))]
            return []
        out: Out = []
        for frame in self.parser.feed(data):
            out += self._handle(frame)
        return out

    def _handle(self, frame: Frame) -> Out:
        layout = LAYOUTS.get((frame.cmd0, frame.cmd1))
        is_sreq = frame.type == CommandType.SREQ
        if layout is None or layout.is_response:
            self._count("unknown")
            if is_sreq:
                sub_ok = any(k[0] == frame.cmd0 for k in LAYOUTS)
                return [(0.0, rpc_error(2 if sub_ok else 1, frame.cmd0, frame.cmd1).to_bytes())]
            return []
        try:
            fields = decode_fields(layout.fields, frame.payload, layout.optional_tail)
        except PayloadError:
            self._count("bad_param")
            return [(0.0, rpc_error(3, frame.cmd0, frame.cmd1).to_bytes())] if is_sreq else []
        name = layout.command.full_name
        self._count(name)
        handler = getattr(self, "_on_" + name.lower(), None)
        if handler is None:
            return [(0.0, rpc_error(2, frame.cmd0, frame.cmd1).to_bytes())] if is_sreq else []
        return handler(fields)

    def _srsp(self, name: str, **fields: Any) -> tuple[float, bytes]:
        return (0.0, response(name, **fields).to_bytes())

    def _areq(self, delay: float, name: str, **fields: Any) -> tuple[float, bytes]:
        return (delay, request(name, **fields).to_bytes())

    def _reset_ind(self, reason: int) -> bytes:
        t, p, ma, mi, mt = self.version
        self.state = 0
        self.network = None
        self.permit_until = 0.0
        self.endpoints.clear()
        self.nv.on_reset()
        return request(
            "SYS_RESET_IND",
            reason=reason,
            transport_rev=t,
            product_id=p,
            major_rel=ma,
            minor_rel=mi,
            maint_rel=mt,
        ).to_bytes()

    def reset(self, reason: int = 1) -> Out:
        """A coordinator reset (watchdog, brown-out, or the host's SYS_RESET_REQ)."""
        self._count("resets")
        return [(BOOT_DELAY_S, self._reset_ind(reason))]

    def _on_sys_ping(self, f: dict[str, Any]) -> Out:
        caps = 0x0059 | 0x0020 | 0x0100 | (0x0400 if self.product != Z_STACK_HOME else 0)
        return [self._srsp("SYS_PING", capabilities=caps)]

    def _on_sys_version(self, f: dict[str, Any]) -> Out:
        t, _, ma, mi, mt = self.version
        return [
            self._srsp(
                "SYS_VERSION",
                transport_rev=t,
                product_id=self.product,
                major_rel=ma,
                minor_rel=mi,
                maint_rel=mt,
                code_revision=20190608,
                bootloader_build_type=0,
                bootloader_revision=0xFFFFFFFF,
            )
        ]

    def _on_sys_reset_req(self, f: dict[str, Any]) -> Out:
        return self.reset(reason=2 if f["type"] == 0 else 1)

    def _bring_up(self) -> tuple[bool, Out]:
        """Resume or form the network from NV; (formed_new, frames the nodes send)."""
        new = self.nv.start(self.energies)
        self.state = 9
        self.network = self.nv.network()
        self._count("formed" if new else "resumed")
        out: Out = []
        if self.air is not None and self.network is not None:
            out = [(STATE_DELAYS_S[1] + 0.01, b) for b in self.air.network_up(self.network)]
        return new, out

    def _on_zdo_startup_from_app(self, f: dict[str, Any]) -> Out:
        if self.state == 9:
            return [self._srsp("ZDO_STARTUP_FROM_APP", state=0)]
        d = f["start_delay"] / 1000.0
        new, nodes = self._bring_up()
        return [
            self._srsp("ZDO_STARTUP_FROM_APP", state=1 if new else 0),
            self._areq(d + STATE_DELAYS_S[0], "ZDO_STATE_CHANGE_IND", state=8),
            self._areq(d + STATE_DELAYS_S[1], "ZDO_STATE_CHANGE_IND", state=9),
            *[(d + t, b) for t, b in nodes],
        ]

    def _on_app_cnf_bdb_start_commissioning(self, f: dict[str, Any]) -> Out:
        if self.product == Z_STACK_HOME:
            return [(0.0, rpc_error(1, 0x2F, 0x05).to_bytes())]
        new, nodes = self._bring_up()
        return [
            self._srsp("APP_CNF_BDB_START_COMMISSIONING", status=0),
            self._areq(STATE_DELAYS_S[0], "ZDO_STATE_CHANGE_IND", state=9),
            self._areq(
                STATE_DELAYS_S[1],
                "APP_CNF_BDB_COMMISSIONING_NOTIFICATION",
                status=0 if new else BDB_FORMATION_FAILURE,
                mode=f["mode"],
                remaining_modes=0,
            ),
            *nodes,
        ]

    def _on_app_cnf_bdb_set_channel(self, f: dict[str, Any]) -> Out:
        if self.product == Z_STACK_HOME:
            return [(0.0, rpc_error(1, 0x2F, 0x08).to_bytes())]
        if f["is_primary"]:
            self.nv.bdb_primary = f["channel"]
        return [self._srsp("APP_CNF_BDB_SET_CHANNEL", status=0)]

    def _on_zdo_mgmt_permit_join_req(self, f: dict[str, Any]) -> Out:
        if not self.network_up:
            return [self._srsp("ZDO_MGMT_PERMIT_JOIN_REQ", status=0xC2)]  # NWK_INVALID_REQUEST
        self.permit_until = self.clock() + f["duration"] if f["duration"] else 0.0
        self._count("permit_join_open" if f["duration"] else "permit_join_closed")
        self.nv.count_frame()  # the broadcast
        return [
            self._srsp("ZDO_MGMT_PERMIT_JOIN_REQ", status=0),
            self._areq(0.005, "ZDO_MGMT_PERMIT_JOIN_RSP", src_addr=0, status=0),
            self._areq(0.006, "ZDO_PERMIT_JOIN_IND", duration=f["duration"]),
        ]

    def _on_zdo_mgmt_leave_req(self, f: dict[str, Any]) -> Out:
        out = [self._srsp("ZDO_MGMT_LEAVE_REQ", status=0)]
        if self.air is None or not self.network_up:
            return out
        self.nv.count_frame()
        frames = self.air.leave(
            f["dst_addr"], f["device_addr"], bool(f["remove_children_rejoin"] & 1)
        )
        status = 0 if frames else ZDO_NOT_SUPPORTED
        out.append(self._areq(0.01, "ZDO_MGMT_LEAVE_RSP", src_addr=f["dst_addr"], status=status))
        out += [(0.012, b) for b in frames]
        return out

    def _on_zdo_mgmt_nwk_update_req(self, f: dict[str, Any]) -> Out:
        out = [self._srsp("ZDO_MGMT_NWK_UPDATE_REQ", status=0)]
        if f["scan_duration"] > 5:
            return out  # channel change / manager update: not modelled
        chans = channels_of(f["channels"])
        scan_s = len(chans) * ((1 << f["scan_duration"]) + 1) * 0.01536 * max(1, f["scan_count"])
        self._count("energy_scans")
        return [
            *out,
            self._areq(
                min(scan_s, 0.5),
                "ZDO_MGMT_NWK_UPDATE_NOTIFY",
                src_addr=0,
                status=0,
                scanned_channels=f["channels"],
                total_transmissions=0,
                transmission_failures=0,
                energy_values=[self.energies.get(c, 0) for c in chans],
            ),
        ]

    def _on_af_register(self, f: dict[str, Any]) -> Out:
        if f["endpoint"] in self.endpoints:
            return [self._srsp("AF_REGISTER", status=0xB8)]
        self.endpoints[f["endpoint"]] = f
        return [self._srsp("AF_REGISTER", status=0)]

    def _on_af_data_request(self, f: dict[str, Any]) -> Out:
        if self.faults.buffer_full > 0:
            self.faults.buffer_full -= 1
            return [self._srsp("AF_DATA_REQUEST", status=0x11)]
        status = 0
        if self.faults.mac_failures > 0:
            self.faults.mac_failures -= 1
            status = 0xE9
        return [
            self._srsp("AF_DATA_REQUEST", status=0),
            self._areq(
                CONFIRM_DELAY_S,
                "AF_DATA_CONFIRM",
                status=status,
                endpoint=f["src_endpoint"],
                trans_id=f["trans_id"],
            ),
        ]

    def _on_zdo_msg_cb_register(self, f: dict[str, Any]) -> Out:
        return [self._srsp("ZDO_MSG_CB_REGISTER", status=0)]

    def _on_util_get_device_info(self, f: dict[str, Any]) -> Out:
        net = self.nv.network()
        return [
            self._srsp(
                "UTIL_GET_DEVICE_INFO",
                status=0,
                ieee_addr=net.coordinator_ieee if net else self.nv.hw_ieee,
                short_addr=0 if self.network_up else 0xFFFE,
                device_type=7,
                device_state=self.state,
                assoc_devices=[],
            )
        ]

    def _on_util_assoc_find_device(self, f: dict[str, Any]) -> Out:
        size = 28 if self.product == Z_STACK_HOME else 36  # packed vs aligned struct
        return [self._srsp("UTIL_ASSOC_FIND_DEVICE", device=b"\xff\xff" + bytes(size - 2))]

    def _on_zdo_mgmt_lqi_req(self, f: dict[str, Any]) -> Out:
        table = self.air.lqi_table(f["dst_addr"]) if self.air and self.network_up else []
        out = [self._srsp("ZDO_MGMT_LQI_REQ", status=0)]
        if table is None:  # no such node, or an end device: it never answers
            return out
        start = f["start_index"]
        page = table[start : start + 3]  # 3 records fit one frame (Z-Stack pages the same)
        return [
            *out,
            self._areq(
                0.01,
                "ZDO_MGMT_LQI_RSP",
                src_addr=f["dst_addr"],
                status=0,
                neighbor_table_entries=len(table),
                start_index=start,
                neighbor_table_list=page,
            ),
        ]

    # --- device -> host ------------------------------------------------------------------
    def incoming(
        self,
        src_addr: int,
        lqi: int,
        payload: bytes,
        timestamp: int,
        seq: int,
        endpoint: int,
        cluster: int,
        mac_src: int | None = None,
    ) -> bytes | None:
        """AF_INCOMING_MSG for a robot packet, or None if nothing would reach the host."""
        if self.faults.frozen or not self.in_app or endpoint not in self.endpoints:
            return None
        return request(
            "AF_INCOMING_MSG",
            group_id=0,
            cluster_id=cluster,
            src_addr=src_addr,
            src_endpoint=endpoint,
            dst_endpoint=endpoint,
            was_broadcast=0,
            link_quality=lqi,
            security_use=0,
            timestamp=timestamp & 0xFFFFFFFF,
            trans_seq_number=seq & 0xFF,
            data=payload,
            mac_src_addr=src_addr if mac_src is None else mac_src,
            radius=0x1D,
        ).to_bytes()

    def announce(self, nwk: int, ieee: str) -> bytes | None:
        if not self.network_up or self.faults.frozen:
            return None
        return request(
            "ZDO_END_DEVICE_ANNCE_IND",
            src_addr=nwk,
            nwk_addr=nwk,
            ieee_addr=ieee,
            capabilities=0x8E,
        ).to_bytes()
