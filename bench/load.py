"""Load: N simulated robots (default 50) at 10 Hz odometry + 2 Hz observations, through the
fake coordinator (a pty) into the real daemon process. Reports frames lost (target 0), the
daemon's frame->pose latency p50/p99 (target p99 <= 5 ms), estimator drops, CPU and peak RSS.

Run: ``.venv/bin/python bench/load.py [--robot-count 50] [--seconds 60] [--particles 100]
[--synchronized]`` (robots tick at independent random phases unless ``--synchronized``).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICKS


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot-count", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--estimator", default="pso-fastslam")
    ap.add_argument(
        "--synchronized", action="store_true", help="every robot ticks at the same instants"
    )
    ap.add_argument(
        "--mqtt",
        action="store_true",
        help="also run with the MQTT bridge on (a local Mosquitto), side by side with it off",
    )
    a = ap.parse_args()
    if not a.mqtt:
        report(a, run_once(a, None))
        return
    broker = start_mosquitto(Path(tempfile.mkdtemp(prefix="zigloc-load-mqtt-")))
    try:
        for mqtt in (None, broker[1], None, broker[1]):  # off/on twice, interleaved
            print(f"--- MQTT {'on' if mqtt else 'off'}")
            report(a, run_once(a, mqtt))
    finally:
        broker[0].terminate()
        broker[0].wait(10)


def start_mosquitto(tmp: Path) -> tuple[subprocess.Popen[bytes], str]:
    import shutil
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = tmp / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    p = subprocess.Popen([exe, "-c", str(conf)], stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    return p, f"mqtt://127.0.0.1:{port}"


def run_once(
    a: argparse.Namespace,
    mqtt_url: str | None,
    extra_toml: str = "",
    during: Callable[[Path], Callable[[], dict]] | None = None,
) -> dict:
    """One run. ``during(tmp)`` is called once the daemon is up and returns a function that
    is called when the world has ended; its result is returned under ``"during"``."""
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-load-"))
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    cfg = tmp / "zigloc.toml"
    cfg.write_text(
        f'[estimator]\nname = "{a.estimator}"\nprofile = "generic"\n'
        f"[estimator.filter]\nparticles = {a.particles}\n"
        "[estimator.filter.sensor]\nsigma_range_m = 0.1\nsigma_bearing_rad = 0.02\n"
        + (f'[mqtt]\nurl = "{mqtt_url}"\ngateway_id = "load"\n' if mqtt_url else "")
        + extra_toml
    )
    py = [sys.executable, "-m", "gateway"]
    fake = subprocess.Popen(
        [
            *py,
            "fake-coordinator",
            "--world",
            f"{'load-sync' if a.synchronized else 'load'}:{a.robot_count}",
            "--duration",
            str(a.seconds),
            "--link",
            str(tty),
            "--control",
            str(ctl),
            "--max-addresses",  # a build that knows the whole fleet (stock: 24 devices)
            str(max(a.robot_count, 24)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
    )
    wait(lambda: tty.exists() and ctl.exists(), 120)
    daemon = subprocess.Popen(
        [
            *py,
            "run",
            "--config",
            str(cfg),
            "--device",
            str(tty),
            "--socket",
            str(sock),
            "--state-dir",
            str(tmp / "state"),
            "--log-format",
            "json",
        ],
        stdout=subprocess.DEVNULL,
        stderr=(tmp / "daemon.log").open("w"),
        cwd=ROOT,
    )
    try:
        wait(sock.exists, 60)
        finish = during(tmp) if during else None
        c0 = cpu_s(daemon.pid)
        t0 = time.monotonic()
        wait(lambda: control(ctl, "stats")["finished"], a.seconds + 120)
        extra = finish() if finish else None
        with DaemonClient(str(sock)) as c:
            wait(lambda: c.request("STATUS")["counters"]["feed"]["depth"] == 0, 300)
            st = c.request("STATUS")
        wall = time.monotonic() - t0
        cpu = cpu_s(daemon.pid) - c0
        rss = peak_rss_mb(daemon.pid)
        fk = control(ctl, "stats")
    finally:
        for p in (daemon, fake):
            p.send_signal(signal.SIGTERM)
            p.wait(20)
    return {"status": st, "fake": fk, "cpu": cpu, "wall": wall, "rss": rss, "during": extra}


def report(a: argparse.Namespace, r: dict) -> None:
    st, fk, cpu, wall, rss = r["status"], r["fake"], r["cpu"], r["wall"], r["rss"]
    reg, feed = st["counters"]["registry"], st["counters"]["feed"]
    print(
        f"{a.robot_count} robots{' (synchronized)' if a.synchronized else ''}, {a.seconds:.0f} s, "
        f"{a.estimator} x {a.particles} particles"
    )
    print(
        f"frames sent by the fake {fk['sent']}, received as robot messages {reg['messages']}, "
        f"lost {fk['sent'] - reg['messages']} (sequence gaps {reg['lost']})"
    )
    print(
        f"frame->pose latency p50 {feed.get('latency_p50_ms')} ms, p99 "
        f"{feed.get('latency_p99_ms')} ms; estimator drops: observations "
        f"{feed['dropped_observations']}, odometry {feed['dropped_odometry']}; "
        f"max queue {feed['max_queue_depth']}"
    )
    print(
        f"daemon CPU {cpu:.1f} s over {wall:.1f} s wall ({100 * cpu / wall:.0f} % of one core), "
        f"peak RSS {rss:.0f} MB"
    )
    if "mqtt" in st["counters"]:
        m = st["counters"]["mqtt"]
        print(
            f"MQTT published {m['published']} ({m['published'] / wall:.0f}/s), dropped "
            f"{m['publish_dropped']}, connected {m['connected']}"
        )


if __name__ == "__main__":
    main()
