"""``zigloc permit-join``, ``backup``, ``restore``, ``network``: the ZigBee network.

``permit-join`` and ``network`` ask the running daemon; ``backup`` asks it too, or reads the
coordinator directly with ``--device`` (daemon stopped); ``restore`` always writes directly
(``--device``; the daemon must be stopped, it holds the port). Exit codes as
``gateway.cli.common``; a bad backup file is one line on stderr and exit 2, nothing written.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from gateway.cli.common import (
    EXIT_DAEMON_ERROR,
    EXIT_OK,
    EXIT_USAGE,
    ask_daemon,
)


def register(sub: Any) -> None:
    p = sub.add_parser("permit-join", help="open joining for SECONDS (default 60; 0 closes)")
    p.add_argument("seconds", nargs="?", type=int, default=60)
    p.add_argument("--socket")
    p.set_defaults(run=cmd_permit_join)

    b = sub.add_parser("backup", help="the network as an open coordinator backup (JSON)")
    b.add_argument("file", nargs="?", help="write here (mode 0600); default: stdout")
    b.add_argument("--device", help="read the coordinator on this port (daemon stopped)")
    b.add_argument("--socket")
    b.set_defaults(run=cmd_backup)

    r = sub.add_parser("restore", help="write a backup onto a coordinator (daemon stopped)")
    r.add_argument("file")
    r.add_argument("--device", required=True)
    r.add_argument("--state-dir", help="record it as zigloc's network here")
    r.add_argument("--frame-counter-margin", type=int, default=10000)
    r.set_defaults(run=cmd_restore)

    n = sub.add_parser("network", help="the network map from the devices' LQI tables")
    n.add_argument("--socket")
    n.add_argument("--json", action="store_true")
    n.add_argument("--graphviz", action="store_true", help="DOT, for 'dot -Tsvg'")
    n.set_defaults(run=cmd_network)


def _ask(args: argparse.Namespace, cls: str, **kw: Any) -> tuple[int, dict[str, Any] | None]:
    return ask_daemon(args, cls, timeout=60, **kw)


def cmd_permit_join(args: argparse.Namespace) -> int:
    if not 0 <= args.seconds <= 254:
        print("zigloc: permit-join SECONDS is 0 (close) to 254", file=sys.stderr)
        return EXIT_USAGE
    code, rep = _ask(args, "PERMIT_JOIN", seconds=args.seconds)
    if rep is not None:
        print("joining closed" if not args.seconds else f"joining open for {args.seconds} s")
    return code


def cmd_backup(args: argparse.Namespace) -> int:
    from gateway.network.backup import BackupError
    from gateway.network.store import write_private

    if args.device:
        from gateway.tools.network_offline import backup

        try:
            doc = backup(args.device)
        except (BackupError, OSError, RuntimeError) as exc:
            print(f"zigloc: backup: {exc}", file=sys.stderr)
            return EXIT_DAEMON_ERROR
    else:
        code, rep = _ask(args, "BACKUP")
        if rep is None:
            return code
        doc = rep["backup"]
    text = json.dumps(doc, indent=2) + "\n"
    if args.file:
        from pathlib import Path

        write_private(Path(args.file), text)
    else:
        sys.stdout.write(text)
    return EXIT_OK


def cmd_restore(args: argparse.Namespace) -> int:
    from gateway.network.backup import BackupError
    from gateway.network.store import StateFileError
    from gateway.tools.network_offline import restore

    try:
        out = restore(args.file, args.device, args.state_dir, args.frame_counter_margin)
    except (BackupError, StateFileError) as exc:
        print(f"zigloc: restore: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, RuntimeError) as exc:
        print(f"zigloc: restore: {args.device}: {exc}", file=sys.stderr)
        return EXIT_DAEMON_ERROR
    print(json.dumps(out))
    return EXIT_OK


def cmd_network(args: argparse.Namespace) -> int:
    code, rep = _ask(args, "NETWORK")
    if rep is None:
        return code
    if args.graphviz:
        sys.stdout.write(rep["graphviz"])
    elif args.json:
        print(json.dumps({k: v for k, v in rep.items() if k != "graphviz"}))
    else:
        names = {
            n["ieee"]: (f"robot {n['robot']}" if "robot" in n else n["type"]) for n in rep["nodes"]
        }
        for link in rep["links"]:
            if link["relationship"] == "parent":
                continue
            print(
                f"{names.get(link['source'], link['source']):>14} -> "
                f"{names.get(link['target'], link['target']):<14} "
                f"LQI {link['lqi']:>3}  {link['relationship']}"
            )
    return EXIT_OK
