"""The fake coordinator's NV memory, kept as Z-Stack keeps it, and what Z-Stack does with it.

``ZStackNv`` holds the OSAL items (id -> bytes) and, on Z-Stack 3.x, the extended tables
((sys id, item id, sub id) -> bytes), in the firmware's struct layouts (``protocol.nv``): packed
on Home 1.2 (a CC2530/CC2531), aligned on 3.x (a CC2652). It starts as a factory-fresh chip
(``blank``) or from an image (``from_image``, the JSON ``to_image`` writes). Z-Stack's own
behaviour on it is modelled where a host depends on it:

- at reset, STARTUP_OPTION's ClearState/ClearConfig bits wipe the network / the configuration,
  and items the firmware always has are re-created with their defaults;
- at start-up (ZDO_STARTUP_FROM_APP, BDB formation) a formed network (NIB channel != 0, key
  loaded, and on 3.x BDBNODEISONANETWORK = 1) is resumed; otherwise one is formed from the
  configuration items: PANID (0xFFFF = random), APS_USE_EXT_PANID (zero = the IEEE address),
  PRECFGKEY, and the quietest channel of CHANLIST (3.x: the BDB primary channel mask);
- the outgoing NWK frame counter lives in RAM and is written back every
  ``FRAME_COUNTER_STORE_EVERY`` frames; a resumed network continues from the stored value plus
  that interval (Z-Stack's NWK_FRAMECOUNTER_CHANGES_BEFORE_STORE), so it never reuses a counter.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import nv
from protocol.nv import ExNv, OsalNv

FRAME_COUNTER_STORE_EVERY = 1000  # NWK_FRAMECOUNTER_CHANGES_BEFORE_STORE (Z-Stack)
ADDR_MGR_ROWS = {False: 24, True: 48}  # NWK_MAX_ADDRESSES of a CC2531 1.2 / a CC2652 3.x build
TCLK_ROWS = 16
APS_KEY_ROWS = 16
SEC_MATERIAL_ROWS = 4
LINK_KEY_TABLE_ROWS = 16
DEFAULT_CHANLIST = 1 << 11  # f8wConfig.cfg DEFAULT_CHANLIST: channel 11
DEFAULT_PANID = 0xFFFF  # f8wConfig.cfg ZDAPP_CONFIG_PAN_ID: pick one at formation


@dataclass(frozen=True, slots=True)
class NetworkView:
    """The network the coordinator runs, as its NV says. Addresses MSB-first strings."""

    pan_id: int
    extended_pan_id: str
    channel: int
    key: bytes
    key_seq: int
    coordinator_ieee: str

    @property
    def identity(self) -> tuple[int, str, int, bytes]:
        """What a joined node must hold to talk on this network."""
        return (self.pan_id, self.extended_pan_id, self.channel, self.key)


@dataclass
class ZStackNv:
    z3: bool
    hw_ieee: str
    osal: dict[int, bytes] = field(default_factory=dict)
    ex: dict[tuple[int, int, int], bytes] = field(default_factory=dict)
    bdb_primary: int = 0  # BDB_SET_CHANNEL (RAM on Z-Stack: lost at reset)
    frame_counter: int = 0  # outgoing NWK frame counter, RAM
    seed: int = 0
    max_addresses: int = 0  # NWK_MAX_ADDRESSES of the build; 0: the stock build's (ADDR_MGR_ROWS)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed ^ 0x5A17)

    # --- images ----------------------------------------------------------------------------
    @classmethod
    def blank(cls, z3: bool, hw_ieee: str, seed: int = 0, max_addresses: int = 0) -> ZStackNv:
        """A factory-fresh chip: configuration defaults, no network. ``max_addresses``: the
        address manager's rows (a build for a large network), 0 for the stock build's."""
        s = cls(z3=z3, hw_ieee=hw_ieee, seed=seed, max_addresses=max_addresses)
        s._create_defaults()
        return s

    @classmethod
    def from_image(cls, path: str | Path, seed: int = 0) -> ZStackNv:
        data = json.loads(Path(path).read_text())
        s = cls(z3=bool(data["z3"]), hw_ieee=data["hw_ieee"], seed=seed)
        s.osal = {int(k, 16): bytes.fromhex(v) for k, v in data["osal"].items()}
        for k, v in data.get("ex", {}).items():
            a, b, c = (int(x, 16) for x in k.split(":"))
            s.ex[(a, b, c)] = bytes.fromhex(v)
        s._create_defaults()
        s.frame_counter = s.stored_frame_counter()
        return s

    def to_image(self) -> dict[str, Any]:
        return {
            "z3": self.z3,
            "hw_ieee": self.hw_ieee,
            "osal": {f"0x{k:04x}": v.hex() for k, v in sorted(self.osal.items())},
            "ex": {f"{a:x}:{b:x}:{c:x}": v.hex() for (a, b, c), v in sorted(self.ex.items())},
        }

    @property
    def addr_rows(self) -> int:
        """Rows of the address manager (devices the coordinator can know)."""
        return self.max_addresses or ADDR_MGR_ROWS[self.z3]

    @property
    def aligned(self) -> bool:
        return self.z3

    def _create_defaults(self) -> None:
        """Items the firmware always has (``osal_nv_item_init`` at boot), if missing."""
        for k, v in factory_items(self.z3, self.hw_ieee, self.rng, self.addr_rows).items():
            self.osal.setdefault(int(k), v)
        for k, v in factory_tables(self.z3, self.addr_rows).items():
            self.ex.setdefault(k, v)

    def nib(self) -> dict[str, Any]:
        return nv.NIB.decode(self.osal[OsalNv.NIB], self.aligned)

    def _put_nib(self, **changes: Any) -> None:
        self.osal[OsalNv.NIB] = nv.NIB.encode({**self.nib(), **changes}, self.aligned)

    def is_formed(self) -> bool:
        try:
            nib = self.nib()
        except (KeyError, ValueError):
            return False
        if nib["nwkLogicalChannel"] == 0 or not nib["nwkKeyLoaded"]:
            return False
        return not self.z3 or self.osal.get(OsalNv.BDBNODEISONANETWORK) == b"\x01"

    def network(self) -> NetworkView | None:
        if not self.is_formed():
            return None
        nib = self.nib()
        key = nv.NWK_KEY_DESC.decode(self.osal[OsalNv.NWK_ACTIVE_KEY_INFO], self.aligned)
        return NetworkView(
            pan_id=nib["nwkPanId"],
            extended_pan_id=nib["extendedPANID"],
            channel=nib["nwkLogicalChannel"],
            key=key["Key"],
            key_seq=key["KeySeqNum"],
            coordinator_ieee=_ieee_str(self.osal.get(OsalNv.EXTADDR, _ieee(self.hw_ieee))),
        )

    # --- reset and start-up ----------------------------------------------------------------
    def on_reset(self) -> None:
        """Apply STARTUP_OPTION as Z-Stack does at boot, then re-create missing items. The RAM
        frame counter is lost (the next start continues from NV plus the store interval)."""
        opt = self.osal.get(OsalNv.STARTUP_OPTION, b"\x00")[0]
        if opt & nv.STARTUP_CLEAR_STATE:
            defaults = factory_items(self.z3, self.hw_ieee, self.rng, self.addr_rows)
            for k in (OsalNv.NIB, OsalNv.ADDRMGR, OsalNv.NWK_ACTIVE_KEY_INFO,
                      OsalNv.NWK_ALTERN_KEY_INFO, OsalNv.NWKKEY, OsalNv.APS_LINK_KEY_TABLE,
                      OsalNv.BDBNODEISONANETWORK):  # fmt: skip
                if k in defaults:
                    self.osal[int(k)] = defaults[k]
            self.ex.update(factory_tables(self.z3, self.addr_rows))
            self.frame_counter = 0
        if opt & nv.STARTUP_CLEAR_CONFIG:
            defaults = factory_items(self.z3, self.hw_ieee, self.rng, self.addr_rows)
            for k in (OsalNv.PANID, OsalNv.CHANLIST, OsalNv.PRECFGKEY, OsalNv.PRECFGKEYS_ENABLE,
                      OsalNv.APS_USE_EXT_PANID, OsalNv.EXTENDED_PAN_ID):  # fmt: skip
                self.osal[int(k)] = defaults[k]
        self.osal[OsalNv.STARTUP_OPTION] = b"\x00"
        self.bdb_primary = 0
        self._create_defaults()

    def start(self, energies: dict[int, int]) -> bool:
        """ZDO start-up: resume the stored network (False) or form one (True)."""
        if self.is_formed():
            self.frame_counter = self.stored_frame_counter() + FRAME_COUNTER_STORE_EVERY
            self.store_frame_counter()
            return False
        self._form(energies)
        return True

    def _form(self, energies: dict[int, int]) -> None:
        o = self.osal
        pan = int.from_bytes(o[OsalNv.PANID], "little")
        if pan in (0xFFFF, 0xFFFE):
            pan = self.rng.randrange(1, 0xFFF7)
        epid_raw = o[OsalNv.APS_USE_EXT_PANID]
        epid = _ieee_str(o[OsalNv.EXTADDR]) if epid_raw == bytes(8) else _ieee_str(epid_raw)
        mask = (
            self.bdb_primary
            if self.z3 and self.bdb_primary
            else (int.from_bytes(o[OsalNv.CHANLIST], "little"))
        )
        chans = nv.channels_of(mask) or [11]
        channel = min(chans, key=lambda c: (energies.get(c, 0), c))
        key = o[OsalNv.PRECFGKEY]
        self._put_nib(
            nwkDevAddress=0,
            nwkLogicalChannel=channel,
            nwkCoordAddress=0,
            nwkPanId=pan,
            nwkState=9,
            channelList=mask,
            extendedPANID=epid,
            nwkKeyLoaded=1,
            nwkManagerAddr=0,
            nwkUpdateId=0,
            SecurityLevel=5,
        )
        desc = nv.NWK_KEY_DESC.encode({"KeySeqNum": 0, "Key": key}, self.aligned)
        o[OsalNv.NWK_ACTIVE_KEY_INFO] = desc
        o[OsalNv.NWK_ALTERN_KEY_INFO] = desc
        o[OsalNv.EXTENDED_PAN_ID] = _ieee(epid)
        self.frame_counter = 0
        if self.z3:
            o[OsalNv.BDBNODEISONANETWORK] = b"\x01"
            for i in range(SEC_MATERIAL_ROWS):
                self.ex[(nv.SYS_ID_ZSTACK, ExNv.NWK_SEC_MATERIAL_TABLE, i)] = (
                    nv.NWK_SEC_MATERIAL.encode(
                        {"ExtendedPanID": epid if i == 0 else nv.ZERO_IEEE}, self.aligned
                    )
                )
        else:
            o[OsalNv.NWKKEY] = nv.NWK_ACTIVE_KEY_ITEMS.encode(
                {"KeySeqNum": 0, "Key": key, "FrameCounter": 0}, self.aligned
            )

    # --- frame counter ---------------------------------------------------------------------
    def stored_frame_counter(self) -> int:
        if not self.z3:
            raw = self.osal.get(OsalNv.NWKKEY)
            return nv.NWK_ACTIVE_KEY_ITEMS.decode(raw, False)["FrameCounter"] if raw else 0
        epid = self.nib()["extendedPANID"] if OsalNv.NIB in self.osal else None
        fallback = 0
        for i in range(SEC_MATERIAL_ROWS):
            raw = self.ex.get((nv.SYS_ID_ZSTACK, ExNv.NWK_SEC_MATERIAL_TABLE, i))
            if not raw:
                break
            row = nv.NWK_SEC_MATERIAL.decode(raw, True)
            if row["ExtendedPanID"] == epid:
                return row["FrameCounter"]
            if row["ExtendedPanID"] == nv.EMPTY_IEEE:
                fallback = row["FrameCounter"]
        return fallback

    def store_frame_counter(self) -> None:
        if not self.is_formed():
            return
        if not self.z3:
            items = nv.NWK_ACTIVE_KEY_ITEMS.decode(self.osal[OsalNv.NWKKEY], False)
            items["FrameCounter"] = self.frame_counter
            self.osal[OsalNv.NWKKEY] = nv.NWK_ACTIVE_KEY_ITEMS.encode(items, False)
            return
        epid = self.nib()["extendedPANID"]
        for i in range(SEC_MATERIAL_ROWS):
            k = (nv.SYS_ID_ZSTACK, ExNv.NWK_SEC_MATERIAL_TABLE, i)
            row = nv.NWK_SEC_MATERIAL.decode(self.ex[k], True)
            if row["ExtendedPanID"] in (epid, nv.ZERO_IEEE, nv.EMPTY_IEEE) or i == 0:
                self.ex[k] = nv.NWK_SEC_MATERIAL.encode(
                    {"FrameCounter": self.frame_counter, "ExtendedPanID": epid}, True
                )
                return

    def count_frame(self) -> int:
        """One NWK frame sent by the coordinator; returns its frame counter."""
        self.frame_counter += 1
        if self.frame_counter % FRAME_COUNTER_STORE_EVERY == 0:
            self.store_frame_counter()
        return self.frame_counter

    # --- the address manager (joined devices) ----------------------------------------------
    def _addr_rows(self) -> list[tuple[Any, dict[str, Any]]]:
        a = self.aligned
        if self.z3:
            rows = []
            i = 0
            while (k := (nv.SYS_ID_ZSTACK, ExNv.ADDRMGR, i)) in self.ex:
                rows.append((k, nv.ADDR_MGR_ENTRY.decode(self.ex[k], a)))
                i += 1
            return rows
        table = nv.ADDR_MGR_ENTRY.decode_array(self.osal[OsalNv.ADDRMGR], a)
        return [(i, row) for i, row in enumerate(table)]

    def _put_addr_row(self, key: Any, row: dict[str, Any]) -> None:
        a = self.aligned
        enc = nv.ADDR_MGR_ENTRY.encode(row, a)
        if self.z3:
            self.ex[key] = enc
            return
        n = nv.ADDR_MGR_ENTRY.size(a)
        raw = bytearray(self.osal[OsalNv.ADDRMGR])
        raw[key * n : (key + 1) * n] = enc
        self.osal[OsalNv.ADDRMGR] = bytes(raw)

    def _addr_key(self) -> Any:
        if self.z3:
            return tuple(
                self.ex.get((nv.SYS_ID_ZSTACK, ExNv.ADDRMGR, i)) for i in range(self.addr_rows)
            )
        return self.osal.get(OsalNv.ADDRMGR)

    def devices(self) -> dict[str, int]:
        """IEEE -> NWK of every device the coordinator knows (child or keyed); every frame a
        node sends asks this, so it is cached on the table's bytes."""
        key = self._addr_key()
        cached = getattr(self, "_devices_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        out = self._read_devices()
        self._devices_cache = (key, out)
        return out

    def _read_devices(self) -> dict[str, int]:
        out = {}
        for _, row in self._addr_rows():
            if row["extAddr"] in (nv.EMPTY_IEEE, nv.ZERO_IEEE) or row["type"] in (0, 0xFF):
                continue
            if row["type"] & (nv.ADDR_ASSOC | nv.ADDR_SECURITY):
                out[row["extAddr"]] = row["nwkAddr"]
        return out

    def add_device(self, ieee: str, nwk: int) -> bool:
        """A device joined as a child; False if the table is full."""
        rows = self._addr_rows()
        for key, row in rows:
            if row["extAddr"] == ieee:
                self._put_addr_row(key, {**row, "nwkAddr": nwk, "type": row["type"] | 1})
                return True
        for key, row in rows:
            if row["extAddr"] in (nv.EMPTY_IEEE, nv.ZERO_IEEE) or row["type"] in (0, 0xFF):
                self._put_addr_row(key, {"type": nv.ADDR_ASSOC, "nwkAddr": nwk, "extAddr": ieee})
                return True
        return False

    def remove_device(self, ieee: str) -> None:
        for key, row in self._addr_rows():
            if row["extAddr"] == ieee:
                self._put_addr_row(key, nv.empty_addr_entry(self.z3))


def factory_items(
    z3: bool, hw_ieee: str, rng: random.Random, addr_rows: int = 0
) -> dict[int, bytes]:
    """The OSAL items a factory-fresh chip has, with their defaults (``addr_rows`` address
    manager rows; 0: the stock build's)."""
    a = z3
    d = {
        OsalNv.EXTADDR: _ieee(hw_ieee),
        OsalNv.STARTUP_OPTION: b"\x00",
        OsalNv.NIB: blank_nib(z3),
        OsalNv.ADDRMGR: b"".join(
            nv.ADDR_MGR_ENTRY.encode(nv.empty_addr_entry(False), a)
            for _ in range(addr_rows or ADDR_MGR_ROWS[z3])
        ),
        OsalNv.EXTENDED_PAN_ID: bytes(8),
        OsalNv.APS_USE_EXT_PANID: bytes(8),
        OsalNv.NWK_ACTIVE_KEY_INFO: bytes(17),
        OsalNv.NWK_ALTERN_KEY_INFO: bytes(17),
        OsalNv.PRECFGKEY: nv.DEFAULT_NETWORK_KEY,
        OsalNv.PRECFGKEYS_ENABLE: b"\x01",
        OsalNv.PANID: DEFAULT_PANID.to_bytes(2, "little"),
        OsalNv.CHANLIST: DEFAULT_CHANLIST.to_bytes(4, "little"),
        OsalNv.LOGICAL_TYPE: b"\x00",
        OsalNv.ZDO_DIRECT_CB: b"\x00",
    }
    if z3:
        d[OsalNv.BDBNODEISONANETWORK] = b"\x00"
        d[OsalNv.TCLK_SEED] = bytes(rng.randrange(256) for _ in range(16))
        d[OsalNv.APS_LINK_KEY_TABLE] = bytes(
            2 + LINK_KEY_TABLE_ROWS * nv.LINK_KEY_TABLE_ENTRY.size(a)
        )
    else:
        d[OsalNv.NWKKEY] = nv.NWK_ACTIVE_KEY_ITEMS.encode({}, a)
        d[OsalNv.TCLK_SEED] = nv.TC_LINK_KEY_12.encode(
            {"ExtAddr": nv.EMPTY_IEEE, "Key": nv.TC_LINK_KEY}, a
        )
    return d


def factory_tables(z3: bool, addr_rows: int = 0) -> dict[tuple[int, int, int], bytes]:
    """Z-Stack 3.x's extended tables on a fresh chip: every row unused."""
    if not z3:
        return {}
    a, one = z3, nv.SYS_ID_ZSTACK
    out: dict[tuple[int, int, int], bytes] = {}
    for i in range(addr_rows or ADDR_MGR_ROWS[True]):
        out[(one, ExNv.ADDRMGR, i)] = nv.ADDR_MGR_ENTRY.encode(nv.empty_addr_entry(True), a)
    for i in range(TCLK_ROWS):
        out[(one, ExNv.TCLK_TABLE, i)] = nv.TCLK_DEV_ENTRY.encode(
            {"keyAttributes": nv.KEY_DEFAULT}, a
        )
    for i in range(APS_KEY_ROWS):
        out[(one, ExNv.APS_KEY_DATA_TABLE, i)] = nv.APS_KEY_DATA.encode({}, a)
    for i in range(SEC_MATERIAL_ROWS):
        out[(one, ExNv.NWK_SEC_MATERIAL_TABLE, i)] = nv.NWK_SEC_MATERIAL.encode({}, a)
    return out


def blank_nib(z3: bool) -> bytes:
    """The NIB before any network: no channel, PAN 0xFFFE, no key loaded."""
    return nv.NIB.encode(
        {
            "SequenceNum": 0,
            "PassiveAckTimeout": 5,
            "MaxBroadcastRetries": 2,
            "MaxChildren": 20 if not z3 else 50,
            "MaxDepth": 15,
            "MaxRouters": 20,
            "BroadcastDeliveryTime": 30,
            "ReportConstantCost": 0,
            "RouteDiscRetries": 0,
            "SecureAllFrames": 1,
            "SecurityLevel": 5,
            "TransactionPersistenceTime": 7,
            "nwkProtocolVersion": 2,
            "RouteDiscoveryTime": 5,
            "RouteExpiryTime": 30,
            "nwkDevAddress": 0xFFFE,
            "nwkCoordAddress": 0xFFFE,
            "nwkCoordExtAddress": nv.ZERO_IEEE,
            "nwkPanId": 0xFFFE,
            "nwkState": 0,
            "channelList": DEFAULT_CHANLIST,
            "beaconOrder": 15,
            "superFrameOrder": 15,
            "scanDuration": 0,
            "nwkLinkStatusPeriod": 15,
            "nwkRouterAgeLimit": 3,
            "nwkConcentratorDiscoveryTime": 120,
            "nwkConcentratorRadius": 10,
            "nwkAllFresh": 1,
            "nwkManagerAddr": 0,
        },
        z3,
    )


# --- structs ---------------------------------------------------------------------------


def _ieee(s: str) -> bytes:
    return bytes.fromhex(s.replace(":", ""))[::-1]


def _ieee_str(raw: bytes) -> str:
    return ":".join(f"{b:02x}" for b in raw[::-1])
