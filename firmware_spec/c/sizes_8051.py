"""Sizes of the 8051 images (from SDCC's .rel and .mem files) and the codec's stack use,
measured by running ``stack.ihx`` in the s51 simulator (a C52 core: 256 bytes of internal RAM,
as on the CC2530). Prints one JSON object. Usage: python3 sizes_8051.py BUILD/8051
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path


def segments(rel: Path) -> dict[str, int]:
    out = {}
    for m in re.finditer(r"^A (CSEG|XSEG|DSEG|OSEG|CONST) size ([0-9A-F]+)", rel.read_text(), re.M):
        out[m.group(1)] = out.get(m.group(1), 0) + int(m.group(2), 16)
    return out


def image(mem: Path) -> dict[str, int]:
    text = mem.read_text()
    rom = re.search(r"ROM/EPROM/FLASH\s+\S+\s+\S+\s+(\d+)", text)
    xram = re.search(r"EXTERNAL RAM\s+\S+\s+\S+\s+(\d+)", text)
    stack = re.search(r"Stack starts at: 0x([0-9a-f]+).*with (\d+) bytes available", text)
    return {
        "code_bytes": int(rom.group(1)) if rom else 0,
        "xdata_bytes": int(xram.group(1)) if xram else 0,
        "stack_start": int(stack.group(1), 16) if stack else 0,
    }


def measured_stack(build: Path) -> dict[str, int] | None:
    s51 = shutil.which("s51")
    if s51 is None:
        return None
    mapping = (build / "stack.map").read_text()
    addr = int(re.search(r"C:\s+([0-9A-F]+)\s+_measured\b", mapping).group(1), 16)
    cmds = f"break 0x{addr:04x}\nrun\ndump xram 1 3\nquit\n"
    out = subprocess.run(
        [s51, "-t", "C52", str(build / "stack.ihx")],
        input=cmds,
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    xram: dict[int, int] = {}
    for m in re.finditer(r"^0x([0-9a-f]{4})\s+((?:[0-9a-f]{2} ?)+)", out, re.M):
        for k, b in enumerate(m.group(2).split()):
            xram[int(m.group(1), 16) + k] = int(b, 16)
    base, peak, ok = xram[1], xram[2], xram[3]
    return {"stack_bytes": peak - base, "all_calls_ok": int(ok == 0xA5)}


def main(build: Path) -> None:
    report = {
        "codec": segments(build / "zigloc_msg.rel"),
        "example_node": segments(build / "example_node.rel"),
        "lib_image": image(build / "lib.mem"),
        "node_image": image(build / "node.mem"),
        "codec_stack": measured_stack(build),
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
