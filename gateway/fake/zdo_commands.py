"""The ZDO network-management commands of the fake coordinator: permit-join, leave requests,
energy scans (MGMT_NWK_UPDATE_REQ -> NWK_UPDATE_NOTIFY) and LQI tables, answered from its
network state and the nodes around it (``self.air``, ``gateway.fake.nodes.Nodes``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from protocol.nv import channels_of

if TYPE_CHECKING:
    from gateway.fake.radio import Air
    from gateway.fake.zstack import NetworkView, ZStackNv

ZDO_NOT_SUPPORTED = 0x84
NWK_INVALID_REQUEST = 0xC2
LQI_RECORDS_A_PAGE = 3  # what fits one ZDO_MGMT_LQI_RSP (Z-Stack pages the same)

Out = list[tuple[float, bytes]]


class ZdoNetworkCommands:
    """Mixed into ``FakeRadio``."""

    nv: ZStackNv
    air: Air | None
    network: NetworkView | None
    permit_until: float

    def _on_zdo_mgmt_permit_join_req(self, f: dict[str, Any]) -> Out:
        if not self.network_up:
            return [self._srsp("ZDO_MGMT_PERMIT_JOIN_REQ", status=NWK_INVALID_REQUEST)]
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

    def _on_zdo_mgmt_lqi_req(self, f: dict[str, Any]) -> Out:
        table = self.air.lqi_table(f["dst_addr"]) if self.air and self.network_up else []
        out = [self._srsp("ZDO_MGMT_LQI_REQ", status=0)]
        if table is None:  # no such node, or an end device: it never answers
            return out
        start = f["start_index"]
        page = table[start : start + LQI_RECORDS_A_PAGE]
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
