"""The ZNP command table: every MT command zigloc speaks, declared once.

Each :class:`CommandDef` names its subsystem, command id, type (SREQ or AREQ) and the ordered,
typed fields of its request and (for SREQs) its SRSP, in TI's Monitor and Test API names
converted to snake_case. Encoding, decoding, logging names, the daemon's request matching and the
fake coordinator all read :data:`COMMANDS` and the lookup dicts built from it.

Firmware beats the document: AF_INCOMING_MSG carries a 2-byte ``mac_src_addr`` and a ``radius``
trailer (LEN = 20 + N); ZDO_STARTUP_FROM_APP's ``start_delay`` is 2 bytes.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field
from typing import Any

from protocol.wire import (
    EUI64,
    U8,
    U16,
    U32,
    Choice,
    CountedList,
    LenBytes,
    PayloadError,
    RestBytes,
    Struct,
    UInt,
)


class CommandType(enum.IntEnum):
    """CMD0 bits 7-5."""

    POLL = 0
    SREQ = 1
    AREQ = 2
    SRSP = 3


class Subsystem(enum.IntEnum):
    """CMD0 bits 4-0."""

    RPC_ERROR = 0x00
    SYS = 0x01
    MAC = 0x02
    NWK = 0x03
    AF = 0x04
    ZDO = 0x05
    SAPI = 0x06
    UTIL = 0x07
    DEBUG = 0x08
    APP = 0x09
    ZNP = 0x0B
    UBL = 0x0D
    APP_CNF = 0x0F
    GP = 0x15


Fields = tuple[tuple[str, Any], ...]


@dataclass(frozen=True, slots=True)
class CommandDef:
    """One MT command. ``request`` is the SREQ/AREQ payload, ``response`` the SRSP payload.

    ``optional_tail`` counts trailing response/request fields that firmware may omit
    (e.g. SYS_VERSION's CodeRevision on images built without revision information).
    """

    subsystem: Subsystem
    name: str
    cmd_id: int
    type: CommandType
    request: Fields = ()
    response: Fields = ()
    optional_tail: int = 0
    doc: str = ""
    full_name: str = field(init=False, default="")

    def __post_init__(self) -> None:
        object.__setattr__(self, "full_name", f"{self.subsystem.name}_{self.name}")

    @property
    def cmd0(self) -> int:
        return (int(self.type) << 5) | int(self.subsystem)

    @property
    def srsp_cmd0(self) -> int:
        return (int(CommandType.SRSP) << 5) | int(self.subsystem)


S, A = CommandType.SREQ, CommandType.AREQ
SYS, AF, ZDO, UTIL, APP_CNF = (
    Subsystem.SYS,
    Subsystem.AF,
    Subsystem.ZDO,
    Subsystem.UTIL,
    Subsystem.APP_CNF,
)
STATUS: Fields = (("status", U8),)
VERSION_FIELDS: Fields = (
    ("transport_rev", U8),
    ("product_id", U8),
    ("major_rel", U8),
    ("minor_rel", U8),
    ("maint_rel", U8),
)
U16_LIST = CountedList(U16, "uint16_list")
ADDR_MODE = Choice((0x01, 0x02, 0x03, 0x0F), "addr_mode")  # group, NWK, IEEE, broadcast
BOOL = Choice((0, 1), "bool")
LEAVE_OPTIONS = Choice((0, 1, 2, 3), "leave_options")  # bit 0 rejoin, bit 1 remove children
NEIGHBOR = Struct(
    (
        ("extended_pan_id", EUI64),
        ("extended_address", EUI64),
        ("network_address", U16),
        ("device_type_rx_relation", U8),
        ("permit_joining", U8),
        ("depth", U8),
        ("lqi", U8),
    ),
    "neighbor",
)

COMMANDS: tuple[CommandDef, ...] = (
    CommandDef(SYS, "RESET_REQ", 0x00, A, (("type", U8),), doc="0 hard, 1 soft (use soft)"),
    CommandDef(SYS, "PING", 0x01, S, (), (("capabilities", U16),)),
    CommandDef(
        SYS,
        "VERSION",
        0x02,
        S,
        (),
        (
            *VERSION_FIELDS,
            ("code_revision", U32),
            ("bootloader_build_type", U8),
            ("bootloader_revision", U32),
        ),
        optional_tail=3,
    ),
    CommandDef(
        SYS,
        "OSAL_NV_READ",
        0x08,
        S,
        (("id", U16), ("offset", U8)),
        (("status", U8), ("value", LenBytes())),
    ),
    CommandDef(
        SYS, "OSAL_NV_WRITE", 0x09, S, (("id", U16), ("offset", U8), ("value", LenBytes())), STATUS
    ),
    CommandDef(
        SYS,
        "OSAL_NV_ITEM_INIT",
        0x07,
        S,
        (("id", U16), ("item_len", U16), ("value", LenBytes())),
        STATUS,
        doc="status 0x09 (NV_ITEM_UNINIT) = created, 0 = already there",
    ),
    CommandDef(SYS, "OSAL_NV_DELETE", 0x12, S, (("id", U16), ("item_len", U16)), STATUS),
    CommandDef(SYS, "OSAL_NV_LENGTH", 0x13, S, (("id", U16),), (("item_len", U16),)),
    CommandDef(
        SYS,
        "OSAL_NV_READ_EXT",
        0x1C,
        S,
        (("id", U16), ("offset", U16)),
        (("status", U8), ("value", LenBytes())),
    ),
    CommandDef(
        SYS,
        "OSAL_NV_WRITE_EXT",
        0x1D,
        S,
        (("id", U16), ("offset", U16), ("value", LenBytes(2, "long_bytes"))),
        STATUS,
    ),
    CommandDef(
        SYS,
        "NV_CREATE",
        0x30,
        S,
        (("sys_id", U8), ("item_id", U16), ("sub_id", U16), ("length", U32)),
        STATUS,
        doc="Z-Stack 3.x extended NV (item tables with sub ids)",
    ),
    CommandDef(
        SYS, "NV_DELETE", 0x31, S, (("sys_id", U8), ("item_id", U16), ("sub_id", U16)), STATUS
    ),
    CommandDef(
        SYS,
        "NV_LENGTH",
        0x32,
        S,
        (("sys_id", U8), ("item_id", U16), ("sub_id", U16)),
        (("length", U32),),
    ),
    CommandDef(
        SYS,
        "NV_READ",
        0x33,
        S,
        (("sys_id", U8), ("item_id", U16), ("sub_id", U16), ("offset", U16), ("length", U8)),
        (("status", U8), ("value", LenBytes())),
    ),
    CommandDef(
        SYS,
        "NV_WRITE",
        0x34,
        S,
        (("sys_id", U8), ("item_id", U16), ("sub_id", U16), ("offset", U16), ("value", LenBytes())),
        STATUS,
    ),
    CommandDef(SYS, "RESET_IND", 0x80, A, (("reason", U8), *VERSION_FIELDS)),
    CommandDef(
        AF,
        "REGISTER",
        0x00,
        S,
        (
            ("endpoint", U8),
            ("profile_id", U16),
            ("device_id", U16),
            ("device_version", U8),
            ("latency_req", U8),
            ("input_clusters", U16_LIST),
            ("output_clusters", U16_LIST),
        ),
        STATUS,
    ),
    CommandDef(
        AF,
        "DATA_REQUEST",
        0x01,
        S,
        (
            ("dst_addr", U16),
            ("dst_endpoint", U8),
            ("src_endpoint", U8),
            ("cluster_id", U16),
            ("trans_id", U8),
            ("options", U8),
            ("radius", U8),
            ("data", LenBytes()),
        ),
        STATUS,
    ),
    CommandDef(AF, "DATA_CONFIRM", 0x80, A, (("status", U8), ("endpoint", U8), ("trans_id", U8))),
    CommandDef(
        AF,
        "INCOMING_MSG",
        0x81,
        A,
        (
            ("group_id", U16),
            ("cluster_id", U16),
            ("src_addr", U16),
            ("src_endpoint", U8),
            ("dst_endpoint", U8),
            ("was_broadcast", U8),
            ("link_quality", U8),
            ("security_use", U8),
            ("timestamp", U32),
            ("trans_seq_number", U8),
            ("data", LenBytes()),
            ("mac_src_addr", U16),
            ("radius", U8),
        ),
        doc="timestamp: radio clock, 1 unit = 320 us, wraps",
    ),
    CommandDef(ZDO, "MGMT_LQI_REQ", 0x31, S, (("dst_addr", U16), ("start_index", U8)), STATUS),
    CommandDef(
        ZDO,
        "MGMT_LEAVE_REQ",
        0x34,
        S,
        (("dst_addr", U16), ("device_addr", EUI64), ("remove_children_rejoin", LEAVE_OPTIONS)),
        STATUS,
        doc="remove_children_rejoin: bit 0 rejoin, bit 1 remove children",
    ),
    CommandDef(
        ZDO,
        "MGMT_PERMIT_JOIN_REQ",
        0x36,
        S,
        (("addr_mode", ADDR_MODE), ("dst_addr", U16), ("duration", U8), ("tc_significance", U8)),
        STATUS,
        doc="addr_mode 0x02 NWK, 0x0F broadcast (dst 0xFFFC); duration s, 0 closes",
    ),
    CommandDef(
        ZDO,
        "MGMT_NWK_UPDATE_REQ",
        0x37,
        S,
        (
            ("dst_addr", U16),
            ("dst_addr_mode", ADDR_MODE),
            ("channels", U32),
            ("scan_duration", U8),
            ("scan_count", U8),
            ("nwk_manager_addr", U16),
        ),
        STATUS,
        doc="scan_duration 0-5: energy scan of (2^n+1) x 15.36 ms a channel; 0xFE: change channel",
    ),
    CommandDef(ZDO, "MSG_CB_REGISTER", 0x3E, S, (("cluster_id", U16),), STATUS),
    CommandDef(ZDO, "STARTUP_FROM_APP", 0x40, S, (("start_delay", U16),), (("state", U8),)),
    CommandDef(
        ZDO,
        "MGMT_LQI_RSP",
        0xB1,
        A,
        (
            ("src_addr", U16),
            ("status", U8),
            ("neighbor_table_entries", U8),
            ("start_index", U8),
            ("neighbor_table_list", CountedList(NEIGHBOR, "neighbors")),
        ),
        optional_tail=3,
    ),
    CommandDef(ZDO, "MGMT_LEAVE_RSP", 0xB4, A, (("src_addr", U16), ("status", U8))),
    CommandDef(ZDO, "MGMT_PERMIT_JOIN_RSP", 0xB6, A, (("src_addr", U16), ("status", U8))),
    CommandDef(
        ZDO,
        "MGMT_NWK_UPDATE_NOTIFY",
        0xB8,
        A,
        (
            ("src_addr", U16),
            ("status", U8),
            ("scanned_channels", U32),
            ("total_transmissions", U16),
            ("transmission_failures", U16),
            ("energy_values", CountedList(U8, "energies", max_items=16)),
        ),
        doc="energy_values: one ED value a scanned channel, lowest channel first (higher = busier)",
    ),
    CommandDef(ZDO, "STATE_CHANGE_IND", 0xC0, A, (("state", U8),)),
    CommandDef(
        ZDO,
        "END_DEVICE_ANNCE_IND",
        0xC1,
        A,
        (("src_addr", U16), ("nwk_addr", U16), ("ieee_addr", EUI64), ("capabilities", U8)),
    ),
    CommandDef(
        ZDO,
        "LEAVE_IND",
        0xC9,
        A,
        (
            ("src_addr", U16),
            ("ext_addr", EUI64),
            ("request", U8),
            ("remove", U8),
            ("rejoin", U8),
        ),
    ),
    CommandDef(
        ZDO,
        "TC_DEV_IND",
        0xCA,
        A,
        (("src_nwk_addr", U16), ("src_ieee_addr", EUI64), ("parent_nwk_addr", U16)),
    ),
    CommandDef(ZDO, "PERMIT_JOIN_IND", 0xCB, A, (("duration", U8),)),
    CommandDef(
        UTIL,
        "GET_DEVICE_INFO",
        0x00,
        S,
        (),
        (
            ("status", U8),
            ("ieee_addr", EUI64),
            ("short_addr", U16),
            ("device_type", U8),
            ("device_state", U8),
            ("assoc_devices", U16_LIST),
        ),
    ),
    CommandDef(
        UTIL,
        "ASSOC_FIND_DEVICE",
        0x49,
        S,
        (("index", U8),),
        (("device", RestBytes()),),
        doc="raw associated_devices_t: 28 B packed (Home 1.2), 36 B aligned (3.x)",
    ),
    CommandDef(APP_CNF, "BDB_START_COMMISSIONING", 0x05, S, (("mode", U8),), STATUS),
    CommandDef(
        APP_CNF, "BDB_SET_CHANNEL", 0x08, S, (("is_primary", BOOL), ("channel", U32)), STATUS
    ),
    CommandDef(
        APP_CNF,
        "BDB_COMMISSIONING_NOTIFICATION",
        0x80,
        A,
        (("status", U8), ("mode", U8), ("remaining_modes", U8)),
    ),
)

# The RPC error SRSP (60 00): the device's answer to an SREQ it could not parse.
RPC_ERROR = CommandDef(
    Subsystem.RPC_ERROR,
    "COMMAND_NOT_RECOGNIZED",
    0x00,
    CommandType.SRSP,
    (),
    (("error_code", U8), ("req_cmd0", U8), ("req_cmd1", U8)),
    doc="error_code 1 subsystem, 2 command id, 3 parameter, 4 length",
)


# A compiled field list: runs of fixed-width integers as one ``struct.Struct`` and their names,
# any other wire type as (None, its name, the type).
Plan = tuple[tuple[struct.Struct | None, tuple[str, ...] | str, Any], ...]
_INT_CODES = {1: "B", 2: "H", 4: "I", 8: "Q"}  # little-endian unsigned, by width (bytes)


def compile_fields(fields: Fields) -> Plan:
    """``fields`` as a :data:`Plan`: consecutive unsigned integers (``UInt``, ``Choice``)
    decoded by one ``struct.unpack_from`` each, the rest by their type's ``decode``."""
    plan: list[tuple[struct.Struct | None, tuple[str, ...] | str, Any]] = []
    codes, names = "", []
    for name, t in fields:
        size = 1 if isinstance(t, Choice) else getattr(t, "size", None)
        if isinstance(t, UInt | Choice) and size in _INT_CODES:
            codes, names = codes + _INT_CODES[size], [*names, name]
            continue
        if codes:
            plan.append((struct.Struct("<" + codes), tuple(names), None))
            codes, names = "", []
        plan.append((None, name, t))
    if codes:
        plan.append((struct.Struct("<" + codes), tuple(names), None))
    return tuple(plan)


@dataclass(frozen=True, slots=True)
class Layout:
    """What a (cmd0, cmd1) header means: the command and which of its field lists applies;
    ``plan`` is that list compiled (:func:`compile_fields`)."""

    command: CommandDef
    fields: Fields
    optional_tail: int
    is_response: bool
    plan: Plan = ()

    def decode(self, payload: bytes) -> dict[str, Any]:
        """The payload's fields, as :func:`decode_fields` gives them (same values, same
        errors): a payload holding every field decodes by the plan, one that does not (an
        optional tail left out, too short, trailing bytes) by the field list."""
        out: dict[str, Any] = {}
        offset = 0
        try:
            for st, names, t in self.plan:
                if st is not None:
                    out.update(zip(names, st.unpack_from(payload, offset), strict=True))
                    offset += st.size
                else:
                    out[names], offset = t.decode(payload, offset)  # type: ignore[index]
        except (struct.error, PayloadError):
            offset = -1
        if offset != len(payload):
            return decode_fields(self.fields, payload, self.optional_tail)
        return out


def _build_layouts() -> dict[tuple[int, int], Layout]:
    out: dict[tuple[int, int], Layout] = {}
    for c in COMMANDS:
        key = (c.cmd0, c.cmd_id)
        if key in out:
            raise RuntimeError(f"duplicate command header {key}")
        req_tail = c.optional_tail if c.type == CommandType.AREQ else 0
        out[key] = Layout(c, c.request, req_tail, False, compile_fields(c.request))
        if c.type == CommandType.SREQ:
            out[(c.srsp_cmd0, c.cmd_id)] = Layout(
                c, c.response, c.optional_tail, True, compile_fields(c.response)
            )
    rpc = RPC_ERROR.response
    out[(RPC_ERROR.cmd0, RPC_ERROR.cmd_id)] = Layout(RPC_ERROR, rpc, 0, True, compile_fields(rpc))
    return out


LAYOUTS: dict[tuple[int, int], Layout] = _build_layouts()
BY_NAME: dict[str, CommandDef] = {c.full_name: c for c in COMMANDS}


def encode_fields(fields: Fields, values: dict[str, Any], optional_tail: int = 0) -> bytes:
    """Encode ``values`` by the field list; trailing optional fields may be absent."""
    out = bytearray()
    n_required = len(fields) - optional_tail
    for i, (name, t) in enumerate(fields):
        if name not in values:
            if i >= n_required:
                break
            raise KeyError(f"missing field {name!r}")
        out += t.encode(values[name])
    return bytes(out)


def decode_fields(fields: Fields, payload: bytes, optional_tail: int = 0) -> dict[str, Any]:
    """Decode a payload by its field list; raises PayloadError on short or trailing bytes."""
    out: dict[str, Any] = {}
    offset = 0
    n_required = len(fields) - optional_tail
    for i, (name, t) in enumerate(fields):
        if i >= n_required and offset == len(payload):
            break
        out[name], offset = t.decode(payload, offset)
    if offset != len(payload):
        raise PayloadError(f"{len(payload) - offset} trailing bytes")
    return out
