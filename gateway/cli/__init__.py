"""The ``zigloc`` command line.

Exit codes for the client commands: 0 ok, 1 ok but nothing to show (no robots, empty map),
2 usage or configuration error, 3 the daemon is not running (cannot connect), 4 daemon error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_EMPTY, EXIT_USAGE, EXIT_NO_DAEMON, EXIT_DAEMON_ERROR = 0, 1, 2, 3, 4
ESTIMATOR_CHOICES = ("pso-fastslam", "fastslam", "ekf-slam", "dead-reckoning")


def _default_socket() -> str:
    import os

    from gateway.config import DEFAULT_SOCKET

    return os.environ.get("ZIGLOC_SOCKET", DEFAULT_SOCKET)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zigloc", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("decode", help="decode captured raw bytes, one JSON object per frame")
    d.add_argument("file", nargs="?", default="-")
    d.add_argument("--format", choices=("znp", "at"), default="znp")

    r = sub.add_parser("run", help="run the gateway daemon")
    r.add_argument("--config")
    r.add_argument("--device")
    r.add_argument("--socket")
    r.add_argument("--tcp", help="also listen on host:port (loopback unless allowed)")
    r.add_argument("--state-dir")
    r.add_argument("--estimator", choices=ESTIMATOR_CHOICES)
    r.add_argument("--clock-scale", type=float, help="replay speed of the radio's world")
    r.add_argument("--log-level")
    r.add_argument("--log-format", choices=("auto", "json", "console"))

    f = sub.add_parser("fake-coordinator", help="a fake CC2530 on a pty or TCP")
    f.add_argument("--world", default="sim:paper-multi", help="sim:NAME or mrclam:DIR")
    f.add_argument("--robots", type=int)
    f.add_argument("--duration", type=float, help="world seconds to replay")
    f.add_argument("--speed", type=float, default=1.0)
    f.add_argument("--link", help="keep a symlink to the pty here")
    f.add_argument("--tcp", help="listen on host:port instead of a pty")
    f.add_argument("--protocol", choices=("znp", "at"), default="znp")
    f.add_argument("--bootloader", action="store_true", help="wait for the 0xEF skip byte")
    f.add_argument("--z-stack-3", action="store_true")
    f.add_argument("--loss", type=float, default=0.0)
    f.add_argument("--duplicate", type=float, default=0.0)
    f.add_argument("--reorder", type=float, default=0.0)
    f.add_argument("--latency", type=float, default=0.0)
    f.add_argument("--fault", action="append", default=[], help="T:KIND[:ARG], repeatable")
    f.add_argument("--control", help="control socket path")
    f.add_argument("--loop", action="store_true", help="start the world again when it ends")
    f.add_argument("--seed", type=int, default=0)

    m = sub.add_parser("demo", help="fake coordinator + daemon + live view")
    m.add_argument("--mrclam", help="replay this MRCLAM directory instead of simulated robots")
    m.add_argument("--robots", type=int)
    m.add_argument("--speed", type=float, default=None)
    m.add_argument("--duration", type=float, help="stop after S seconds (wall)")
    m.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="pso-fastslam")
    m.add_argument("--no-view", action="store_true", help="print a summary only")

    s = sub.add_parser("sim", help="run an estimator on a simulated scenario")
    s.add_argument("--scenario", default="paper-large-noise")
    s.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="pso-fastslam")
    s.add_argument("--robots", type=int)
    s.add_argument("--particles", type=int, default=100)
    s.add_argument("--iterations", type=int)
    s.add_argument("--pso-mode", choices=("proposal", "move", "laplace-only"))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--duration", type=float)
    s.add_argument("--json", action="store_true")
    s.add_argument("--trajectory-dir")
    s.add_argument("--plot")

    e = sub.add_parser("eval", help="score an estimator on a data set")
    e.add_argument("dataset", choices=("mrclam",))
    e.add_argument("dir")
    e.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="pso-fastslam")
    e.add_argument("--particles", type=int, default=100)
    e.add_argument("--iterations", type=int)
    e.add_argument("--pso-mode", choices=("proposal", "move", "laplace-only"))
    e.add_argument("--robots", help="comma-separated robot ids")
    e.add_argument("--duration", type=float)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument(
        "--known-map",
        action="store_true",
        help="localize against the surveyed landmarks instead of mapping them",
    )
    e.add_argument("--no-fusion", action="store_true", help="ignore robot-robot observations")
    e.add_argument("--json", action="store_true")
    e.add_argument("--trajectory-dir")
    e.add_argument("--plot")

    t = sub.add_parser("table1", help="the paper's Table 1 experiment")
    t.add_argument("--trials", type=int, default=20)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json", action="store_true")

    dr = sub.add_parser("doctor", help="probe a serial port and say what to fix")
    dr.add_argument("--device", required=True)
    dr.add_argument("--baudrate", type=int, default=115200)
    dr.add_argument("--rtscts", action="store_true")
    dr.add_argument("--timeout", type=float, default=10.0)

    rp = sub.add_parser("replay", help="feed a raw-traffic journal through the pipeline")
    rp.add_argument("file")
    rp.add_argument("--estimator", choices=ESTIMATOR_CHOICES)
    rp.add_argument("--config")
    rp.add_argument("--clock-scale", type=float, help="the daemon's clock scale when captured")

    for name, helptext in (
        ("status", "daemon and radio status"),
        ("robots", "robot links"),
        ("poses", "pose estimates"),
        ("map", "landmark map"),
        ("watch", "stream poses and link events"),
    ):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("--socket", default=None)
        c.add_argument("--json", action="store_true")
        if name == "watch":
            c.add_argument("--count", type=int, help="stop after N objects")
            c.add_argument("--seconds", type=float, help="stop after S seconds")
            c.add_argument("--rate", type=float, default=2.0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd not in ("run", "fake-coordinator"):
        from gateway.logs import setup_logging

        setup_logging("warning", "auto", stream=sys.stderr)  # stdout is for results
    handler = globals()["cmd_" + args.cmd.replace("-", "_")]
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


# --- decode ------------------------------------------------------------------------------
def _jsonable(v: Any) -> Any:
    if isinstance(v, bytes | bytearray):
        return bytes(v).hex()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if hasattr(v, "value") and hasattr(v, "name"):
        return v.name.lower()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def robot_json(data: bytes) -> dict[str, Any]:
    from protocol.robot import RobotMessageError, decode_message

    msg = decode_message(data)
    if isinstance(msg, RobotMessageError):
        return {"robot_error": {"field": msg.field, "reason": msg.reason}}
    return {"robot": _jsonable(msg.model_dump(mode="json"))}


def cmd_decode(args: argparse.Namespace) -> int:
    data = sys.stdin.buffer.read() if args.file == "-" else Path(args.file).read_bytes()
    out = sys.stdout
    if args.format == "at":
        from protocol.at import AtError, AtEvent, AtLineParser, AtMalformed, AtOk, AtValue

        ap = AtLineParser()
        counts: dict[str, int] = {}
        for msg in ap.feed(data + b"\n"):
            kind = type(msg).__name__
            counts[kind] = counts.get(kind, 0) + 1
            obj: dict[str, Any] = {"type": kind.removeprefix("At").upper()}
            if isinstance(msg, AtEvent | AtValue):
                obj.update(name=msg.name, fields=_jsonable(msg.fields))
                if isinstance(msg, AtEvent) and msg.name == "RX":
                    obj.update(robot_json(msg.fields["data"]))
            elif isinstance(msg, AtError):
                obj["code"] = msg.code
            elif isinstance(msg, AtMalformed):
                obj.update(line=msg.line, reason=msg.reason)
            elif isinstance(msg, AtOk):
                pass
            out.write(json.dumps(obj) + "\n")
        print(json.dumps({"summary": {**counts, **ap.counters}}), file=sys.stderr)
        return EXIT_OK
    from protocol.frame import FrameParser
    from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_ENDPOINT

    parser = FrameParser()
    by_cmd: dict[str, int] = {}
    frames = []
    for i in range(0, len(data), 4096):
        frames += parser.feed(data[i : i + 4096])
    for fr in frames:
        dec = fr.decode()
        c = dec.command
        sub = fr.subsystem
        obj = {
            "type": fr.type.name,
            "subsystem": sub.name if hasattr(sub, "name") else sub,
            "command": c.name if c else None,
            "cmd0": fr.cmd0,
            "cmd1": fr.cmd1,
            "payload": fr.payload.hex(),
        }
        if dec.fields is not None:
            obj["fields"] = _jsonable(dec.fields)
            if (
                c
                and c.full_name == "AF_INCOMING_MSG"
                and dec.fields["dst_endpoint"] == ZIGLOC_ENDPOINT
                and dec.fields["cluster_id"] == ZIGLOC_CLUSTER_ID
            ):
                obj.update(robot_json(dec.fields["data"]))
        elif dec.error:
            obj["error"] = dec.error
        by_cmd[fr.name] = by_cmd.get(fr.name, 0) + 1
        out.write(json.dumps(obj) + "\n")
    summary = {**parser.counters, "pending_bytes": parser.pending, "by_command": by_cmd}
    print(json.dumps({"summary": summary}), file=sys.stderr)
    return EXIT_OK


# --- daemon ------------------------------------------------------------------------------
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
    put("log", "level", args.log_level)
    put("log", "format", args.log_format)
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        print(f"zigloc: configuration error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return run_daemon(cfg, args.config, overrides)


def cmd_fake_coordinator(args: argparse.Namespace) -> int:
    import asyncio

    from gateway.fake.coordinator import FakeCoordinator, Fault, Impairments
    from gateway.fake.worlds import parse_world
    from gateway.logs import setup_logging

    setup_logging("info")
    try:
        world = parse_world(args.world, args.robots, args.duration, args.seed)
        faults = [Fault.parse(s) for s in args.fault]
    except (ValueError, FileNotFoundError) as exc:
        print(f"zigloc fake-coordinator: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tcp = None
    if args.tcp:
        host, _, port = args.tcp.removeprefix("tcp://").rpartition(":")
        tcp = (host or "127.0.0.1", int(port))
    imp = Impairments(args.loss, args.duplicate, args.reorder, args.latency)
    if args.protocol == "at":
        from gateway.fake.at_coordinator import AtFakeCoordinator as Fake
    else:
        Fake = FakeCoordinator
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


# --- estimation --------------------------------------------------------------------------
def _print_result(res: dict[str, Any], as_json: bool) -> None:
    from gateway.tools.evaluate import public

    pub = public(res)
    if as_json:
        print(json.dumps(pub, default=_jsonable))
        return
    print(
        f"estimator {pub['estimator']}  particles {pub.get('particles')}  "
        f"steps {pub['steps']}  wall {pub['wall_s']:.2f} s  realtime x{pub['realtime_factor']:.0f}"
    )
    print(f"{'robot':>6} {'pos RMSE m':>11} {'head RMSE deg':>14} {'max m':>7} {'NEES':>7}")
    for rid, m in pub["robots"].items():
        print(
            f"{rid:>6} {m['rmse_position_m']:>11.3f} {math.degrees(m['rmse_heading_rad']):>14.2f}"
            f" {m['max_position_m']:>7.2f} {m['nees_mean']:>7.2f}"
        )
    print(
        f"{'all':>6} {pub['rmse_position_m']:>11.3f} {math.degrees(pub['rmse_heading_rad']):>14.2f}"
        f" {'':>7} {pub['nees_mean']:>7.2f}   landmarks {pub['landmarks_estimated']} "
        f"RMSE {pub['rmse_landmark_m']:.3f} m"
    )


def _with_pso(cfg: Any, iterations: int | None, mode: str | None) -> Any:
    upd: dict[str, Any] = {}
    if iterations is not None:
        upd["iterations"] = iterations
    if mode is not None:
        upd["mode"] = mode
    return cfg.model_copy(update={"pso": cfg.pso.model_copy(update=upd)}) if upd else cfg


def cmd_sim(args: argparse.Namespace) -> int:
    from gateway.tools.evaluate import run_sim
    from gateway.tools.sim import SCENARIOS

    if args.scenario not in SCENARIOS:
        print(
            f"zigloc sim: unknown scenario {args.scenario!r}; one of {', '.join(SCENARIOS)}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    res = run_sim(
        args.scenario,
        args.estimator,
        args.robots,
        args.particles,
        args.iterations,
        args.seed,
        args.duration,
        args.trajectory_dir,
        args.pso_mode,
    )
    _print_result(res, args.json)
    if args.plot:
        from gateway.tools.plots import plot_result

        plot_result(res, args.plot)
    return EXIT_OK


def cmd_eval(args: argparse.Namespace) -> int:
    from gateway.estimator.config import mrclam_config
    from gateway.tools.evaluate import run_mrclam

    cfg = _with_pso(
        mrclam_config(particles=args.particles, seed=args.seed), args.iterations, args.pso_mode
    )
    if args.no_fusion:
        cfg = cfg.model_copy(update={"cooperative": False})
    robots = [int(r) for r in args.robots.split(",")] if args.robots else None
    try:
        res = run_mrclam(
            args.dir, args.estimator, cfg, robots, args.duration, args.trajectory_dir,
            known_map=args.known_map,
        )  # fmt: skip
    except FileNotFoundError as exc:
        print(f"zigloc eval: {exc}", file=sys.stderr)
        return EXIT_USAGE
    _print_result(res, args.json)
    if args.plot:
        from gateway.tools.plots import plot_result

        plot_result(res, args.plot)
    return EXIT_OK


def cmd_table1(args: argparse.Namespace) -> int:
    from gateway.tools.table1 import print_table, run_table1

    res = run_table1(trials=args.trials, seed=args.seed)
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return EXIT_OK


def cmd_doctor(args: argparse.Namespace) -> int:
    from gateway.tools.doctor import run_doctor

    return run_doctor(args.device, args.baudrate, args.rtscts, args.timeout)


def cmd_replay(args: argparse.Namespace) -> int:
    from gateway.tools.replay import replay_journal

    res = replay_journal(Path(args.file), args.estimator, args.config, args.clock_scale)
    print(json.dumps(res))
    return EXIT_OK


# --- clients -----------------------------------------------------------------------------
def _connect(args: argparse.Namespace) -> Any:
    from gateway.api.client import DaemonClient

    return DaemonClient(args.socket or _default_socket())


def _client_cmd(args: argparse.Namespace, cls: str) -> tuple[int, dict[str, Any] | None]:
    from gateway.api.client import DaemonNotRunning

    try:
        with _connect(args) as c:
            reply = c.request(cls)
    except DaemonNotRunning as exc:
        print(f"zigloc: daemon not running: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON, None
    except (OSError, ValueError) as exc:
        print(f"zigloc: {exc}", file=sys.stderr)
        return EXIT_DAEMON_ERROR, None
    if reply.get("class") == "ERROR":
        print(f"zigloc: daemon error: {reply.get('message')}", file=sys.stderr)
        return EXIT_DAEMON_ERROR, None
    return EXIT_OK, reply


def cmd_status(args: argparse.Namespace) -> int:
    code, rep = _client_cmd(args, "STATUS")
    if rep is None:
        return code
    if args.json:
        print(json.dumps(rep))
        return EXIT_OK
    dev = rep["device"]
    print(f"zigloc {rep['release']}  up {rep['uptime_s']:.0f} s  estimator {rep['estimator']}")
    print(f"radio   {rep['status']}  ({dev['path']}, firmware {dev.get('firmware', '?')})")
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
    code, rep = _client_cmd(args, cls)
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
        lambda p: (
            f"{p['robot']:>5} {p['x']:>9.3f} {p['y']:>9.3f} {math.degrees(p['yaw']):>8.1f}"
            f" {_sd(p['cov'], 0, 4):>8.3f} {p['n_eff']:>6.0f}"
        ),
    )


def cmd_map(args: argparse.Namespace) -> int:
    return _show(
        args,
        "MAP",
        "landmarks",
        f"{'id':>4} {'x m':>9} {'y m':>9} {'sd m':>7}",
        lambda lm: f"{lm['id']:>4} {lm['x']:>9.3f} {lm['y']:>9.3f} {_sd(lm['cov'], 0, 3):>7.3f}",
    )


def cmd_watch(args: argparse.Namespace) -> int:
    from gateway.api.client import DaemonNotRunning

    try:
        c = _connect(args)
    except DaemonNotRunning as exc:
        print(f"zigloc: daemon not running: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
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
