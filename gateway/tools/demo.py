"""``zigloc demo``: a fake coordinator with robots, the daemon on it, and a live terminal view.

Both run as real processes (``python -m gateway fake-coordinator`` and ``python -m gateway
run``) talking over a pseudo-terminal; the view is a client of the daemon's socket and of the
fake's control socket (for ground truth). Ctrl-C stops everything.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from gateway.api.client import DaemonClient, DaemonNotRunning
from gateway.fake.coordinator import control

REFRESH_S = 0.5
STARTUP_TIMEOUT_S = 30.0
# Replay speed per simulated world: MRCLAM-sized robots drive ~0.1 m/s, shown 3x faster.
SIM_SPEEDS = {"mrclam-arena": 3.0, "paper-multi": 1.0}
DEMO_SITE = Path(__file__).with_name("demo_site")  # the arena's floor plan and zones


def site_toml(world: str) -> str:
    """The demo hall's ``[site]`` (floor plan and zones) for the arena world, else nothing."""
    if world != "sim:mrclam-arena":
        return ""
    text = (DEMO_SITE / "site.toml").read_text()
    return text.replace(
        'floorplan = "plan.svg"', f"floorplan = {json.dumps(str(DEMO_SITE / 'plan.svg'))}"
    )


def write_survey(path: Path, world: str) -> Path:
    """A surveyed site's landmark file (``[map] landmarks``) for ``world``: its landmarks where
    the world put them (map frame, m), each to 1 mm. Returns ``path``."""
    from gateway.datasets.survey import format_survey
    from gateway.worlds.world import parse_world

    lms = parse_world(world).landmarks
    path.write_text(format_survey({k: (v, 1e-6 * np.eye(2)) for k, v in lms.items()}))
    return path


def _web_port(wanted: int) -> int:
    """``wanted`` if it is free on loopback (0: any), else a free one."""
    for port in (wanted, 0):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise SystemExit("zigloc demo: no free loopback port for the web map")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def write_config(
    path: Path,
    filter_overrides: dict[str, Any],
    estimator: str,
    profile: str = "generic",
    web_port: int | None = None,
    truth_control: Path | None = None,
    survey: Path | None = None,
    foxglove_port: int | None = None,
) -> None:
    """The demo daemon's TOML: estimator, profile, the world's noise, short registry timeouts,
    and the web map (with the fake's true poses as ghosts)."""
    lines = ["[estimator]", f"name = {_toml_value(estimator)}", f"profile = {_toml_value(profile)}"]
    lines.append("")
    if survey is not None:
        lines += ["[map]", f"landmarks = {_toml_value(str(survey))}", ""]
    if web_port is not None:
        lines += ["[web]", f"listen = {_toml_value(f'127.0.0.1:{web_port}')}"]
        if truth_control is not None:
            lines.append(f"truth_control = {_toml_value(str(truth_control))}")
        lines.append("")
    if foxglove_port is not None:
        lines += ["[foxglove]", f"listen = {_toml_value(f'127.0.0.1:{foxglove_port}')}"]
        if truth_control is not None:
            lines.append(f"truth_control = {_toml_value(str(truth_control))}")
        lines.append("")

    def section(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if scalars:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items() if v is not None)
            lines.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                section(f"{prefix}.{k}", v)

    section("estimator.filter", filter_overrides)
    lines += ["[registry]", "stale_after_s = 3.0", "offline_after_s = 15.0", ""]
    path.write_text("\n".join(lines))


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run_demo(args: argparse.Namespace) -> int:
    # A closed terminal (SIGHUP) or a kill (SIGTERM) stops the children like Ctrl-C does.
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-demo-"))
    tty, ctl, sock = tmp / "ttyZIGLOC", tmp / "fake.ctl", tmp / "zigloc.sock"
    world, speed, filter_over, profile = _world_of(args)
    cfg_path = tmp / "zigloc.toml"
    web_port = None if args.no_web else _web_port(args.web_port)
    survey = None
    if args.no_start_poses:
        # No start poses: the site's surveyed landmarks frame the poses (the world's own), so
        # the robots join by search and the errors stay comparable with the truth.
        survey = write_survey(tmp / "hall.csv", world)
    fox_port = None
    if getattr(args, "foxglove_port", None) is not None:
        fox_port = _web_port(args.foxglove_port)
    write_config(cfg_path, filter_over, args.estimator, profile, web_port, ctl, survey, fox_port)
    with cfg_path.open("a") as f:
        f.write("\n" + site_toml(world))
    py = sys.executable
    fake_cmd = _fake_command(args, world, speed, tty, ctl)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    flog = (tmp / "fake.log").open("w")
    dlog = (tmp / "daemon.log").open("w")
    fake = subprocess.Popen(fake_cmd, stdout=flog, stderr=subprocess.STDOUT, env=env)
    daemon = None
    try:
        _wait_for(lambda: tty.exists() and ctl.exists(), "fake coordinator", fake)
        daemon = subprocess.Popen(
            [
                py,
                "-m",
                "gateway",
                "run",
                "--config",
                str(cfg_path),
                "--device",
                str(tty),
                "--socket",
                str(sock),
                "--state-dir",
                str(tmp / "state"),
                "--clock-scale",
                str(speed),
                "--log-format",
                "json",
            ],
            stdout=dlog,
            stderr=subprocess.STDOUT,
            env=env,
        )
        _wait_for(sock.exists, "daemon socket", daemon)
        if web_port is not None:
            print(f"zigloc demo: live map at http://127.0.0.1:{web_port}/", flush=True)
        if fox_port is not None:
            print(f"zigloc demo: Foxglove at ws://127.0.0.1:{fox_port}", flush=True)
        return _view(sock, ctl, args, world, tmp, daemon)
    except KeyboardInterrupt:
        return 0
    finally:
        for p in (daemon, fake):
            if p and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (daemon, fake):
            if p:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        print(f"logs: {tmp}", file=sys.stderr)


def _world_of(args: argparse.Namespace) -> tuple[str, float, dict[str, Any], str]:
    """The demo's world spec, replay speed, filter overrides and estimator profile."""
    if args.mrclam:
        return f"mrclam:{args.mrclam}", args.speed or 5.0, {}, "mrclam"
    from gateway.worlds.sim import scenario_config

    scenario = args.world
    speed = args.speed or SIM_SPEEDS.get(scenario, 1.0)
    over = scenario_config(scenario).model_dump(include={"motion", "sensor", "robot_sensor"})
    return f"sim:{scenario}", speed, over, "generic"


def _fake_command(
    args: argparse.Namespace, world: str, speed: float, tty: Path, ctl: Path
) -> list[str]:
    """The fake coordinator's command line for the demo's world."""
    cmd = [sys.executable, "-m", "gateway", "fake-coordinator", "--world", world]
    cmd += ["--speed", str(speed), "--link", str(tty), "--control", str(ctl)]
    if args.robot_count:
        cmd += ["--robot-count", str(args.robot_count)]
    if args.no_start_poses:  # no motion capture: the robots join by search (mode 1 until then)
        cmd += ["--no-start-poses"]
    if not args.mrclam:
        cmd += ["--loop"]
    return cmd


def _wait_for(cond: Any, what: str, proc: subprocess.Popen[bytes]) -> None:
    t_end = time.monotonic() + STARTUP_TIMEOUT_S
    while not cond():
        if proc.poll() is not None:
            raise SystemExit(f"zigloc demo: {what} exited with {proc.returncode}")
        if time.monotonic() > t_end:
            raise SystemExit(f"zigloc demo: {what} did not come up in {STARTUP_TIMEOUT_S:g} s")
        time.sleep(0.05)


def _view(
    sock: Path,
    ctl: Path,
    args: argparse.Namespace,
    world: str,
    tmp: Path,
    daemon: subprocess.Popen[bytes],
) -> int:
    tty_out = sys.stdout.isatty() and not args.no_view
    t0 = time.monotonic()
    t_end = t0 + args.duration if args.duration else math.inf
    errors: dict[int, list[float]] = {}
    last: dict[str, Any] = {}
    client: DaemonClient | None = None
    while time.monotonic() < t_end:
        if daemon.poll() is not None:
            print(f"zigloc demo: daemon exited with {daemon.returncode}", file=sys.stderr)
            return 1
        try:
            client = client or DaemonClient(str(sock))
            status = client.request("STATUS")
            robots = client.request("ROBOTS")["robots"]
            poses = {p["robot"]: p for p in client.request("POSES")["poses"] if p["mode"] == 3}
            truth = control(ctl, "truth")
        except (DaemonNotRunning, OSError, ValueError):
            client = None
            time.sleep(REFRESH_S)
            continue
        rows = []
        for r in robots:
            rid = r["robot"]
            p = poses.get(rid)
            tr = truth.get("robots", {}).get(str(rid))
            if p and p.get("robot_time") is not None:
                # Score the pose against the truth at the pose's own time, not at "now": an
                # estimate is as old as its reorder hold, and the sim's robots drive 3 m/s.
                with contextlib.suppress(OSError, ValueError):
                    tr = control(ctl, f"truth {p['robot_time']}").get("robots", {}).get(str(rid))
            err = math.hypot(p["x"] - tr[0], p["y"] - tr[1]) if p and tr else None
            if err is not None:
                errors.setdefault(rid, []).append(err)
            rows.append((r, p, err))
        last = {"status": status, "rows": rows}
        if tty_out:
            _render(status, rows, world, time.monotonic() - t0)
        time.sleep(REFRESH_S)
    _summary(last, errors, tmp)
    return 0


def _render(status: dict[str, Any], rows: list[Any], world: str, elapsed: float) -> None:
    c = status["counters"]
    out = [
        "\x1b[H\x1b[J",
        f"zigloc demo — world {world} — {elapsed:.0f} s — Ctrl-C to stop\r\n",
        f"radio: {status['status']}   estimator: {status['estimator']}\r\n",
        f"frames in {c['client'].get('frames_in', 0)}  bad FCS {c['parser'].get('bad_fcs', 0)}"
        f"  lost {c['registry']['lost']}  dup {c['registry']['duplicates']}  queue "
        f"{c['feed']['depth']}  p99 frame->pose {c['feed'].get('latency_p99_ms', 0)} ms\r\n\r\n",
        f"{'robot':>5} {'state':>7} {'LQI':>4} {'RSSI':>6} {'msgs':>6} {'x m':>9} {'y m':>9}"
        f" {'yaw°':>7} {'σxy m':>6} {'err m':>6}\r\n",
    ]
    for r, p, err in rows:
        if p:
            sd = math.sqrt(max(0.0, (p["cov"][0] + p["cov"][4]) / 2))
            pose = f"{p['x']:>9.2f} {p['y']:>9.2f} {math.degrees(p['yaw']):>7.1f} {sd:>6.2f}"
        else:
            pose = f"{'-':>9} {'-':>9} {'-':>7} {'-':>6}"
        e = f"{err:>6.2f}" if err is not None else f"{'-':>6}"
        out.append(
            f"{r['robot']:>5} {r['state']:>7} {r.get('lqi', '-'):>4} "
            f"{r.get('rssi_dbm', '-'):>6} {r['messages']:>6} {pose} {e}\r\n"
        )
    sys.stdout.write("".join(out))
    sys.stdout.flush()


def _summary(last: dict[str, Any], errors: dict[int, list[float]], tmp: Path) -> None:
    rows = last.get("rows", [])
    print("\nzigloc demo summary")
    for r, _, _ in rows:
        e = errors.get(r["robot"], [])
        rmse = math.sqrt(sum(x * x for x in e) / len(e)) if e else float("nan")
        print(
            f"  robot {r['robot']}: {r['messages']} messages, lost {r['lost']}, "
            f"position error RMSE {rmse:.2f} m over {len(e)} samples"
        )
    if not rows:
        print(f"  no robots seen; see the logs in {tmp}")
