"""The open coordinator backup format (zigpy/open-coordinator-backup, version 1), which zigpy,
zigpy-znp and zigbee2mqtt share: ``to_backup(settings)`` and ``from_backup(obj)``.

Byte order as the format's README says: IEEE addresses, extended PAN id, PAN id and NWK
addresses are big-endian hex (what Z-Stack stores little-endian, reversed); keys and the TCLK
seed are hex in stored order. ``pan_id`` and ``nwk_address`` are written zero-padded to 4 digits
and read with or without padding (zigbee-herdsman writes them unpadded). A device without
``is_child`` is a child. ``backup_schema.json`` beside this module is the JSON schema written
from that documentation.

Every way a file can be wrong (torn, not JSON, another format, a field out of range) is a
``BackupError`` whose message is one line naming the file and the field.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path
from typing import Any

from gateway.network.settings import Device, LinkKey, NetworkSettings

FORMAT = "zigpy/open-coordinator-backup"
SCHEMA_PATH = Path(__file__).with_name("backup_schema.json")


class BackupError(ValueError):
    """A backup that cannot be used; the message is one line."""


def _hex_ieee(s: str) -> str:
    return s.replace(":", "").lower()


def _colon(h: str) -> str:
    return ":".join(h[i : i + 2] for i in range(0, 16, 2)).lower()


def to_backup(
    s: NetworkSettings, source: str, stack: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The backup document of ``s``; ``stack`` goes to metadata.internal (e.g. the Z-Stack)."""
    devices = []
    for d in sorted(s.devices, key=lambda d: d.ieee):
        dev: dict[str, Any] = {
            "nwk_address": f"{d.nwk:04x}" if d.nwk is not None else None,
            "ieee_address": _hex_ieee(d.ieee),
            "is_child": d.is_child,
        }
        if d.link_key is not None:
            dev["link_key"] = {
                "key": d.link_key.key.hex(),
                "tx_counter": d.link_key.tx_counter,
                "rx_counter": d.link_key.rx_counter,
            }
        devices.append(dev)
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    out: dict[str, Any] = {
        "metadata": {
            "version": 1,
            "format": FORMAT,
            "source": source,
            "internal": {"creation_time": now, **(stack or {})},
        },
        "coordinator_ieee": _hex_ieee(s.coordinator_ieee),
        "pan_id": f"{s.pan_id:04x}",
        "extended_pan_id": _hex_ieee(s.extended_pan_id),
        "nwk_update_id": s.nwk_update_id,
        "security_level": s.security_level,
        "channel": s.channel,
        "channel_mask": sorted(s.channel_mask or (s.channel,)),
        "network_key": {
            "key": s.network_key.hex(),
            "sequence_number": s.key_seq,
            "frame_counter": s.frame_counter,
        },
        "devices": devices,
    }
    # Always present: zigpy-znp 1.1.1's restore tool fails on a backup without it.
    zstack = {"tclk_seed": s.tclk_seed.hex()} if s.tclk_seed is not None else {}
    out["stack_specific"] = {"zstack": zstack}
    return out


def _get(obj: Any, path: str, kind: type | tuple[type, ...]) -> Any:
    node = obj
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise BackupError(f"{path} is missing")
        node = node[part]
    if not isinstance(node, kind) or (kind is int and isinstance(node, bool)):
        raise BackupError(f"{path} has the wrong type ({type(node).__name__})")
    return node


def _hex(obj: Any, path: str, n_bytes: int, pad: bool = False) -> bytes:
    h = _get(obj, path, str)
    if pad:
        h = h.rjust(2 * n_bytes, "0")
    try:
        raw = bytes.fromhex(h)
    except ValueError:
        raise BackupError(f"{path} is not hex: {h[:40]!r}") from None
    if len(raw) != n_bytes:
        raise BackupError(f"{path} has {len(raw)} bytes, not {n_bytes}")
    return raw


def _int(obj: Any, path: str, lo: int, hi: int) -> int:
    v = _get(obj, path, int)
    if not lo <= v <= hi:
        raise BackupError(f"{path} = {v} is outside {lo}..{hi}")
    return v


def _device(i: int, d: Any) -> Device:
    p = f"devices[{i}]"
    if not isinstance(d, dict):
        raise BackupError(f"{p} is not an object")
    ieee = _colon(_hex({"x": d.get("ieee_address")}, "x", 8).hex()) if "ieee_address" in d else None
    if ieee is None:
        raise BackupError(f"{p}.ieee_address is missing")
    nwk_raw = d.get("nwk_address")
    nwk = None if nwk_raw is None else int.from_bytes(_hex(d, "nwk_address", 2, pad=True), "big")
    key = None
    if isinstance(d.get("link_key"), dict):
        lk = d["link_key"]
        key = LinkKey(
            _hex(lk, "key", 16),
            _int(lk, "tx_counter", 0, 0xFFFFFFFF),
            _int(lk, "rx_counter", 0, 0xFFFFFFFF),
        )
    return Device(ieee, nwk, bool(d.get("is_child", True)), key)


def from_backup(obj: Any) -> NetworkSettings:
    """Settings from a decoded backup document; ``BackupError`` (one line) if it is not one."""
    if not isinstance(obj, dict):
        raise BackupError("not an open coordinator backup (the document is not an object)")
    if _get(obj, "metadata.version", int) != 1:
        raise BackupError(f"metadata.version {obj['metadata']['version']} is not 1")
    devices_raw = _get(obj, "devices", list)
    seed = None
    zstack = (
        obj.get("stack_specific", {}).get("zstack", {})
        if isinstance(obj.get("stack_specific"), dict)
        else {}
    )
    if isinstance(zstack, dict) and "tclk_seed" in zstack:
        seed = _hex(zstack, "tclk_seed", 16)
    mask = _get(obj, "channel_mask", list)
    if not all(isinstance(c, int) and 11 <= c <= 26 for c in mask):
        raise BackupError(f"channel_mask {mask} holds a channel outside 11..26")
    pan = int.from_bytes(_hex(obj, "pan_id", 2, pad=True), "big")
    try:
        return NetworkSettings(
            pan_id=pan,
            extended_pan_id=_colon(_hex(obj, "extended_pan_id", 8).hex()),
            channel=_int(obj, "channel", 11, 26),
            channel_mask=tuple(mask),
            network_key=_hex(obj, "network_key.key", 16),
            key_seq=_int(obj, "network_key.sequence_number", 0, 255),
            frame_counter=_int(obj, "network_key.frame_counter", 0, 0xFFFFFFFF),
            nwk_update_id=_int(obj, "nwk_update_id", 0, 255),
            security_level=_int(obj, "security_level", 0, 7),
            coordinator_ieee=_colon(_hex(obj, "coordinator_ieee", 8).hex()),
            devices=tuple(_device(i, d) for i, d in enumerate(devices_raw)),
            tclk_seed=seed,
            extra={"metadata": obj.get("metadata")},
        )
    except ValueError as exc:
        if isinstance(exc, BackupError):
            raise
        raise BackupError(str(exc)) from None


def read_backup(path: str | Path) -> NetworkSettings:
    """Read and check a backup file; every failure is one ``BackupError`` line naming it."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise BackupError(f"{p}: no such file") from None
    except PermissionError:
        raise BackupError(f"{p}: permission denied") from None
    except OSError as exc:
        raise BackupError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise BackupError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    if not text.strip():
        raise BackupError(f"{p}: empty file")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        torn = exc.pos >= len(text.rstrip()) - 1
        what = "torn (it ends mid-document)" if torn else "not valid JSON"
        raise BackupError(f"{p}: {what}: {exc.msg} at line {exc.lineno}") from None
    try:
        return from_backup(obj)
    except BackupError as exc:
        raise BackupError(f"{p}: {exc}") from None


def check_restorable(
    s: NetworkSettings, z_stack_3: bool, capacity: int, source: str = "backup"
) -> None:
    """Refuse a restore that would lose devices: more devices than the coordinator's address
    table holds, or link keys (Z-Stack 3.x) onto a Home 1.2 coordinator, which stores none."""
    if len(s.devices) > capacity:
        raise BackupError(
            f"{source} holds {len(s.devices)} devices; this coordinator's table holds {capacity}"
        )
    keyed = [d for d in s.devices if d.link_key is not None]
    if keyed and not z_stack_3:
        raise BackupError(
            f"{source} holds link keys for {len(keyed)} devices (a Z-Stack 3.x coordinator); "
            "this one runs Z-Stack Home 1.2, which cannot store them (they would have to re-pair)"
        )
