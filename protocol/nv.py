"""Z-Stack's NV items that hold a network, and the C structs stored in them, sans-I/O.

Item ids are Z-Stack's (``ZComDef.h``/``nwk_globals`` of Z-Stack Home 1.2 and 3.x); the struct
layouts are the firmware's C structs as they sit in flash. A CC253x (8051) packs them; the ARM
chips (CC2538, CC26xx/CC13xx) align every u16 to 2 and u32 to 4 bytes and pad the struct to its
widest member. ``NvStruct.encode(values, aligned)`` / ``decode(data, aligned)`` handle both, so the
fake coordinator and the gateway's backup read and write the same bytes.

Byte order: integers little-endian; an IEEE address or extended PAN id is 8 bytes LSB first in
flash and ``"00:12:4b:..."`` (MSB first) in Python, as in ``protocol.wire.EUI64``; keys are 16
bytes in stored order.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from typing import Any

from protocol.wire import PayloadError


class OsalNv(enum.IntEnum):
    """OSAL NV item ids (one flat namespace on Home 1.2 and 3.0; the legacy items on 3.x)."""

    EXTADDR = 0x0001
    STARTUP_OPTION = 0x0003
    NIB = 0x0021
    ADDRMGR = 0x0023
    EXTENDED_PAN_ID = 0x002D
    NWK_ACTIVE_KEY_INFO = 0x003A
    NWK_ALTERN_KEY_INFO = 0x003B
    APS_USE_EXT_PANID = 0x0047
    APS_LINK_KEY_TABLE = 0x004C
    BDBNODEISONANETWORK = 0x0055
    ZIGPY_ZNP_MIGRATION_ID = 0x005F
    HAS_CONFIGURED_ZSTACK3 = 0x0060
    PRECFGKEY = 0x0062
    PRECFGKEYS_ENABLE = 0x0063
    NWKKEY = 0x0082
    PANID = 0x0083
    CHANLIST = 0x0084
    LOGICAL_TYPE = 0x0087
    ZDO_DIRECT_CB = 0x008F
    TCLK_SEED = 0x0101
    HAS_CONFIGURED_ZSTACK1 = 0x0F00


class ExNv(enum.IntEnum):
    """Z-Stack 3.x extended item ids (SysId 1): tables of rows addressed by sub id."""

    ADDRMGR = 0x0001
    TCLK_TABLE = 0x0004
    APS_KEY_DATA_TABLE = 0x0006
    NWK_SEC_MATERIAL_TABLE = 0x0007


SYS_ID_ZSTACK = 1
STARTUP_CLEAR_CONFIG = 0x01  # STARTUP_OPTION bits, applied at the next reset
STARTUP_CLEAR_STATE = 0x02
CONFIGURED_FLAG = 0x55  # HAS_CONFIGURED value (zigbee-shepherd, zigbee2mqtt, zigpy-znp)
ADDR_ASSOC = 0x01  # AddrMgrEntry user types: a child of the coordinator
ADDR_SECURITY = 0x02  # a device holding a link key
EMPTY_IEEE = "ff:ff:ff:ff:ff:ff:ff:ff"
ZERO_IEEE = "00:00:00:00:00:00:00:00"
# Z-Stack's default preconfigured network key (f8wConfig.cfg DEFAULT_KEY): public knowledge.
DEFAULT_NETWORK_KEY = bytes.fromhex("01030507090b0d0f00020406080a0c0d")
TC_LINK_KEY = b"ZigBeeAlliance09"  # the global trust-centre link key every Zigbee 3 device knows

_SIZES = {"u8": 1, "u16": 2, "u32": 4, "eui64": 8, "key": 16}


@dataclass(frozen=True, slots=True)
class NvStruct:
    """A C struct: ordered ``(name, kind)`` fields, ``kind`` one of u8, u16, u32, eui64, key."""

    name: str
    fields: tuple[tuple[str, str], ...]

    @functools.cache  # noqa: B019 (a few module-level structs, never freed)
    def _layout(self, aligned: bool) -> tuple[list[tuple[str, str, int]], int]:
        out, off, widest = [], 0, 1
        for fname, kind in self.fields:
            size = _SIZES[kind]
            align = size if aligned and kind in ("u16", "u32") else 1
            widest = max(widest, align)
            off += -off % align
            out.append((fname, kind, off))
            off += size
        return out, off + (-off % widest)

    def size(self, aligned: bool) -> int:
        return self._layout(aligned)[1]

    def offset(self, field: str, aligned: bool) -> int:
        return next(o for n, _, o in self._layout(aligned)[0] if n == field)

    def encode(self, values: dict[str, Any], aligned: bool) -> bytes:
        layout, size = self._layout(aligned)
        out = bytearray(size)
        for fname, kind, off in layout:
            v = values.get(fname, 0)
            if kind == "eui64":
                raw = bytes.fromhex(str(v or ZERO_IEEE).replace(":", ""))[::-1]
            elif kind == "key":
                raw = bytes(v or bytes(16))
            else:
                raw = int(v).to_bytes(_SIZES[kind], "little")
            if len(raw) != _SIZES[kind]:
                raise ValueError(f"{self.name}.{fname}: {len(raw)} bytes, not {_SIZES[kind]}")
            out[off : off + len(raw)] = raw
        return bytes(out)

    def decode(self, data: bytes, aligned: bool, trailing: bool = False) -> dict[str, Any]:
        layout, size = self._layout(aligned)
        if len(data) < size or (len(data) > size and not trailing):
            raise PayloadError(f"{self.name}: {len(data)} bytes, the struct has {size}")
        out: dict[str, Any] = {}
        for fname, kind, off in layout:
            raw = data[off : off + _SIZES[kind]]
            if kind == "eui64":
                out[fname] = ":".join(f"{b:02x}" for b in raw[::-1])
            elif kind == "key":
                out[fname] = bytes(raw)
            else:
                out[fname] = int.from_bytes(raw, "little")
        return out

    def decode_array(self, data: bytes, aligned: bool) -> list[dict[str, Any]]:
        """A C array of this struct (e.g. the 1.2 address manager table)."""
        n = self.size(aligned)
        if len(data) % n:
            raise PayloadError(f"{self.name}[]: {len(data)} bytes is not a multiple of {n}")
        return [self.decode(data[i : i + n], aligned) for i in range(0, len(data), n)]


_u8 = lambda *names: tuple((n, "u8") for n in names)  # noqa: E731

# nwkIB_t (nwk_globals.h); 110 bytes packed, 116 aligned. nwkState is a u8 enum here (its
# value fits; on ARM the compiler's padding byte after it is 0).
NIB = NvStruct(
    "NIB",
    (
        *_u8("SequenceNum", "PassiveAckTimeout", "MaxBroadcastRetries", "MaxChildren"),
        *_u8("MaxDepth", "MaxRouters", "dummyNeighborTable", "BroadcastDeliveryTime"),
        *_u8("ReportConstantCost", "RouteDiscRetries", "dummyRoutingTable", "SecureAllFrames"),
        *_u8("SecurityLevel", "SymLink", "CapabilityFlags"),
        ("TransactionPersistenceTime", "u16"),
        *_u8("nwkProtocolVersion", "RouteDiscoveryTime", "RouteExpiryTime"),
        ("nwkDevAddress", "u16"),
        ("nwkLogicalChannel", "u8"),
        ("nwkCoordAddress", "u16"),
        ("nwkCoordExtAddress", "eui64"),
        ("nwkPanId", "u16"),
        ("nwkState", "u8"),
        ("channelList", "u32"),
        *_u8("beaconOrder", "superFrameOrder", "scanDuration", "battLifeExt"),
        ("allocatedRouterAddresses", "u32"),
        ("allocatedEndDeviceAddresses", "u32"),
        ("nodeDepth", "u8"),
        ("extendedPANID", "eui64"),
        ("nwkKeyLoaded", "u8"),
        ("spare1_seq", "u8"),
        ("spare1_key", "key"),
        ("spare2_seq", "u8"),
        ("spare2_key", "key"),
        *_u8("spare3", "spare4", "nwkLinkStatusPeriod", "nwkRouterAgeLimit"),
        *_u8("nwkUseMultiCast", "nwkIsConcentrator", "nwkConcentratorDiscoveryTime"),
        *_u8("nwkConcentratorRadius", "nwkAllFresh"),
        ("nwkManagerAddr", "u16"),
        ("nwkTotalTransmissions", "u16"),
        ("nwkUpdateId", "u8"),
    ),
)
NWK_KEY_DESC = NvStruct("nwkKeyDesc", (("KeySeqNum", "u8"), ("Key", "key")))
NWK_ACTIVE_KEY_ITEMS = NvStruct(  # NWKKEY on Home 1.2: the key and the outgoing frame counter
    "nwkActiveKeyItems", (("KeySeqNum", "u8"), ("Key", "key"), ("FrameCounter", "u32"))
)
ADDR_MGR_ENTRY = NvStruct(
    "AddrMgrEntry", (("type", "u8"), ("nwkAddr", "u16"), ("extAddr", "eui64"))
)
TCLK_DEV_ENTRY = NvStruct(  # hashed trust-centre link keys (3.x)
    "APSME_TCLKDevEntry_t",
    (
        ("txFrmCntr", "u32"),
        ("rxFrmCntr", "u32"),
        ("extAddr", "eui64"),
        ("keyAttributes", "u8"),
        ("keyType", "u8"),
        ("SeedShift_IcIndex", "u8"),
    ),
)
APS_KEY_DATA = NvStruct(
    "APSME_ApsLinkKeyNVEntry_t",
    (("Key", "key"), ("TxFrameCounter", "u32"), ("RxFrameCounter", "u32")),
)
NWK_SEC_MATERIAL = NvStruct(
    "nwkSecMaterialDesc_t", (("FrameCounter", "u32"), ("ExtendedPanID", "eui64"))
)
TC_LINK_KEY_12 = NvStruct(  # TCLK_SEED's slot on Home 1.2: the global TC link key entry
    "APSME_TCLinkKey_t",
    (("ExtAddr", "eui64"), ("Key", "key"), ("TxFrameCounter", "u32"), ("RxFrameCounter", "u32")),
)
LINK_KEY_TABLE_ENTRY = NvStruct(
    "APSME_LinkKeyNVEntry",
    (("AddressManagerIndex", "u16"), ("LinkKeyNvId", "u16"), ("AuthState", "u8")),
)

KEY_VERIFIED = 2  # TCLKDevEntry keyAttributes: the device proved it holds the key
KEY_DEFAULT = 3  # an unused row


def empty_addr_entry(z_stack_3x: bool) -> dict[str, Any]:
    """An unused address manager row: type 0x00 on 1.2/3.0, 0xFF on 3.x (as firmware writes)."""
    return {"type": 0xFF if z_stack_3x else 0x00, "nwkAddr": 0xFFFF, "extAddr": EMPTY_IEEE}


def channels_of(mask: int) -> list[int]:
    """A CHANLIST / channelList bit mask (bit n = channel n) -> channel numbers 11..26."""
    return [c for c in range(11, 27) if mask >> c & 1]


def mask_of(channels: list[int] | tuple[int, ...]) -> int:
    m = 0
    for c in channels:
        if not 11 <= c <= 26:
            raise ValueError(f"channel {c} is not a 2.4 GHz Zigbee channel (11-26)")
        m |= 1 << c
    return m


def rotl(data: bytes, n: int) -> bytes:
    n %= len(data)
    return data[n:] + data[:n]


def hashed_link_key(tclk_seed: bytes, ieee: str, shift: int) -> bytes:
    """A 3.x hashed link key: the seed rotated left by ``shift``, XOR the IEEE (LSB first) twice."""
    ext = bytes.fromhex(ieee.replace(":", ""))[::-1] * 2
    return bytes(a ^ b for a, b in zip(rotl(tclk_seed, shift), ext, strict=True))
