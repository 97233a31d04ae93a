"""The web map under load: 50 robots (``load:50``), the daemon's p99 frame->pose with no
browser, with five headless Chromium pages, and with five plain WebSocket clients (the daemon's
own cost without five renderers on the same two cores), side by side in one run (interleaved
twice), and what the pages did: frames drawn per second and WebSocket objects per second.

On this 2-core machine the daemon and the fake coordinator are pinned to CPU 0 and the browsers
(or clients) to CPU 1 in every run, so five Chromium renderers do not take the daemon's core;
on a gateway the browsers run on the operators' machines.

Run: ``.venv/bin/python bench/web.py [--robot-count 50] [--seconds 40] [--browsers 5]``.
Needs Debian's chromium and chromium-driver (``scripts/system-packages.sh``).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import sys
import threading
import time
from pathlib import Path

import aiohttp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from load import report, run_once  # noqa: E402

from tests.test_web import browser  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WsClients:
    """``n`` plain WebSocket clients reading ``/ws`` on a thread of their own."""

    def __init__(self, n: int, url: str) -> None:
        self.count = [0] * n
        self.stop = False
        self.t = threading.Thread(target=lambda: asyncio.run(self._run(n, url)), daemon=True)
        self.t.start()

    async def _run(self, n: int, url: str) -> None:
        async def one(i: int) -> None:
            async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
                while not self.stop:
                    try:
                        msg = await asyncio.wait_for(ws.receive(), 0.5)
                    except TimeoutError:
                        continue
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        self.count[i] += msg.data.count('"class"')

        await asyncio.gather(*(one(i) for i in range(n)))

    def close(self) -> None:
        self.stop = True
        self.t.join(5)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot-count", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--browsers", type=int, default=5)
    a = ap.parse_args()
    a.estimator, a.synchronized = "pso-fastslam", False
    cpus = sorted(os.sched_getaffinity(0))
    daemon_cpu, client_cpu = {cpus[0]}, {cpus[-1]}
    n = a.browsers
    for kind in ("none", "browsers", "websockets", "none", "browsers", "websockets"):
        port = free_port()
        os.sched_setaffinity(0, daemon_cpu)  # the fake and the daemon inherit it

        def during(tmp: Path, kind: str = kind, port: int = port):
            os.sched_setaffinity(0, client_cpu)  # browsers and clients inherit this
            pages, ws = [], None
            if kind == "browsers":
                for _ in range(n):
                    b = browser()
                    b.get(f"http://127.0.0.1:{port}/")
                    pages.append(b)
            elif kind == "websockets":
                ws = WsClients(n, f"http://127.0.0.1:{port}/ws")
            time.sleep(3)  # connected, past the first full state
            t0 = time.monotonic()
            s0 = [b.execute_script("return [zigloc.frames, zigloc.messages]") for b in pages]
            w0 = list(ws.count) if ws else []

            def finish() -> dict:
                dt = time.monotonic() - t0
                s1 = [b.execute_script("return [zigloc.frames, zigloc.messages]") for b in pages]
                for b in pages:
                    b.quit()
                out: dict = {"seconds": dt}
                if pages:
                    out["fps"] = [(y[0] - x[0]) / dt for x, y in zip(s0, s1, strict=True)]
                    out["objects_per_s"] = [(y[1] - x[1]) / dt for x, y in zip(s0, s1, strict=True)]
                if ws:
                    out["objects_per_s"] = [(y - x) / dt for x, y in zip(w0, ws.count, strict=True)]
                    ws.close()
                return out

            return finish

        label = {"none": "no client", "browsers": f"{n} browsers", "websockets": f"{n} websockets"}
        print(f"--- web map, {label[kind]}")
        r = run_once(a, None, f'[web]\nlisten = "127.0.0.1:{port}"\n', during)
        report(a, r)
        d = r["during"] or {}
        if "fps" in d:
            print(f"pages: {min(d['fps']):.1f}-{max(d['fps']):.1f} frames/s drawn")
        if "objects_per_s" in d:
            o = d["objects_per_s"]
            print(
                f"each client received {min(o):.0f}-{max(o):.0f} objects/s"
                f" over {d['seconds']:.0f} s"
            )
        web = r["status"]["counters"].get("web", {})
        print(f"web: sent {web.get('messages_sent')} objects, dropped {web.get('dropped')}")


if __name__ == "__main__":
    main()
