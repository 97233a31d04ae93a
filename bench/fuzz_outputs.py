"""Fuzz the outputs of a real daemon: MQTT requests (deep and huge JSON, garbage, unknown names)
through a real Mosquitto, and the web map's listener (overlong lines and headers, slow headers,
many connections). Prints what went in and what came out; exit status 1 if the daemon logged a
traceback or non-JSON line, died, or an output did not answer at the end.

Run: ``.venv/bin/python bench/fuzz_outputs.py [--mqtt 100000] [--seed 0]`` (needs mosquitto).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import paho.mqtt.client as paho

ROOT = Path(__file__).resolve().parents[1]
REQ = "zigloc/fz/bridge/request/"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(cond, timeout: float) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.1)
    return False


def payloads(rng: random.Random) -> tuple[str, bytes]:
    """One request: (name, payload), from the families an attacker would send."""
    name = rng.choice(["health_check", "robots", "map", "snapshot", "reboot", "x" * 40])
    kind = rng.randrange(8)
    if kind == 0:
        return name, b"[" * rng.choice([1000, 50_000, 100_000])  # deep
    if kind == 1:
        return name, b'{"a":"' + b"x" * rng.choice([70_000, 1_000_000]) + b'"}'  # huge
    if kind == 2:
        return name, rng.randbytes(rng.randrange(1, 200))  # garbage
    if kind == 3:
        return name, b'{"transaction": ' + b"[" * 50 + b"]" * 50 + b"}"
    if kind == 4:
        return name, b'{"a":' * 3000 + b"1" + b"}" * 3000
    return name, json.dumps({"transaction": rng.randrange(10**6)}).encode()


def fuzz_mqtt(port: int, n: int, seed: int) -> dict[str, int]:
    rng = random.Random(seed)
    replies: list[dict] = []
    lock = threading.Lock()

    def on_message(c, u, msg) -> None:
        with lock:
            replies.append(json.loads(msg.payload))

    c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"fuzz-{time.time_ns()}")
    c.on_message = on_message
    c.connect("127.0.0.1", port)
    c.subscribe("zigloc/fz/bridge/response/#", qos=1)
    c.loop_start()
    try:
        for _ in range(n):
            name, payload = payloads(rng)
            c.publish(REQ + name, payload, qos=1).wait_for_publish(30)
        c.publish(REQ + "health_check", b'{"transaction": "final"}', qos=1)
        final = wait(lambda: any(r.get("transaction") == "final" for r in list(replies)), 120)
    finally:
        c.loop_stop()
        c.disconnect()
    errors = sum(r["status"] == "error" for r in replies)
    return {"requests": n, "replies": len(replies), "error_replies": errors, "final_ok": final}


def exchange(addr: tuple[str, int], data: bytes, timeout: float = 30.0) -> bytes:
    try:
        with socket.create_connection(addr, timeout=timeout) as s:
            s.sendall(data)
            out = b""
            while chunk := s.recv(65536):
                out += chunk
            return out
    except OSError as exc:
        return type(exc).__name__.encode()


def fuzz_web(addr: tuple[str, int], seed: int) -> dict[str, int]:
    rng = random.Random(seed)
    out = {
        "long_lines": 0,
        "answered_4xx": 0,
        "slow": 0,
        "slow_closed": 0,
        "many": 0,
        "answered": 0,
    }
    for _ in range(200):
        big = b"a" * rng.randrange(9000, 100_000)
        req = rng.choice([b"GET /" + big + b" HTTP/1.1\r\n\r\n",
                          b"GET / HTTP/1.1\r\nX: " + big + b"\r\n\r\n"])  # fmt: skip
        reply = exchange(addr, req)
        out["long_lines"] += 1
        out["answered_4xx"] += reply[9:10] == b"4"
    slow = []
    for _ in range(100):
        s = socket.create_connection(addr, timeout=60)
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
        slow.append(s)
    for s in slow:
        out["slow"] += 1
        try:
            s.recv(100)
            out["slow_closed"] += 1
        except ConnectionResetError:
            out["slow_closed"] += 1
        except TimeoutError:
            pass
        s.close()
    get = b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    with ThreadPoolExecutor(100) as ex:
        for reply in ex.map(lambda _: exchange(addr, get), range(500)):
            out["many"] += 1
            out["answered"] += reply.startswith(b"HTTP/1.")
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mqtt", type=int, default=100_000, help="MQTT requests")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-fuzz-outputs-"))
    mport, wport = free_port(), free_port()
    (tmp / "mosquitto.conf").write_text(
        f"listener {mport} 127.0.0.1\nallow_anonymous true\npersistence false\n"
    )
    broker = subprocess.Popen([shutil.which("mosquitto") or "/usr/sbin/mosquitto", "-c",
                               str(tmp / "mosquitto.conf")], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    cfg = tmp / "zigloc.toml"
    cfg.write_text(f'[mqtt]\nurl = "mqtt://127.0.0.1:{mport}"\ngateway_id = "fz"\n'
                   f'[web]\nlisten = "127.0.0.1:{wport}"\nheader_timeout_s = 5.0\n')  # fmt: skip
    sock = tmp / "zigloc.sock"
    log = tmp / "daemon.log"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "gateway", "run", "--config", str(cfg), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--device", str(tmp / "none"), "--log-format",
         "json"],
        stdout=subprocess.DEVNULL, stderr=log.open("w"), cwd=ROOT,
    )  # fmt: skip
    ok = True
    try:
        wait(lambda: '"mqtt_connected"' in log.read_text(), 90)
        t0 = time.monotonic()
        rep = fuzz_mqtt(mport, a.mqtt, a.seed)
        print(f"mqtt: {rep} ({time.monotonic() - t0:.1f} s)")
        ok &= bool(rep["final_ok"])
        t0 = time.monotonic()
        rep = fuzz_web(("127.0.0.1", wport), a.seed)
        print(f"web: {rep} ({time.monotonic() - t0:.1f} s)")
        ok &= rep["answered_4xx"] == rep["long_lines"] and rep["slow_closed"] == rep["slow"]
        ok &= rep["answered"] == rep["many"]
        with urllib.request.urlopen(f"http://127.0.0.1:{wport}/", timeout=30) as r:
            ok &= r.status == 200
        text = log.read_text()
        lines = text.splitlines()
        non_json = sum(not line.startswith("{") for line in lines)
        print(f"daemon alive: {daemon.poll() is None}; tracebacks: {text.count('Traceback')}; "
              f"non-JSON log lines: {non_json} of {len(lines)}")  # fmt: skip
        ok &= daemon.poll() is None and non_json == 0 and "Traceback" not in text
    finally:
        daemon.terminate()
        daemon.wait(30)
        broker.terminate()
        broker.wait(10)
    print("fuzz outputs: ok" if ok else "fuzz outputs: FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
