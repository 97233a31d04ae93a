"""Foxglove and MCAP recording cost: ``bench/load.py``'s world (N simulated robots, default 50,
10 Hz odometry + 2 Hz observations through the fake coordinator into the real daemon) run
side by side in one process of this script with

1. Foxglove off,
2. ``[foxglove]`` on, no client,
3. on, one client subscribed to every channel (the ``websockets`` library, ws-protocol),
4. on with that client and ``[record] mcap`` recording,

and for each: daemon CPU (% of one core, and against the "off" runs), the output's own CPU
(its worker, recorder and SDK threads from ``/proc``, plus its event-loop time) as a share of
the rest of the daemon's in the same run, frame->pose p50/p99, frames lost, what the client
received and the output's drops. The recording run also gives MCAP bytes per robot-hour.
The modes run interleaved (``--rounds``) so a load change on the machine hits them alike.

Run: ``nice -n 5 .venv/bin/python bench/foxglove_cost.py [--robot-count 50] [--seconds 40]
[--rounds 1]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from load import run_once  # noqa: E402

MODES = ("off", "on, no client", "on, one client", "on, one client, recording")
# The output's threads: its worker, the recorder, and the SDK's (tokio) server threads.
FOXGLOVE_THREADS = ("zigloc-fox", "zigloc-record", "tokio-rt-worker")
TICKS = os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int, names: tuple[str, ...]) -> dict[str, float]:
    """CPU seconds of the threads of ``pid`` whose OS name is one of ``names``, per name."""
    total = dict.fromkeys(names, 0.0)
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            if name not in names:
                continue
            f = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total[name] += (int(f[11]) + int(f[12])) / TICKS
    return total


def daemon_pid(tmp: Path) -> int:
    """The daemon's pid from its ``daemon_started`` log line (written just after its socket)."""
    for _ in range(200):
        for line in (tmp / "daemon.log").read_text().splitlines():
            if '"daemon_started"' in line:
                return int(json.loads(line)["pid"])
        time.sleep(0.05)
    raise RuntimeError("no daemon_started line")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Client(threading.Thread):
    """A Foxglove client on its own thread: subscribes to everything, counts what it gets."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.messages = 0
        self.bytes = 0
        self.stop = threading.Event()

    def run(self) -> None:
        asyncio.run(self._run())

    async def _run(self) -> None:
        import websockets

        for _ in range(100):
            try:
                ws = await websockets.connect(
                    self.url, subprotocols=["foxglove.sdk.v1"], max_size=None
                )
                break
            except OSError:
                await asyncio.sleep(0.2)
        else:
            return
        async with ws:
            n = 0
            while not self.stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    op = json.loads(m)
                    if op["op"] == "advertise":
                        subs = []
                        for c in op["channels"]:
                            n += 1
                            subs.append({"id": n, "channelId": c["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif m[0] == 1:
                    struct.unpack_from("<IQ", m, 1)
                    self.messages += 1
                    self.bytes += len(m)


def run_mode(a: argparse.Namespace, mode: str) -> dict:
    port = _port()
    toml = "" if mode == "off" else f'[foxglove]\nlisten = "127.0.0.1:{port}"\n'
    rec: list[Path] = []
    if "recording" in mode:
        toml += '[record]\nmcap = "RECDIR"\n'

    pids: list[int] = []

    def during(tmp: Path):  # type: ignore[no-untyped-def]
        client = None
        pid = daemon_pid(tmp)
        pids.append(pid)
        threads0 = thread_cpu_s(pid, FOXGLOVE_THREADS)
        if "one client" in mode:
            client = Client(f"ws://127.0.0.1:{port}")
            client.start()

        def finish() -> dict:
            now = thread_cpu_s(pid, FOXGLOVE_THREADS)
            per = {k: now[k] - threads0[k] for k in now}
            out = {"threads_cpu": sum(per.values()), "per_thread": per}
            if client is None:
                return out
            client.stop.set()
            client.join(5)
            return {**out, "messages": client.messages, "bytes": client.bytes}

        return finish

    if "recording" in mode:
        import tempfile

        d = Path(tempfile.mkdtemp(prefix="zigloc-fox-rec-"))
        rec.append(d)
        toml = toml.replace("RECDIR", str(d))
    try:
        r = run_once(a, None, toml, during)
    except subprocess.TimeoutExpired:  # a daemon that did not stop in 20 s: run it again
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        print(f"--- {mode}: the daemon did not stop on SIGTERM; killed, run again", flush=True)
        return run_mode(a, mode)
    if rec:
        r["mcap_bytes"] = sum(f.stat().st_size for f in rec[0].glob("*.mcap"))
    r["load"] = os.getloadavg()[0]  # the machine's 1-minute load average as the run ended
    return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot-count", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--estimator", default="pso-fastslam")
    ap.add_argument("--rounds", type=int, default=1)
    a = ap.parse_args()
    a.synchronized = False
    rows: dict[str, list[dict]] = {m: [] for m in MODES}
    for _ in range(a.rounds):
        for mode in MODES:
            rows[mode].append(run_mode(a, mode))
    print(f"{a.robot_count} robots, {a.seconds:.0f} s world, {a.estimator} x {a.particles}")
    print(
        f"{'mode':<26} {'CPU %':>6} {'vs off':>7} {'own %':>6} {'p50 ms':>7} {'p99 ms':>8} "
        f"{'client msg/s':>12} {'lost':>5} {'dropped':>7} {'own us/msg':>10} {'load':>5}"
    )
    base = sum(r["cpu"] / r["wall"] for r in rows["off"]) / len(rows["off"])
    for mode in MODES:
        for r in rows[mode]:
            feed = r["status"]["counters"]["feed"]
            fox = r["status"]["counters"].get("foxglove", {})
            cpu = r["cpu"] / r["wall"]
            d = r.get("during") or {}
            # The output's own CPU in this run: its threads plus its work on the event loop,
            # as a share of the rest of the daemon's CPU (load on the machine cancels out).
            own = d.get("threads_cpu", 0.0) + fox.get("loop_cpu_us", 0) / 1e6
            share = own / max(r["cpu"] - own, 1e-9)
            rate = d.get("messages", 0) / r["wall"]
            lost = r["fake"]["sent"] - r["status"]["counters"]["registry"]["messages"]
            print(
                f"{mode:<26} {100 * cpu:>6.1f} {100 * (cpu / base - 1):>+6.0f}% "
                f"{100 * share:>5.1f}% {feed.get('latency_p50_ms', 0):>7.2f} "
                f"{feed.get('latency_p99_ms', 0):>8.2f} {rate:>12.0f} {lost:>5} "
                f"{fox.get('dropped', 0):>7} {1e6 * own / max(fox.get('messages', 0), 1):>10.0f} "
                f"{r['load']:>5.1f}"
            )
            if mode != "off":
                per_thread = {k: round(v, 2) for k, v in d.get("per_thread", {}).items()}
                print(f"{'':<26} own CPU s: {per_thread}, "
                      f"event loop {fox.get('loop_cpu_us', 0) / 1e6:.2f}")  # fmt: skip
            if "mcap_bytes" in r:
                per = r["mcap_bytes"] / (a.robot_count * r["wall"] / 3600.0)
                print(
                    f"{'':<26} MCAP {r['mcap_bytes']} bytes in {r['wall']:.0f} s: "
                    f"{per / 1e6:.2f} MB per robot-hour; recorder {fox.get('record')}"
                )


if __name__ == "__main__":
    main()
