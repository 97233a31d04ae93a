"""``zigloc status | robots | poses | map | watch``: clients of the daemon's socket.

Tables for people, ``--json`` for programs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from gateway.cli.common import (
    EXIT_DAEMON_ERROR,
    EXIT_EMPTY,
    EXIT_NO_DAEMON,
    EXIT_OK,
    EXIT_USAGE,
    ask_daemon,
    default_socket,
)


def register(sub: Any) -> None:
    for name, helptext, run in (
        ("status", "daemon and radio status", cmd_status),
        ("robots", "robot links", cmd_robots),
        ("poses", "pose estimates", cmd_poses),
        ("map", "landmark map", cmd_map),
        ("watch", "stream poses and link events", cmd_watch),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("--socket", default=None)
        c.add_argument("--json", action="store_true")
        if name == "robots":
            c.add_argument("action", nargs="?", choices=("unbind", "bindings"))
            c.add_argument("robot", nargs="?", type=int, help="the robot to unbind")
        if name == "watch":
            c.add_argument("--count", type=int, help="stop after N objects")
            c.add_argument("--seconds", type=float, help="stop after S seconds")
            c.add_argument("--rate", type=float, default=2.0)
        if name == "map":
            c.add_argument(
                "--csv",
                action="store_true",
                help="as a surveyed-map CSV (id,x,y,sigma_x,sigma_y) for [map] landmarks",
            )
        c.set_defaults(run=run)


def _connect(args: argparse.Namespace) -> Any:
    from gateway.api.client import DaemonClient

    return DaemonClient(args.socket or default_socket())


def cmd_status(args: argparse.Namespace) -> int:
    code, rep = ask_daemon(args, "STATUS")
    if rep is None:
        return code
    if args.json:
        print(json.dumps(rep))
        return EXIT_OK
    dev = rep["device"]
    print(f"zigloc {rep['release']}  up {rep['uptime_s']:.0f} s  estimator {rep['estimator']}")
    radio = rep["status"].removeprefix("radio: ")
    print(f"radio: {radio}  ({dev['path']}, firmware {dev.get('firmware', '?')})")
    r = rep["robots"]
    print(f"robots  {r['online']} online, {r['stale']} stale, {r['offline']} offline")
    c = rep["counters"]
    print(
        f"frames  in {c['client'].get('frames_in', 0)}  bad_fcs {c['parser'].get('bad_fcs', 0)}"
        f"  skipped {c['parser'].get('skipped_bytes', 0)}  reconnects {c['link']['port_opens']}"
    )
    reg = c["registry"]
    print(
        f"messages {reg['messages']}  lost {reg['lost']}  duplicates {reg['duplicates']}  "
        f"invalid {reg['invalid']}"
    )
    f = c["feed"]
    print(
        f"estimator queue {f['depth']}  dropped obs {f['dropped_observations']} "
        f"odo {f['dropped_odometry']}  p99 latency {f.get('latency_p99_ms', 0)} ms"
    )
    return EXIT_OK


def _show(args: argparse.Namespace, cls: str, key: str, header: str, row: Any) -> int:
    """Request ``cls``, print ``rep[key]`` as JSON or as a table; exit 1 when it is empty."""
    code, rep = ask_daemon(args, cls)
    if rep is None:
        return code
    items = rep[key]
    if args.json:
        print(json.dumps(items))
    else:
        print(header)
        for it in items:
            print(row(it))
    return EXIT_OK if items else EXIT_EMPTY


def _sd(cov: list[float], i: int, j: int) -> float:
    return math.sqrt(max(0.0, (cov[i] + cov[j]) / 2))


def cmd_robots(args: argparse.Namespace) -> int:
    if args.action == "unbind":
        if args.robot is None:
            print("zigloc: robots unbind N", file=sys.stderr)
            return EXIT_USAGE
        from gateway.cli.network import _ask

        code, rep = _ask(args, "UNBIND", robot=args.robot)
        if rep is not None:
            print(f"robot {args.robot} unbound: the next node heard as robot {args.robot} binds it")
        return code
    if args.action == "bindings":
        return _show(
            args,
            "BINDINGS",
            "bindings",
            f"{'robot':>5} {'ieee':>23} {'nwk':>7}",
            lambda b: f"{b['robot']:>5} {b['ieee_addr']:>23} {b.get('nwk_addr', '-'):>7}",
        )
    return _show(
        args,
        "ROBOTS",
        "robots",
        f"{'robot':>5} {'state':>8} {'nwk':>7} {'lqi':>4} {'rssi':>6} {'age s':>6} "
        f"{'msgs':>6} {'lost':>5} {'dup':>4} {'fw':>5}",
        lambda r: (
            f"{r['robot']:>5} {r['state']:>8} {r.get('nwk_addr', '-'):>7} "
            f"{r.get('lqi', '-'):>4} {r.get('rssi_dbm', '-'):>6} {r.get('age_s', '-'):>6} "
            f"{r['messages']:>6} {r['lost']:>5} {r['duplicates']:>4} "
            f"{r.get('firmware', '-'):>5}"
        ),
    )


def cmd_poses(args: argparse.Namespace) -> int:
    return _show(
        args,
        "POSES",
        "poses",
        f"{'robot':>5} {'x m':>9} {'y m':>9} {'yaw deg':>8} {'sd xy m':>8} {'N_eff':>6}",
        _pose_row,
    )


def _pose_row(p: dict[str, Any]) -> str:
    if p.get("mode", 3) < 2:  # held while its pose is searched: no position to show
        return f"{p['robot']:>5} {'no fix':>9} ({p.get('status', '')}: {p.get('reason', '')})"
    return (
        f"{p['robot']:>5} {p['x']:>9.3f} {p['y']:>9.3f} {math.degrees(p['yaw']):>8.1f}"
        f" {_sd(p['cov'], 0, 4):>8.3f} {p['n_eff']:>6.0f}"
    )


def cmd_map(args: argparse.Namespace) -> int:
    if getattr(args, "csv", False):
        # A mapped run kept as the site's survey: the next daemon joins its robots against it.
        import numpy as np

        from gateway.datasets.survey import format_survey

        code, rep = ask_daemon(args, "MAP")
        if rep is None:
            return code
        lms = {
            lm["id"]: (np.array([lm["x"], lm["y"]]), np.array(lm["cov"]).reshape(2, 2))
            for lm in rep["landmarks"]
        }
        if lms:
            print(format_survey(lms), end="")
        return EXIT_OK if lms else EXIT_EMPTY
    return _show(
        args,
        "MAP",
        "landmarks",
        f"{'id':>4} {'x m':>9} {'y m':>9} {'sd m':>7}",
        lambda lm: (
            f"{lm['id']:>4} {lm['x']:>9.3f} {lm['y']:>9.3f} {_sd(lm['cov'], 0, 3):>7.3f}"
            + ("  surveyed" if lm.get("surveyed") else "")
        ),
    )


def cmd_watch(args: argparse.Namespace) -> int:
    from gateway.api.client import DaemonNotRunning

    try:
        c = _connect(args)
    except DaemonNotRunning as exc:
        print(f"zigloc: daemon not running: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except OSError as exc:  # DaemonRefused (too many clients) and other socket errors
        print(f"zigloc: {exc}", file=sys.stderr)
        return EXIT_DAEMON_ERROR
    n = 0
    t_end = time.monotonic() + args.seconds if args.seconds else math.inf
    c.sock.settimeout(1.0)
    c.send({"class": "WATCH", "enable": True, "rate": args.rate})
    try:
        while time.monotonic() < t_end and (args.count is None or n < args.count):
            try:
                obj = c.read()
            except TimeoutError:
                continue
            n += 1
            if args.json:
                print(json.dumps(obj), flush=True)
            elif obj.get("class") == "POSE" and obj.get("mode", 3) < 2:
                print(f"POSE robot {obj['robot']}: no fix ({obj.get('reason')})", flush=True)
            elif obj.get("class") == "POSE":
                print(
                    f"POSE robot {obj['robot']}: x {obj['x']:.3f} y {obj['y']:.3f} "
                    f"yaw {math.degrees(obj['yaw']):.1f} deg",
                    flush=True,
                )
            else:
                print(json.dumps(obj), flush=True)
    except ConnectionError:
        return EXIT_DAEMON_ERROR
    finally:
        c.close()
    return EXIT_OK
