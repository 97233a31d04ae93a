"""The zigloc command line: the daemon, its clients, and the offline tools.

Each command group is a module here with a ``register(subparsers)`` function; a command's
parser carries the function that runs it (``set_defaults(run=...)``), so there is no lookup by
name. Exit codes: see ``gateway.cli.common``.
"""

from __future__ import annotations

import argparse
import sys

from gateway.api.schema import RELEASE
from gateway.cli import clients, daemon, doctor, fleet, network, offline, site

GROUPS = (daemon, clients, site, fleet, offline, doctor, network)
DESCRIPTION = (
    "zigloc: a CC2530 ZigBee coordinator gateway serving multi-robot PSO-FastSLAM "
    "localization. 'zigloc run' is the daemon; status, robots, poses, map and watch talk to it."
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zigloc", description=DESCRIPTION)
    p.add_argument("--version", action="version", version=f"zigloc {RELEASE}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not getattr(args, "own_logging", False):
        from gateway.logs import setup_logging

        setup_logging("warning", "auto", stream=sys.stderr)  # stdout is for results
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
