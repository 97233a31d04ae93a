"""``zigloc doctor --device PATH``: probe a port and say what was found and what to fix."""

from __future__ import annotations

import asyncio
import os
import stat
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


def run_doctor(
    device: str, baudrate: int = 115200, rtscts: bool = False, timeout: float = 10.0
) -> dict[str, Any]:
    """Probe ``device``; the report has ``ok`` true, or a ``problem`` and its ``fix``."""
    return asyncio.run(_probe(device, baudrate, rtscts, timeout))
