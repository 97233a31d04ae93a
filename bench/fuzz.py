"""Fuzz a real daemon through every door hostile input comes through (seeded; ``--seed``):

- robot messages: 10^5 radio payloads through the real pipeline (no daemon);
- socket API: 10^5 lines over one connection;
- MQTT: 10^5 requests through a real Mosquitto (deep ``[`` x 10^5, 1 MB strings, garbage,
  deep transactions, unknown names), pipelined: up to ``--window`` requests in flight, each
  reply matched by its topic and, where the request carries one, its transaction id;
- web map and metrics listeners: overlong request lines and headers, slow headers (slowloris),
  many connections at once.

Prints what went in and what came out; exit status 1 if an input was not answered or
accounted for, the daemon died or logged a traceback or a non-JSON line, or an output (socket,
MQTT, web map, metrics) did not answer at the end.

Run: ``.venv/bin/python bench/fuzz.py [--inputs 100000] [--mqtt 100000] [--seed 0]
[--parts robot,socket,mqtt,web]`` (``mqtt`` needs mosquitto).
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
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.logs import setup_logging  # noqa: E402
from gateway.tools.fuzz import fuzz_robot_messages, fuzz_socket  # noqa: E402

GATEWAY = "fz"
REQ = f"zigloc/{GATEWAY}/bridge/request/"
RESP = f"zigloc/{GATEWAY}/bridge/response/"
NAMES = ["health_check", "robots", "map", "snapshot", "reboot", "x" * 40]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mqtt_request(rng: random.Random, tx: int) -> tuple[str, bytes, int | None]:
    """One request from the families an attacker would send: (name, payload, the transaction
    id its reply must echo, or None when the request cannot be read)."""
    name = rng.choice(NAMES)
    kind = rng.randrange(8)
    if kind == 0:
        return name, b"[" * rng.choice([1000, 50_000, 100_000]), None  # deep
    if kind == 1:
        size = rng.choice([70_000, 1_000_000])  # huge: over the 64 KiB limit
        return name, b'{"transaction":%d,"a":"' % tx + b"x" * size + b'"}', None
    if kind == 2:
        return name, rng.randbytes(rng.randrange(1, 200)), None  # garbage
    if kind == 3:
        return name, b'{"transaction": ' + b"[" * 50 + b"]" * 50 + b"}", None
    if kind == 4:
        return name, b'{"transaction":%d,"a":' % tx + b'{"a":' * 3000 + b"1" + b"}" * 3001, None
    return name, json.dumps({"transaction": tx}).encode(), tx


def fuzz_mqtt(port: int, n: int, seed: int, window: int) -> dict[str, object]:
    """Send ``n`` requests with at most ``window`` unanswered at a time. Every request gets
    exactly one reply on ``response/<name>``; a readable transaction is echoed once."""
    import paho.mqtt.client as paho

    rng = random.Random(seed)
    cond = threading.Condition()
    sent_by_name: Counter[str] = Counter()
    got_by_name: Counter[str] = Counter()
    tx_sent: set[int] = set()
    tx_got: Counter[object] = Counter()
    errors = 0

    def on_message(c: object, u: object, msg: paho.MQTTMessage) -> None:
        nonlocal errors
        r = json.loads(msg.payload)
        with cond:
            got_by_name[msg.topic.removeprefix(RESP)] += 1
            errors += r["status"] == "error"
            if r.get("transaction") is not None:
                tx_got[r["transaction"]] += 1
            cond.notify_all()

    def answered() -> int:
        return sum(got_by_name.values())

    c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"fuzz-{time.time_ns()}")
    c.on_message = on_message
    c.max_inflight_messages_set(window)
    c.connect("127.0.0.1", port)
    c.subscribe(RESP + "#", qos=1)
    c.loop_start()
    stalled = False
    try:
        for i in range(n):
            name, payload, tx = mqtt_request(rng, i)
            with cond:
                if not cond.wait_for(lambda i=i: i - answered() < window, 60):
                    stalled = True
                    break
                sent_by_name[name] += 1
                if tx is not None:
                    tx_sent.add(tx)
            c.publish(REQ + name, payload, qos=1)
        with cond:
            cond.wait_for(lambda: answered() >= sum(sent_by_name.values()), 120)
        c.publish(REQ + "health_check", b'{"transaction": "final"}', qos=1)
        with cond:
            final = cond.wait_for(lambda: tx_got["final"] == 1, 60)
    finally:
        c.loop_stop()
        c.disconnect()
    got_by_name["health_check"] -= 1  # the final request
    return {
        "requests": sum(sent_by_name.values()),
        "replies": answered(),
        "error_replies": errors,
        "replies_match_requests_per_topic": got_by_name == sent_by_name and not stalled,
        "transactions": len(tx_sent),
        "transactions_answered_once": all(tx_got[t] == 1 for t in tx_sent),
        "final_ok": final,
    }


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


def fuzz_http(addr: tuple[str, int], seed: int) -> dict[str, int]:
    """200 overlong request lines / headers (each must get a 4xx), 100 slowloris connections
    (each must be closed by the header timeout), 500 requests from 100 threads (each must get
    an HTTP answer: a page or 503 over the connection cap)."""
    rng = random.Random(seed)
    out = dict.fromkeys(
        ("long_lines", "answered_4xx", "slow", "slow_closed", "many", "answered"), 0
    )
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


def http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status == 200
    except OSError:
        return False


def start_broker(tmp: Path) -> tuple[subprocess.Popen[bytes], int]:
    port = free_port()
    (tmp / "mosquitto.conf").write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
    )
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    broker = subprocess.Popen([exe, "-c", str(tmp / "mosquitto.conf")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    return broker, port


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", type=int, default=100_000, help="robot messages, socket lines")
    ap.add_argument("--mqtt", type=int, default=100_000, help="MQTT requests")
    ap.add_argument("--window", type=int, default=100, help="MQTT requests in flight")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", default="robot,socket,mqtt,web")
    a = ap.parse_args()
    parts = set(a.parts.split(","))
    setup_logging("error")
    ok = True
    if "robot" in parts:
        t0 = time.monotonic()
        rep = fuzz_robot_messages(a.inputs, a.seed)
        print(f"robot messages: {rep} ({time.monotonic() - t0:.1f} s)")
        ok &= rep["accounted"] == rep["inputs"]
    if not parts & {"socket", "mqtt", "web"}:
        return 0 if ok else 1
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-fuzz-"))
    broker, mport = start_broker(tmp) if "mqtt" in parts else (None, 0)
    wport, pport = free_port(), free_port()
    cfg = tmp / "zigloc.toml"
    cfg.write_text(
        (f'[mqtt]\nurl = "mqtt://127.0.0.1:{mport}"\ngateway_id = "{GATEWAY}"\n' if broker else "")
        + f'[web]\nlisten = "127.0.0.1:{wport}"\nheader_timeout_s = 5.0\n'
        + f'[metrics]\nlisten = "127.0.0.1:{pport}"\nheader_timeout_s = 5.0\n'
    )
    sock, log = tmp / "zigloc.sock", tmp / "daemon.log"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "gateway", "run", "--config", str(cfg), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--device", str(tmp / "none"), "--log-format",
         "json"],
        stdout=subprocess.DEVNULL, stderr=log.open("w"), cwd=ROOT,
    )  # fmt: skip
    try:
        wait(sock.exists, 90, "socket")
        if "socket" in parts:
            t0 = time.monotonic()
            rep = fuzz_socket(sock, a.inputs, a.seed)
            print(f"socket API: {rep} ({time.monotonic() - t0:.1f} s)")
            ok &= rep["replies"] >= rep["non_blank"]
        if broker is not None:
            wait(lambda: '"mqtt_connected"' in log.read_text(), 90, "mqtt connected")
            t0 = time.monotonic()
            rep = fuzz_mqtt(mport, a.mqtt, a.seed, a.window)
            print(f"mqtt: {rep} ({time.monotonic() - t0:.1f} s)")
            ok &= all(rep[k] for k in ("replies_match_requests_per_topic",
                                       "transactions_answered_once", "final_ok"))  # fmt: skip
        if "web" in parts:
            for what, port in (("web map", wport), ("metrics", pport)):
                t0 = time.monotonic()
                rep = fuzz_http(("127.0.0.1", port), a.seed)
                print(f"{what}: {rep} ({time.monotonic() - t0:.1f} s)")
                ok &= rep["answered_4xx"] == rep["long_lines"]
                ok &= rep["slow_closed"] == rep["slow"] and rep["answered"] == rep["many"]
        answering = {
            "socket": DaemonClient(str(sock)).request("STATUS").get("class") == "STATUS",
            "web map": http_ok(f"http://127.0.0.1:{wport}/"),
            "metrics": http_ok(f"http://127.0.0.1:{pport}/metrics"),
        }
        if broker is not None:
            answering["mqtt"] = bool(fuzz_mqtt(mport, 0, a.seed, 1)["final_ok"])
        print(f"answering at the end: {answering}")
        ok &= all(answering.values())
        text = log.read_text()
        lines = text.splitlines()
        non_json = sum(not line.startswith("{") for line in lines)
        alive = daemon.poll() is None
        print(f"daemon alive: {alive}; tracebacks logged: {text.count('Traceback')}; "
              f"non-JSON log lines: {non_json} of {len(lines)}")  # fmt: skip
        ok &= alive and non_json == 0 and "Traceback" not in text
    finally:
        daemon.terminate()
        daemon.wait(30)
        if broker is not None:
            broker.terminate()
            broker.wait(10)
    print("fuzz: ok" if ok else "fuzz: FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
