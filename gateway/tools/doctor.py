"""``zigloc doctor [--device PATH]``: probe a port (or every ``/dev/serial/by-id`` candidate)
and say what was found, how well it is supported, the config line to use, and what to fix.

The chip is told from what the firmware reports: Z-Stack 3.x (the APP_CNF capability) on an
ARM chip (structs aligned: UTIL_ASSOC_FIND_DEVICE answers 36 bytes) is a CC2652/CC1352 (or a
CC2538 on 3.0.x); packed structs (28 bytes) are a CC2530/CC2531. The support levels are
zigbee2mqtt's adapter page: CC2652/CC1352 with Z-Stack 3.x recommended; CC253x works, not
recommended (about 20 devices: 16-20 direct children in Koenkk's builds).
"""

from __future__ import annotations

import asyncio
import os
import stat
from pathlib import Path
from typing import Any

import serial

from gateway.config import RadioConfig
from gateway.radio.ports import open_port, parse_device
from gateway.radio.znp_client import ZnpClient, ZnpRpcError, ZnpTimeout
from gateway.radio.znp_session import probe
from protocol.at import AtLineParser, AtOk


async def _probe(device: str, baudrate: int, rtscts: bool, timeout: float) -> dict[str, Any]:
    report: dict[str, Any] = {"device": device}
    try:
        spec = parse_device(device)
    except ValueError as exc:
        report["problem"] = str(exc)
        report["fix"] = "a device is a path (/dev/ttyUSB0) or socket://host:port"
        return report
    if spec.is_serial:
        if not os.path.exists(device):
            report["problem"] = "no such device"
            report["fix"] = (
                "check the path (ls /dev/serial/by-id/), the cable, and the udev "
                "rule in systemd/99-zigloc-coordinator.rules"
            )
            return report
        st = os.stat(device)
        report["mode"] = oct(stat.S_IMODE(st.st_mode))
        if not os.access(device, os.R_OK | os.W_OK):
            report["problem"] = "permission denied"
            report["fix"] = "add the user to the dialout group (the unit file does)"
            return report
    frames: list[str] = []
    raw = bytearray()

    def on_areq(frame: Any, dec: Any) -> None:
        frames.append(frame.name)

    try:
        transport, client = await open_port(
            spec, lambda: ZnpClient(on_areq, on_bytes=raw.extend), baudrate=baudrate, rtscts=rtscts
        )
    except (OSError, serial.SerialException, ValueError) as exc:
        report["problem"] = f"cannot open: {exc}"
        report["fix"] = (
            "another program holds the port (ModemManager? a second zigloc?): "
            'stop it, or set ENV{ID_MM_DEVICE_IGNORE}="1" in udev'
        )
        return report
    try:
        info = await probe(client, RadioConfig(probe_total_s=timeout))
        report["protocol"] = "znp"
        report["capabilities"] = f"0x{info.capabilities:04x}"
        report["bootloader_skipped"] = info.bootloader_skipped
        try:
            v = await client.request("SYS_VERSION", timeout=2.0)
            report["firmware"] = f"{v['major_rel']}.{v['minor_rel']}.{v['maint_rel']}"
            report["product"] = {0: "Z-Stack Home 1.2", 1: "Z-Stack 3.x.0", 2: "Z-Stack 3.0.x"}.get(
                v["product_id"], f"product {v['product_id']}"
            )
            dev = await client.request("UTIL_GET_DEVICE_INFO", timeout=2.0)
            report["ieee_addr"] = dev["ieee_addr"]
            report["device_state"] = dev["device_state"]
            assoc = await client.request("UTIL_ASSOC_FIND_DEVICE", index=0, timeout=2.0)
            report.update(support(v["product_id"], info.capabilities, len(assoc["device"])))
            report["config"] = f'[serial] device = "{device}"'
            report["ok"] = True
        except (ZnpTimeout, ZnpRpcError) as exc:
            report["problem"] = f"answers ping but not version: {exc}"
            report["fix"] = "reflash a ZNP coordinator image (Koenkk/Z-Stack-firmware)"
    except Exception as exc:
        report["problem"] = str(exc)
        at = AtLineParser()
        client.write_raw(b"AT\r\n")
        await asyncio.sleep(0.5)
        if any(isinstance(m, AtOk) for m in at.feed(bytes(raw))):
            report["protocol"] = "at"
            report["fix"] = 'an AT-mode firmware answered: set radio.protocol = "at"'
        else:
            report["fix"] = (
                "check baud rate (115200), rtscts (TI stock images need it), the "
                "P2.0 UART strap, and power"
            )
    finally:
        transport.close()
    report["frames_seen"] = frames[:10]
    return report


BY_ID_DIR = "/dev/serial/by-id"
BY_ID_ENV = "ZIGLOC_SERIAL_BY_ID"  # another directory to list (tests: a temp dir of symlinks)
CAP_APP_CNF = 0x0400
ALIGNED_DEVICE_BYTES = 36


def support(product_id: int, capabilities: int, assoc_bytes: int) -> dict[str, str]:
    """Chip family and support level from SYS_VERSION, SYS_PING and the struct packing."""
    aligned = assoc_bytes >= ALIGNED_DEVICE_BYTES
    z3 = bool(capabilities & CAP_APP_CNF)
    if z3 and aligned and product_id == 1:
        return {"chip": "CC2652/CC1352 (Z-Stack 3.x.0)", "support": "recommended"}
    if aligned:
        return {"chip": "CC2538 (Z-Stack 3.0.x)", "support": "works, not recommended"}
    return {
        "chip": "CC2530/CC2531 (Z-Stack Home 1.2)" if not z3 else "CC2530/CC2531 (Z-Stack 3.0.x)",
        "support": "works, not recommended: ~20 devices",
    }


def candidates(by_id: str | None = None) -> list[str]:
    """The ``/dev/serial/by-id`` entries (stable names of USB serial adapters), sorted."""
    d = Path(by_id or os.environ.get(BY_ID_ENV, BY_ID_DIR))
    if not d.is_dir():
        return []
    return sorted(str(p) for p in d.iterdir() if not p.name.startswith("."))


def run_discovery(
    by_id: str | None = None, baudrate: int = 115200, rtscts: bool = False, timeout: float = 10.0
) -> list[dict[str, Any]]:
    """Probe every by-id candidate; one report each (``ok`` for a ZNP coordinator)."""
    return [run_doctor(dev, baudrate, rtscts, timeout) for dev in candidates(by_id)]


def run_doctor(
    device: str, baudrate: int = 115200, rtscts: bool = False, timeout: float = 10.0
) -> dict[str, Any]:
    """Probe ``device``; the report has ``ok`` true, or a ``problem`` and its ``fix``."""
    return asyncio.run(_probe(device, baudrate, rtscts, timeout))
