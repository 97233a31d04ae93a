"""``zigloc zones`` and ``zigloc history``: the site's zones and the stored pose history,
clients of the daemon's socket (``ZONES``, ``HISTORY``).

``zigloc history --robot 3 --from T --to T [--csv | --tum | --json]``: one robot's stored
poses; ``zigloc history --at T``: where every robot was at T. Times: Unix seconds, ISO 8601,
HH:MM[:SS] today, ``now``, or ``-10m`` style offsets (``gateway.core.timespec``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from gateway.cli.common import (
    EXIT_EMPTY,
    EXIT_OK,
    EXIT_USAGE,
    ask_daemon,
)


def register(sub: Any) -> None:
    z = sub.add_parser("zones", help="each robot's zone, and who is in each zone")
    z.add_argument("--socket", default=None)
    z.add_argument("--json", action="store_true")
    z.set_defaults(run=cmd_zones)
    h = sub.add_parser("history", help="stored poses: one robot over time, or all robots at T")
    h.add_argument("--socket", default=None)
    h.add_argument("--robot", type=int, help="the robot (with --from/--to)")
    h.add_argument("--from", dest="t_from", default="-1h", help="start (default -1h)")
    h.add_argument("--to", dest="t_to", default="now", help="end (default now)")
    h.add_argument("--at", help="every robot's stored pose at this time")
    fmt = h.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="the poses as a JSON list")
    fmt.add_argument("--csv", action="store_true", help="robot,time,x,y,yaw,... CSV")
    fmt.add_argument("--tum", action="store_true", help="TUM trajectory (t x y z qx qy qz qw)")
    h.set_defaults(run=cmd_history)


def _request(args: argparse.Namespace, cls: str, **kw: Any) -> tuple[int, dict[str, Any] | None]:
    return ask_daemon(args, cls, timeout=30, **kw)


def cmd_zones(args: argparse.Namespace) -> int:
    code, rep = _request(args, "ZONES")
    if rep is None:
        return code
    if args.json:
        print(json.dumps(rep))
        return EXIT_OK if rep["zones"] else EXIT_EMPTY
    if not rep["zones"]:
        print("no zones configured ([[site.zones]] or [site] zones_file)")
        return EXIT_EMPTY
    print(f"{'robot':>5}  zones (P inside)")
    for r in rep["robots"]:
        inside = ", ".join(f"{z} ({r['probabilities'].get(z, 0):.2f})" for z in r["zones"])
        print(f"{r['robot']:>5}  {inside or '-'}")
    print()
    for z in rep["zones"]:
        occupants = ", ".join(str(x) for x in z["robots"]) or "-"
        print(f"{z['name']}: {occupants}")
    return EXIT_OK


def _parse(text: str, now: float, what: str) -> float | None:
    from gateway.core.timespec import TimeFormatError, parse_time

    try:
        return parse_time(text, now)
    except TimeFormatError as exc:
        print(f"zigloc history: {what}: {exc}", file=sys.stderr)
        return None


def cmd_history(args: argparse.Namespace) -> int:
    now = time.time()
    if args.at is not None:
        t = _parse(args.at, now, "--at")
        if t is None:
            return EXIT_USAGE
        kw: dict[str, Any] = {"at": t}
        if args.robot is not None:
            kw["robots"] = [args.robot]
    elif args.robot is not None:
        t0, t1 = _parse(args.t_from, now, "--from"), _parse(args.t_to, now, "--to")
        if t0 is None or t1 is None:
            return EXIT_USAGE
        kw = {"robot": args.robot, "from": t0, "to": t1}
    else:
        print("zigloc history: give --robot N (with --from/--to) or --at T", file=sys.stderr)
        return EXIT_USAGE
    code, rep = _request(args, "HISTORY", **kw)
    if rep is None:
        return code
    poses = rep["poses"]
    _print(args, poses)
    if rep.get("truncated"):
        print("zigloc history: truncated at the row limit; narrow --from/--to", file=sys.stderr)
    return EXIT_OK if poses else EXIT_EMPTY


def _print(args: argparse.Namespace, poses: list[dict[str, Any]]) -> None:
    from gateway.core.timespec import iso

    if args.json:
        print(json.dumps(poses))
    elif args.csv:
        print("robot,time,x,y,yaw,cov_xx,cov_xy,cov_yy,yaw_sd")
        for p in poses:
            c = p["cov"]
            print(
                f"{p['robot']},{p['time']:.3f},{p['x']:.3f},{p['y']:.3f},{p['yaw']:.3f},"
                f"{c[0]:.8g},{c[1]:.8g},{c[3]:.8g},{p['yaw_sd']:.4g}"
            )
    elif args.tum:
        for p in poses:
            h = p["yaw"] / 2
            print(
                f"{p['time']:.3f} {p['x']:.4f} {p['y']:.4f} 0 0 0 "
                f"{math.sin(h):.6f} {math.cos(h):.6f}"
            )
    else:
        print(f"{'robot':>5}  {'time (UTC)':24}  {'x m':>8} {'y m':>8} {'yaw':>7} {'sd m':>6}")
        for p in poses:
            sd = math.sqrt(max(0.0, (p["cov"][0] + p["cov"][3]) / 2))
            print(
                f"{p['robot']:>5}  {iso(p['time']):24}  {p['x']:8.3f} {p['y']:8.3f} "
                f"{p['yaw']:7.3f} {sd:6.3f}"
            )
