"""``zigloc run``, ``zigloc fake-coordinator`` and ``zigloc demo``: the processes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from gateway.cli.common import EXIT_OK, EXIT_USAGE
from gateway.config import PROFILES
from gateway.estimator import ESTIMATORS


def register(sub: Any) -> None:
    r = sub.add_parser("run", help="run the gateway daemon")
    r.add_argument("--config")
    r.add_argument("--device")
    r.add_argument("--socket")
    r.add_argument("--tcp", help="also listen on host:port (loopback unless allowed)")
    r.add_argument("--state-dir")
    r.add_argument("--estimator", choices=ESTIMATORS)
    r.add_argument(
        "--profile", choices=PROFILES, help="sensor profile (default: generic; mrclam: UTIAS)"
    )
    r.add_argument("--map", help="surveyed landmarks CSV (id,x,y[,sigma_x,sigma_y])")
    r.add_argument("--clock-scale", type=float, help="replay speed of the radio's world")
    r.add_argument("--log-level")
    r.add_argument("--log-format", choices=("auto", "json", "console"))
    r.add_argument(
        "--form-new",
        action="store_true",
        help="form zigloc's own network even over one the coordinator already holds",
    )
    r.set_defaults(run=cmd_run, own_logging=True)

    w = sub.add_parser(
        "warm-up",
        help="compile the estimator's kernels once (make install and the systemd unit run it): "
        "an extension module (ZIGLOC_KERNELS_DIR), else numba's cache (NUMBA_CACHE_DIR)",
    )
    w.set_defaults(run=cmd_warm_up)

    f = sub.add_parser("fake-coordinator", help="a fake CC2530 on a pty or TCP")
    f.add_argument(
        "--world",
        default="sim:paper-multi",
        help="sim:NAME, mrclam:DIR, librsf:INPUT[,GT] (a libRSF UWB data set), rssi[:SCENARIO] "
        "(ZigBee RSSI ranging), load:N",
    )
    f.add_argument("--robot-count", type=int, help="how many robots (sim and load worlds)")
    f.add_argument("--duration", type=float, help="world seconds to replay")
    f.add_argument("--speed", type=float, default=1.0)
    f.add_argument("--link", help="keep a symlink to the pty here")
    f.add_argument("--tcp", help="listen on host:port instead of a pty")
    f.add_argument("--protocol", choices=("znp", "at"), default="znp")
    f.add_argument("--bootloader", action="store_true", help="wait for the 0xEF skip byte")
    f.add_argument("--z-stack-3", action="store_true")
    f.add_argument(
        "--max-addresses",
        type=int,
        default=0,
        help="address manager rows of the firmware build (devices it can know; default: the "
        "stock build's 24, or 48 with --z-stack-3); a large fleet needs a build with more",
    )
    f.add_argument("--loss", type=float, default=0.0)
    f.add_argument("--duplicate", type=float, default=0.0)
    f.add_argument("--reorder", type=float, default=0.0)
    f.add_argument("--latency", type=float, default=0.0)
    f.add_argument("--fault", action="append", default=[], help="T:KIND[:ARG], repeatable")
    f.add_argument("--control", help="control socket path")
    f.add_argument("--loop", action="store_true", help="start the world again when it ends")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--nv", help="start from this NV image (JSON, the control command 'nv' writes)")
    f.add_argument(
        "--unpaired",
        action="store_true",
        help="the world's robots join only while joining is permitted (default: paired already)",
    )
    f.add_argument(
        "--silence",
        action="append",
        default=[],
        metavar="ROBOT:START:SECONDS[:reboot]",
        help="the robot sends nothing for SECONDS from START (world s), then resumes (moved "
        "while silent) or reboots (hello without a start pose, clock and sequence from 0)",
    )
    f.add_argument(
        "--no-start-poses",
        action="store_true",
        help="hellos carry no start pose (no motion capture): robots join by search",
    )
    f.add_argument(
        "--range-only",
        action="store_true",
        help="mrclam: drop the bearings; robots send ranges messages (robot-robot ranges kept)",
    )
    f.set_defaults(run=cmd_fake_coordinator, own_logging=True)

    m = sub.add_parser("demo", help="fake coordinator + daemon + live view")
    m.add_argument("--mrclam", help="replay this MRCLAM directory instead of simulated robots")
    m.add_argument(
        "--world",
        choices=("mrclam-arena", "paper-multi"),
        default="mrclam-arena",
        help="simulated world: MRCLAM's geometry and noise (default), or the paper's map",
    )
    m.add_argument("--web-port", type=int, default=8080, help="the live map's port (0: any)")
    m.add_argument("--no-web", action="store_true", help="no web map")
    m.add_argument(
        "--foxglove-port", type=int, help="also serve Foxglove on this loopback port (0: any)"
    )
    m.add_argument(
        "--no-start-poses", action="store_true", help="robots without start poses join by search"
    )
    m.add_argument("--robot-count", type=int, help="how many simulated robots")
    m.add_argument("--speed", type=float, default=None)
    m.add_argument("--duration", type=float, help="stop after S seconds (wall)")
    m.add_argument("--estimator", choices=ESTIMATORS, default="pso-fastslam")
    m.add_argument("--no-view", action="store_true", help="print a summary only")
    m.set_defaults(run=cmd_demo)


def cmd_warm_up(args: argparse.Namespace) -> int:
    from gateway.estimator.warm import install

    source, seconds = install()
    how = "compiled ahead of time" if source == "aot" else "in numba's JIT cache"
    print(f"estimator kernels ready ({how}) in {seconds:.1f} s")
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from gateway.config import ConfigError, load_config
    from gateway.runtime.daemon import run_daemon

    overrides: dict[str, Any] = {}

    def put(section: str, key: str, value: Any) -> None:
        if value is not None:
            overrides.setdefault(section, {})[key] = value

    put("serial", "device", args.device)
    put("server", "socket", args.socket)
    put("server", "tcp", args.tcp)
    put("state", "state_dir", args.state_dir)
    put("estimator", "name", args.estimator)
    put("estimator", "clock_scale", args.clock_scale)
    put("estimator", "profile", args.profile)
    put("map", "landmarks", args.map and str(Path(args.map).resolve()))
    put("log", "level", args.log_level)
    put("log", "format", args.log_format)
    put("network", "form_new", True if args.form_new else None)
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        print(f"zigloc: configuration error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return run_daemon(cfg, args.config, overrides)


def cmd_fake_coordinator(args: argparse.Namespace) -> int:
    import asyncio

    from gateway.fake.coordinator import FakeCoordinator, Fault, Impairments
    from gateway.logs import setup_logging
    from gateway.worlds.silence import Silence, silence
    from gateway.worlds.world import parse_world

    setup_logging("info")
    try:
        world = parse_world(
            args.world,
            args.robot_count,
            args.duration,
            args.seed,
            args.no_start_poses,
            range_only=args.range_only,
        )
        for spec in args.silence:
            world = silence(world, Silence.parse(spec))
        faults = [Fault.parse(s) for s in args.fault]
    except (ValueError, FileNotFoundError) as exc:
        print(f"zigloc fake-coordinator: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tcp = None
    if args.tcp:
        from gateway.core.addresses import parse_host_port

        tcp = parse_host_port(args.tcp)
    imp = Impairments(args.loss, args.duplicate, args.reorder, args.latency)
    if args.protocol == "at":
        from gateway.fake.at_coordinator import AtFakeCoordinator as Fake
    else:
        Fake = FakeCoordinator
    nv = None
    if args.nv:
        from gateway.fake.zstack import ZStackNv

        try:
            nv = ZStackNv.from_image(args.nv, args.seed)
        except (OSError, ValueError, KeyError) as exc:
            print(f"zigloc fake-coordinator: --nv {args.nv}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    elif args.max_addresses:
        from gateway.fake.radio import IEEE
        from gateway.fake.zstack import ZStackNv

        nv = ZStackNv.blank(args.z_stack_3, IEEE, args.seed, args.max_addresses)
    fake = Fake(
        world,
        args.speed,
        args.bootloader,
        1 if args.z_stack_3 else 0,
        imp,
        faults,
        args.seed,
        args.link,
        tcp,
        args.loop,
        nv=nv,
        paired=not args.unpaired,
    )

    def ready(path: str) -> None:
        print(path, flush=True)

    async def main() -> None:
        import signal

        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, fake.stop)
        await fake.run(args.control, ready)

    asyncio.run(main())
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from gateway.tools.demo import run_demo

    return run_demo(args)
