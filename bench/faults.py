"""Fault soak: the demo world through the real daemon while the fake coordinator's port is
unplugged and the coordinator reset at random times, side by side with the same run without
faults. Reports each fault's recovery time (the port back / reset -> radio running again),
messages lost against what the radio dropped, and the position error and NEES against the
fake's truth (at each pose's own time) before, during and after the faults.

Run: ``.venv/bin/python bench/faults.py [--faults 20] [--world sim:mrclam-arena]
[--speed 3] [--seconds-after 30] [--seed 0]``. ``--faults 100`` is the long soak.
"""

from __future__ import annotations

import argparse
import math
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402
from gateway.tools.demo import write_config  # noqa: E402
from gateway.worlds.sim import scenario_config  # noqa: E402

SAMPLE_S = 0.5


def scores(c: DaemonClient, ctl: Path) -> list[tuple[float, float]]:
    """(position error m, NEES of x-y) per robot, against the truth at each pose's time."""
    out = []
    for p in c.request("POSES")["poses"]:
        if "robot_time" not in p:
            continue
        tr = control(ctl, f"truth {p['robot_time']}")["robots"].get(str(p["robot"]))
        if not tr:
            continue
        ex, ey = p["x"] - tr[0], p["y"] - tr[1]
        a, b, d = p["cov"][0], p["cov"][1], p["cov"][4]
        det = a * d - b * b
        nees = (d * ex * ex - 2 * b * ex * ey + a * ey * ey) / det if det > 0 else math.inf
        out.append((math.hypot(ex, ey), nees))
    return out


def run(a: argparse.Namespace, faults: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-faults-"))
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    cfg = tmp / "z.toml"
    # The demo's configuration for a simulated world (its noise; no MRCLAM range calibration).
    scenario = a.world.removeprefix("sim:")
    over = scenario_config(scenario).model_dump(include={"motion", "sensor", "robot_sensor"})
    write_config(cfg, over, "pso-fastslam", "generic")
    cfg.write_text(cfg.read_text() + "\n[radio]\nping_interval_s = 2.0\n")
    py = [sys.executable, "-m", "gateway"]
    fake = subprocess.Popen(
        [*py, "fake-coordinator", "--world", a.world, "--speed", str(a.speed),
         "--duration", str(a.world_seconds), "--loop",
         "--link", str(tty), "--control", str(ctl), "--seed", str(a.seed)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    wait(lambda: tty.exists() and ctl.exists(), 120, "fake")
    daemon = subprocess.Popen(
        [*py, "run", "--config", str(cfg), "--device", str(tty), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--clock-scale", str(a.speed), "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    rng = random.Random(a.seed)
    phases: dict[str, list[tuple[float, float]]] = {"before": [], "during": [], "after": []}
    recoveries: list[float] = []
    try:
        wait(sock.exists, 60, "socket")
        c = DaemonClient(str(sock))
        wait(lambda: c.request("STATUS")["phase"] == "running", 60, "running")
        wait(lambda: len(c.request("POSES")["poses"]) >= 3, 60, "poses")

        def sample(phase: str, seconds: float) -> None:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                phases[phase] += scores(c, ctl)
                time.sleep(SAMPLE_S)

        sample("before", a.seconds_before)
        for _ in range(faults):
            kind = "reset" if rng.random() < 0.3 else "unplug"
            sample("during", rng.uniform(0.5, 3.0))
            link0 = c.request("STATUS")["counters"]["link"]
            key = "port_lost" if kind == "unplug" else "resets_seen"

            def noticed(c: DaemonClient = c, n: int = link0[key], key: str = key) -> bool:
                return c.request("STATUS")["counters"]["link"][key] > n

            if kind == "unplug":
                control(ctl, "unplug 1")
                t0 = time.monotonic() + 1.0  # the port returns after 1 s
            else:
                control(ctl, "reset")
                t0 = time.monotonic()
            wait(noticed, 30, f"{kind} noticed")
            while True:
                try:
                    c.close()
                    c = DaemonClient(str(sock))
                    if c.request("STATUS")["phase"] == "running":
                        break
                except OSError:
                    pass
                time.sleep(0.05)
            recoveries.append(max(0.0, time.monotonic() - t0))
        sample("after", a.seconds_after)
        st = c.request("STATUS")
        fk = control(ctl, "stats")
        alive = daemon.poll() is None
        c.close()
    finally:
        for p in (daemon, fake):
            p.send_signal(signal.SIGTERM)
            p.wait(20)
    return {"phases": phases, "recoveries": recoveries, "status": st, "fake": fk, "alive": alive}


def summary(label: str, r: dict) -> None:
    print(f"--- {label}")
    for ph, xs in r["phases"].items():
        if not xs:
            continue
        err = [e for e, _ in xs]
        nees = [n for _, n in xs if math.isfinite(n)]
        rmse = math.sqrt(sum(e * e for e in err) / len(err))
        print(
            f"{ph:>7}: position RMSE {rmse:.3f} m, max {max(err):.2f} m, "
            f"median NEES {statistics.median(nees):.1f} ({len(err)} samples)"
        )
    rec = r["recoveries"]
    if rec:
        print(
            f"recovery: median {statistics.median(rec):.2f} s, max {max(rec):.2f} s, n {len(rec)}"
        )
    reg, fk = r["status"]["counters"]["registry"], r["fake"]
    print(
        f"messages: sent {fk['sent']}, received {reg['messages']}, sequence gaps {reg['lost']}, "
        f"dropped by the radio {fk.get('dropped_radio', 0)}; daemon alive: {r['alive']}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faults", type=int, default=20)
    ap.add_argument("--world", default="sim:mrclam-arena")
    ap.add_argument("--speed", type=float, default=3.0)
    ap.add_argument("--seconds-before", type=float, default=20.0)
    ap.add_argument("--seconds-after", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--world-seconds",
        type=float,
        default=1200.0,
        help="world length: a looping world's restart teleports every robot (a kidnapping, "
        "not a radio fault), so the run must end before it",
    )
    a = ap.parse_args()
    clean = run(a, 0)
    faulty = run(a, a.faults)
    summary("no faults", clean)
    summary(f"{a.faults} faults (unplug 1 s / coordinator reset)", faulty)
    after_clean = [e for e, _ in clean["phases"]["after"]]
    after_faulty = [e for e, _ in faulty["phases"]["after"]]
    if after_clean and after_faulty:
        rc = math.sqrt(sum(e * e for e in after_clean) / len(after_clean))
        rf = math.sqrt(sum(e * e for e in after_faulty) / len(after_faulty))
        print(f"after the faults / without: {rf / rc:.2f}x position RMSE")


if __name__ == "__main__":
    main()
