"""``zigloc doctor [--device PATH]``: probe a port, or every ``/dev/serial/by-id`` candidate
(``--by-id DIR`` or ``$ZIGLOC_SERIAL_BY_ID`` to look elsewhere), and say what was found, its
support level, the config line to use, and what to fix."""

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
    "chip",
    "support",
    "firmware",
    "capabilities",
    "ieee_addr",
    "device_state",
    "bootloader_skipped",
    "frames_seen",
    "problem",
    "fix",
    "config",
)


def register(sub: Any) -> None:
    dr = sub.add_parser("doctor", help="probe a serial port and say what to fix")
    dr.add_argument("--device", help="the port; default: every /dev/serial/by-id candidate")
    dr.add_argument("--by-id", help="list this directory instead of /dev/serial/by-id")
    dr.add_argument("--baudrate", type=int, default=115200)
    dr.add_argument("--rtscts", action="store_true")
    dr.add_argument("--timeout", type=float, default=10.0)
    dr.add_argument("--json", action="store_true")
    dr.set_defaults(run=cmd_doctor)


def _print(rep: dict[str, Any]) -> None:
    print("zigloc doctor: " + ("the radio answers" if rep.get("ok") else "a problem"))
    for key in REPORT_ORDER:
        if key in rep:
            v = rep[key]
            text = ", ".join(map(str, v)) if isinstance(v, list) else str(v)
            print(f"  {key.replace('_', ' '):<19} {text or '-'}")


def cmd_doctor(args: argparse.Namespace) -> int:
    from gateway.tools.doctor import BY_ID_DIR, candidates, run_doctor

    if args.device:
        reps = [run_doctor(args.device, args.baudrate, args.rtscts, args.timeout)]
    else:
        found = candidates(args.by_id)
        if not found:
            print(
                f"zigloc doctor: no serial adapters in {args.by_id or BY_ID_DIR} (is the dongle "
                "plugged in? 'ls /dev/serial/by-id/'; or give --device PATH)"
            )
            return EXIT_EMPTY
        print(f"zigloc doctor: {len(found)} candidate(s): {', '.join(found)}")
        reps = [run_doctor(d, args.baudrate, args.rtscts, args.timeout) for d in found]
    if args.json:
        print(json.dumps(reps[0] if args.device else reps, indent=1))
    else:
        for rep in reps:
            _print(rep)
    return EXIT_OK if any(r.get("ok") for r in reps) else EXIT_EMPTY
