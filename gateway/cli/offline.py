"""Offline commands: ``decode``, ``replay``, ``export``, ``sim``, ``eval``, ``table1`` (no
daemon), and ``record`` (a client of the daemon's Foxglove server)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from gateway.cli.common import EXIT_NO_DAEMON, EXIT_OK, EXIT_USAGE, jsonable
from gateway.config import PROFILES
from gateway.estimator import ESTIMATORS, PSO_MODES


def register(sub: Any) -> None:
    d = sub.add_parser("decode", help="decode captured raw bytes, one JSON object per frame")
    d.add_argument("file", nargs="?", default="-")
    d.add_argument("--format", choices=("znp", "at"), default="znp")
    d.set_defaults(run=cmd_decode)

    rp = sub.add_parser("replay", help="feed a raw-traffic journal through the pipeline")
    rp.add_argument("file")
    rp.add_argument("--estimator", choices=ESTIMATORS)
    rp.add_argument("--config")
    rp.add_argument("--clock-scale", type=float, help="the daemon's clock scale when captured")
    rp.add_argument("--trajectory-dir", help="write every published pose as TUM, per robot")
    rp.set_defaults(run=cmd_replay)

    x = sub.add_parser(
        "export", help="replay a raw journal, or evaluate an MRCLAM directory, into MCAP (Foxglove)"
    )
    x.add_argument(
        "journal",
        help="a raw journal, or an MRCLAM directory (the poses zigloc eval mrclam scores, with "
        "the ground truth)",
    )
    x.add_argument("--duration", type=float, help="MRCLAM: the first S seconds")
    x.add_argument("--mcap", required=True, help="the MCAP file to write")
    x.add_argument("--raw", action="store_true", help="also decoded ZNP frames, robot messages")
    x.add_argument("--estimator", choices=ESTIMATORS)
    x.add_argument("--config")
    x.add_argument("--clock-scale", type=float, help="the daemon's clock scale when captured")
    x.set_defaults(run=cmd_export)

    rc = sub.add_parser("record", help="record a running daemon's Foxglove channels to MCAP")
    rc.add_argument("file", help="the MCAP file to write")
    rc.add_argument("--url", help="the daemon's Foxglove server (default: [foxglove] listen)")
    rc.add_argument("--config")
    rc.add_argument("--seconds", type=float, help="stop after S seconds (default: Ctrl-C)")
    rc.set_defaults(run=cmd_record)

    s = sub.add_parser("sim", help="run an estimator on a simulated scenario")
    s.add_argument("--scenario", default="paper-large-noise")
    s.add_argument("--estimator", choices=ESTIMATORS, default="pso-fastslam")
    s.add_argument("--robot-count", type=int, help="how many robots")
    s.add_argument("--particles", type=int, default=100)
    s.add_argument("--iterations", type=int)
    s.add_argument("--pso-mode", choices=PSO_MODES)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--duration", type=float)
    s.add_argument("--json", action="store_true")
    s.add_argument("--trajectory-dir")
    s.add_argument("--plot")
    s.set_defaults(run=cmd_sim)

    e = sub.add_parser(
        "eval",
        help="score an estimator on a data set",
        description="Replay a data set through the streaming estimator and score every robot "
        "against its ground truth (position RMSE, heading RMSE, NEES, landmark RMSE).",
    )
    e.add_argument(
        "dataset", choices=("mrclam", "librsf"),
        help="mrclam: a UTIAS MRCLAM directory; librsf: a libRSF text input file",
    )  # fmt: skip
    e.add_argument("dir", metavar="PATH", help="the data set (directory or input file)")
    e.add_argument(
        "--ground-truth", metavar="GT",
        help="librsf: the ground-truth file (default: PATH with _Input replaced by _GT)",
    )  # fmt: skip
    e.add_argument(
        "--range-only", action="store_true",
        help="mrclam: drop every bearing, keep the ranges (a range-only fleet)",
    )  # fmt: skip
    e.add_argument("--estimator", choices=ESTIMATORS, default="pso-fastslam", help="back end")
    e.add_argument(
        "--config", metavar="FILE",
        help="a zigloc config file: its [estimator] profile and filter settings (e.g. the "
        "section zigloc calibrate wrote) are the fleet's sensor model",
    )  # fmt: skip
    e.add_argument(
        "--profile", choices=PROFILES,
        help="the sensor and motion model to start from (default: mrclam for mrclam, "
        "generic for librsf, or the --config file's)",
    )  # fmt: skip
    e.add_argument("--particles", type=int, help="particles of the particle filters (100)")
    e.add_argument("--iterations", type=int, help="PSO iterations per update")
    e.add_argument("--pso-mode", choices=PSO_MODES, help="PSO-FastSLAM's proposal (ablations)")
    e.add_argument("--robots", help="mrclam: comma-separated robot ids (default: all)")
    e.add_argument("--duration", type=float, help="seconds of data from the start (default: all)")
    e.add_argument("--seed", type=int, default=0, help="random seed of the particle filters")
    e.add_argument(
        "--known-map",
        action="store_true",
        help="localize against the surveyed landmarks (librsf: the anchors) instead of "
        "mapping them",
    )
    e.add_argument("--no-fusion", action="store_true", help="ignore robot-robot observations")
    e.add_argument(
        "--unknown-start",
        action="store_true",
        help="no Vicon start poses: robots join by search; scored after 60 s (aligned onto the "
        "truth by one rigid 2-D transform unless --known-map)",
    )
    e.add_argument(
        "--silence",
        action="append",
        default=[],
        metavar="ROBOT:START:SECONDS[:reboot]",
        help="the robot sends nothing for SECONDS from START (data s), then resumes (a "
        "kidnapping) or reboots without a start pose; repeatable",
    )
    e.add_argument("--json", action="store_true", help="print the result as one JSON object")
    e.add_argument("--trajectory-dir", help="write each robot's estimate as robotN.tum here")
    e.add_argument("--plot", help="draw the trajectories into this image file (matplotlib)")
    e.set_defaults(run=cmd_eval)

    c = sub.add_parser(
        "calibrate", help="fit the range sensor from a journal against a surveyed map"
    )
    c.add_argument(
        "journal", help="the daemon's raw.journal (its state directory), or with --dataset a "
        "data set (libRSF input file, MRCLAM directory)",
    )  # fmt: skip
    c.add_argument(
        "--map", help="surveyed landmarks CSV (id,x,y[,sx,sy]); a data set's own survey "
        "(libRSF anchors, MRCLAM landmarks) when omitted with --dataset",
    )  # fmt: skip
    c.add_argument(
        "--dataset", choices=("librsf", "mrclam"),
        help="fit a range-only sensor's bias and scale (range_sensor) from this data set "
        "(MRCLAM read with its bearings dropped) instead of a journal's sightings",
    )  # fmt: skip
    c.add_argument(
        "--use-truth", action="store_true",
        help="with --dataset: the data set's ground truth positions instead of the estimated "
        "ones (libRSF: the _GT file beside it; MRCLAM: Vicon)",
    )  # fmt: skip
    c.add_argument("--config", help="the daemon's config (its estimator settings)")
    c.add_argument("--profile", choices=("generic", "mrclam"), help="start from this profile")
    c.add_argument("--passes", type=int, default=2, help="replays; each uses the last fit")
    c.add_argument("--clock-scale", type=float, help="as the daemon ran (a sped-up replay)")
    c.add_argument("--write", help="write the [estimator.filter.sensor] section to this file")
    c.add_argument("--json", action="store_true")
    c.set_defaults(run=cmd_calibrate)

    t = sub.add_parser("table1", help="the paper's Table 1 experiment")
    t.add_argument("--trials", type=int, default=20)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json", action="store_true")
    t.set_defaults(run=cmd_table1)


def robot_json(data: bytes) -> dict[str, Any]:
    from protocol.robot import RobotMessageError, decode_message

    msg = decode_message(data)
    if isinstance(msg, RobotMessageError):
        return {"robot_error": {"field": msg.field, "reason": msg.reason}}
    return {"robot": jsonable(msg.model_dump(mode="json"))}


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
                obj.update(name=msg.name, fields=jsonable(msg.fields))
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
            obj["fields"] = jsonable(dec.fields)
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


def cmd_replay(args: argparse.Namespace) -> int:
    from gateway.config import ConfigError
    from gateway.tools.replay import replay_journal

    try:
        res = replay_journal(
            Path(args.file), args.estimator, args.config, args.clock_scale,
            Path(args.trajectory_dir) if args.trajectory_dir else None,
        )  # fmt: skip
    except (OSError, ValueError, ConfigError) as exc:
        print(f"zigloc replay: {exc}", file=sys.stderr)
        return EXIT_USAGE
    j = res["journal"]
    if j["skipped_bytes"]:
        print(
            f"zigloc replay: skipped {j['skipped_bytes']} bytes in {j['gaps']} place(s) that were "
            f"not complete records (a torn write, e.g. after kill -9); replayed {j['records']}",
            file=sys.stderr,
        )
    print(json.dumps(res))
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    from gateway.config import ConfigError

    try:
        from gateway.tools.export import export_journal
    except ImportError as exc:
        print(f"zigloc export: {exc.name} missing: pip install 'zigloc[foxglove]'", file=sys.stderr)
        return EXIT_USAGE
    try:
        if Path(args.journal).is_dir():
            from gateway.tools.export import export_dataset

            cfg = eval_config(args.config, None, "mrclam")
            res = export_dataset(Path(args.journal), Path(args.mcap),
                                 args.estimator or "pso-fastslam", cfg, args.duration)  # fmt: skip
        else:
            res = export_journal(
                Path(args.journal), Path(args.mcap), args.estimator, args.config,
                args.clock_scale, raw=args.raw,
            )  # fmt: skip
    except (OSError, ValueError, ConfigError) as exc:
        print(f"zigloc export: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(res))
    return EXIT_OK


def cmd_record(args: argparse.Namespace) -> int:
    from gateway.config import ConfigError, load_config

    try:
        from gateway.tools.record import record
    except ImportError as exc:
        print(f"zigloc record: {exc.name} missing: pip install 'zigloc[foxglove]'", file=sys.stderr)
        return EXIT_USAGE

    url = args.url
    if url is None:
        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            print(f"zigloc record: {exc}", file=sys.stderr)
            return EXIT_USAGE
        if cfg.foxglove is None:
            print("zigloc record: no --url and no [foxglove] listen in the config", file=sys.stderr)
            return EXIT_USAGE
        from gateway.core.addresses import parse_host_port

        host, port = parse_host_port(cfg.foxglove.listen)
        url = f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"
    try:
        res = record(url, Path(args.file), args.seconds)
    except (OSError, ValueError) as exc:
        print(f"zigloc record: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    print(json.dumps(res))
    return EXIT_OK


def _print_result(res: dict[str, Any], as_json: bool) -> None:
    from gateway.tools.evaluate import public

    pub = public(res)
    if as_json:
        print(json.dumps(pub, default=jsonable))
        return
    print(
        f"estimator {pub['estimator']}  particles {pub.get('particles')}  "
        f"steps {pub['steps']}  wall {pub['wall_s']:.2f} s  realtime x{pub['realtime_factor']:.0f}"
    )
    if pub.get("unknown_start"):
        how = "aligned (one rigid 2-D transform of all robots)" if pub["aligned"] else "plain"
        print(f"unknown starts: scored after {pub['scored_after_s']:.0f} s of data, {how}")
    print(
        f"{'robot':>6} {'pos RMSE m':>11} {'head RMSE deg':>14} {'max m':>7} {'NEES':>7}"
        f" {'join s':>7}"
    )
    for rid, m in pub["robots"].items():
        joins = pub.get("joins", {}).get(rid, [])
        first = next((j for j in joins if j["how"] == "joined"), None)
        join = f"{first['time_to_join_s']:>7.1f}" if first else f"{'-':>7}"
        if not m["samples"]:
            print(f"{rid:>6} {'never joined':>11}")
            continue
        print(
            f"{rid:>6} {m['rmse_position_m']:>11.3f} {math.degrees(m['rmse_heading_rad']):>14.2f}"
            f" {m['max_position_m']:>7.2f} {m['nees_mean']:>7.2f} {join}"
        )
    for rid, joins in pub.get("joins", {}).items():
        for j in joins:
            if j["how"] in ("kept", "relocalized"):
                print(f"robot {rid} re-found ({j['how']}) at {j['joined_s']:.1f} s")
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
    from gateway.worlds.sim import SCENARIOS

    if args.scenario not in SCENARIOS:
        print(
            f"zigloc sim: unknown scenario {args.scenario!r}; one of {', '.join(SCENARIOS)}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    res = run_sim(
        args.scenario,
        args.estimator,
        args.robot_count,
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


def eval_config(config: str | None, profile: str | None, default_profile: str) -> Any:
    """The fleet's ``FilterConfig`` for ``zigloc eval``: the profile's (``mrclam`` or
    ``generic``), with a config file's ``[estimator]`` settings on top when given."""
    from gateway.config import EstimatorSettings, load_config
    from gateway.estimator.config import FilterConfig, mrclam_config

    if config is None:
        return mrclam_config() if (profile or default_profile) == "mrclam" else FilterConfig()
    overrides = {"estimator": {"profile": profile}} if profile else {}
    settings: EstimatorSettings = load_config(config, overrides).estimator
    return settings.filter_config()


def cmd_eval(args: argparse.Namespace) -> int:
    from gateway.config import ConfigError
    from gateway.datasets.librsf import LibrsfError
    from gateway.tools.evaluate import run_librsf, run_mrclam
    from gateway.worlds.silence import Silence

    try:
        cfg = eval_config(args.config, args.profile, args.dataset)
    except (OSError, ValueError, ConfigError) as exc:
        print(f"zigloc eval: --config {exc}", file=sys.stderr)
        return EXIT_USAGE
    upd: dict[str, Any] = {"seed": args.seed}
    if args.particles is not None:
        upd["particles"] = args.particles
    if args.no_fusion:
        upd["cooperative"] = False
    cfg = _with_pso(cfg.model_copy(update=upd), args.iterations, args.pso_mode)
    robots = [int(r) for r in args.robots.split(",")] if args.robots else None
    try:
        silences = [Silence.parse(s) for s in args.silence]
    except ValueError as exc:
        print(f"zigloc eval: --silence {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if args.dataset == "librsf":
            gt = args.ground_truth or args.dir.replace("_Input", "_GT")
            if gt == args.dir:
                raise FileNotFoundError(f"{args.dir}: name the ground truth with --ground-truth")
            res = run_librsf(
                args.dir, gt, args.estimator, cfg, args.duration, args.trajectory_dir,
                known_map=args.known_map, unknown_start=args.unknown_start,
            )  # fmt: skip
        else:
            res = run_mrclam(
                args.dir, args.estimator, cfg, robots, args.duration, args.trajectory_dir,
                known_map=args.known_map, unknown_start=args.unknown_start, silences=silences,
                range_only=args.range_only,
            )  # fmt: skip
    except (FileNotFoundError, LibrsfError) as exc:
        print(f"zigloc eval: {exc}", file=sys.stderr)
        return EXIT_USAGE
    _print_result(res, args.json)
    if args.plot:
        from gateway.tools.plots import plot_result

        plot_result(res, args.plot)
    return EXIT_OK


def cmd_calibrate_ranges(args: argparse.Namespace) -> int:
    """``zigloc calibrate --dataset``: the range-only sensor's fit (``calibrate_range``)."""
    from gateway.config import ConfigError
    from gateway.datasets.librsf import LibrsfError
    from gateway.datasets.survey import SurveyError, load_survey
    from gateway.tools.calibrate_range import calibrate_dataset

    try:
        cfg = eval_config(args.config, args.profile, args.dataset)
        survey = load_survey(args.map) if args.map else None
        fits = calibrate_dataset(
            args.dataset, args.journal, cfg, survey, args.passes, use_truth=args.use_truth
        )
    except (OSError, ValueError, ConfigError, SurveyError, LibrsfError) as exc:
        print(f"zigloc calibrate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    fit = fits[-1]
    if args.write:
        Path(args.write).write_text(fit.toml())
    if args.json:
        print(json.dumps({"passes": [f.as_dict() for f in fits], "range_sensor": fit.overrides()}))
        return EXIT_OK
    for i, f in enumerate(fits, 1):
        print(
            f"pass {i}: scale {f.scale_error:+.4f}  bias {f.bias_m:+.3f} m  ({f.n} ranges, "
            f"{f.outliers} dropped)  residual sd {f.residual_sd_before_m:.3f} -> "
            f"{f.residual_sd_after_m:.3f} m"
        )
    print()
    print(fit.toml(), end="")
    if args.write:
        print(f"# written to {args.write}")
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from gateway.config import ConfigError
    from gateway.datasets.survey import SurveyError
    from gateway.tools.calibrate import calibrate

    if args.dataset:
        return cmd_calibrate_ranges(args)
    if not args.map:
        print("zigloc calibrate: --map is required with a journal", file=sys.stderr)
        return EXIT_USAGE
    try:
        fits = calibrate(
            args.journal, args.map, args.config, args.passes, args.profile,
            clock_scale=args.clock_scale,
        )  # fmt: skip
    except (OSError, ValueError, ConfigError, SurveyError) as exc:
        print(f"zigloc calibrate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    fit = fits[-1]
    if args.write:
        Path(args.write).write_text(fit.toml())
    if args.json:
        print(json.dumps({"passes": [asdict(f) for f in fits], "sensor": fit.sensor_overrides()}))
        return EXIT_OK
    for i, f in enumerate(fits, 1):
        print(
            f"pass {i}: k0 {f.k0:+.4f}  k2 {f.k2:+.3f} /rad^2  bias {f.bias_m:+.3f} m  "
            f"({f.n} sightings, {f.outliers} dropped)  range residual sd "
            f"{f.residual_sd_before_m:.3f} -> {f.residual_sd_after_m:.3f} m"
        )
    print("residual sd by range: " + ", ".join(
        f"{lo:g}-{hi:g} m {sd:.3f} (n {n})" for lo, hi, sd, n in fit.bands
    ))  # fmt: skip
    print(f"bearing residual sd {fit.sigma_bearing_rad:.4f} rad\n")
    print(fit.toml(), end="")
    if args.write:
        print(f"# written to {args.write}")
    return EXIT_OK


def cmd_table1(args: argparse.Namespace) -> int:
    from gateway.tools.table1 import print_table, run_table1

    res = run_table1(trials=args.trials, seed=args.seed)
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return EXIT_OK
