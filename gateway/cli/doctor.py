"""``zigloc doctor --device PATH``: probe a port and say what was found and what to fix."""

from __future__ import annotations

import argparse
import json
from typing import Any

from gateway.cli.common import EXIT_EMPTY, EXIT_OK

REPORT_ORDER = (
    "device",
    "mode",
    "protocol",
    "product",
    "firmware",
    "capabilities",
    "ieee_addr",
    "device_state",
    "bootloader_skipped",
    "frames_seen",
    "problem",
    "fix",
)


def register(sub: Any) -> None:
    dr = sub.add_parser("doctor", help="probe a serial port and say what to fix")
    dr.add_argument("--device", required=True)
    dr.add_argument("--baudrate", type=int, default=115200)
    dr.add_argument("--rtscts", action="store_true")
    dr.add_argument("--timeout", type=float, default=10.0)
    dr.add_argument("--json", action="store_true")
    dr.set_defaults(run=cmd_doctor)


def cmd_doctor(args: argparse.Namespace) -> int:
    from gateway.tools.doctor import run_doctor

    rep = run_doctor(args.device, args.baudrate, args.rtscts, args.timeout)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print("zigloc doctor: " + ("the radio answers" if rep.get("ok") else "a problem"))
        for key in REPORT_ORDER:
            if key in rep:
                v = rep[key]
                text = ", ".join(map(str, v)) if isinstance(v, list) else str(v)
                print(f"  {key.replace('_', ' '):<19} {text or '-'}")
    return EXIT_OK if rep.get("ok") else EXIT_EMPTY
