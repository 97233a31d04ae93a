"""The web map's HTTP listener under hostile clients, against a real daemon: an overlong request
line, slow headers (slowloris) and more connections than the cap. Every answer is HTTP, every
log line is JSON, and the page is served at the end."""

from __future__ import annotations

import json
import re
import socket
import time
import urllib.request

from tests.conftest import Rig, wait_for


def web_daemon(rig: Rig, extra: str = "") -> tuple[str, int]:
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n"
        '[serial]\nreconnect_max_s = 1.0\n[web]\nlisten = "127.0.0.1:0"\n' + extra
    )
    rig.start_fake("--world", "sim:paper-multi", "--robot-count", "3", "--loop")
    rig.start_daemon("--estimator", "dead-reckoning", config=cfg)
    rig.wait_running()
    url = wait_for(lambda: re.search(r'"web": "http://([0-9.]+):([0-9]+)/"', rig.daemon.text()),
                   20, "address")  # fmt: skip
    return url.group(1), int(url.group(2))


def exchange(addr: tuple[str, int], request: bytes, timeout: float = 10.0) -> bytes:
    with socket.create_connection(addr, timeout=timeout) as s:
        s.sendall(request)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


def json_lines_only(text: str) -> None:
    for line in text.splitlines():
        assert isinstance(json.loads(line), dict), line


def test_an_overlong_request_line_is_answered_400_and_logged_as_json(rig: Rig) -> None:
    addr = web_daemon(rig)
    for _ in range(3):
        reply = exchange(addr, b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
        assert re.match(rb"HTTP/1\.[01] 400 ", reply), reply[:80]
    reply = exchange(
        addr, b"GET / HTTP/1.1\r\nHost: x\r\n" + b"X-Big: " + b"b" * 9000 + b"\r\n\r\n"
    )
    assert re.match(rb"HTTP/1\.[01] 4", reply), reply[:80]
    with urllib.request.urlopen(f"http://{addr[0]}:{addr[1]}/", timeout=10) as r:
        assert r.status == 200
    time.sleep(0.5)
    json_lines_only(rig.daemon.text())


def test_slow_headers_time_out_and_connections_are_capped(rig: Rig) -> None:
    addr = web_daemon(rig, "max_connections = 8\nheader_timeout_s = 3.0\n")
    slow = []
    for _ in range(100):  # slowloris: a request begun, never finished
        s = socket.create_connection(addr, timeout=20)
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
        slow.append(s)
    t0 = time.monotonic()
    answers = []
    for s in slow:
        try:
            answers.append(s.recv(200))
        except ConnectionResetError:
            answers.append(b"reset")
        s.close()
    assert time.monotonic() - t0 < 15  # none of them stays open
    busy = [a for a in answers if a.startswith(b"HTTP/1.1 503")]
    timed_out = [a for a in answers if a in (b"", b"reset")]
    assert len(busy) == 92 and len(timed_out) == 8, (len(busy), len(timed_out))
    st = rig.request("STATUS")["counters"]["web"]["listener"]
    assert st["header_timeouts"] == 8 and st["rejected"] == 92 and st["open"] == 0
    with urllib.request.urlopen(f"http://{addr[0]}:{addr[1]}/", timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    json_lines_only(rig.daemon.text())
