"""``/metrics`` of real daemons on fake coordinators, scraped over HTTP and parsed with
prometheus_client's parser: held robots, and a listener under load and slow clients."""

from __future__ import annotations

import asyncio
import contextlib
import re
import socket
import time
import urllib.error
import urllib.request
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import Rig, control, wait_for


def metrics_daemon(rig: Rig, extra: str = "", *world: str) -> str:
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n"
        '[serial]\nreconnect_max_s = 1.0\n[metrics]\nlisten = "127.0.0.1:0"\n' + extra
    )
    rig.start_fake(*(world or ("--world", "sim:paper-multi", "--robot-count", "3", "--loop")))
    rig.start_daemon("--estimator", "dead-reckoning", config=cfg)
    rig.wait_running()
    return wait_for(
        lambda: re.search(r'"metrics": "([0-9.]+:[0-9]+)"', rig.daemon.text()), 20, "address"
    ).group(1)


def scrape_text(addr: str, timeout: float = 10.0) -> str:
    with urllib.request.urlopen(f"http://{addr}/metrics", timeout=timeout) as r:
        assert r.status == 200
        return r.read().decode()


def samples(text: str) -> list[Any]:
    return [s for f in text_string_to_metric_families(text) for s in f.samples]


def test_a_held_robot_shows_no_fix_and_every_other_series_stays(rig: Rig) -> None:
    """Robots whose hellos have no start pose are held (mode 1, no ``cov``): the scrape is
    answered, ``zigloc_robot_fix`` says mode 1 for them and their sigma is left out."""
    addr = metrics_daemon(
        rig, "", "--world", "sim:paper-multi", "--robot-count", "3", "--no-start-poses"
    )
    held = wait_for(
        lambda: [p["robot"] for p in rig.request("POSES")["poses"] if p["mode"] == 1] or None,
        30,
        "a held robot",
    )
    try:
        text = scrape_text(addr)
    except urllib.error.HTTPError as exc:
        raise AssertionError(f"/metrics answered {exc.code}") from None
    got = samples(text)
    fix = {
        (s.labels["robot"], s.labels["mode"]): s.value for s in got if s.name == "zigloc_robot_fix"
    }
    for rid in held:
        assert fix[(str(rid), "1")] == 1.0 and fix[(str(rid), "3")] == 0.0
    sd = {s.labels["robot"] for s in got if s.name == "zigloc_robot_position_sd_meters"}
    assert not sd & {str(r) for r in held}
    names = {s.name for s in got}
    for name in ("zigloc_robot_lqi", "zigloc_robot_state", "zigloc_frames_in_total",
                 "zigloc_estimator_queue_depth", "zigloc_socket_clients",
                 "zigloc_estimator_newest_first_total"):  # fmt: skip
        assert name in names, name
    assert control(rig.ctl, "stats")  # the fake is still serving


def threads_of(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("Threads:")).split()[1])


async def _scrape_all(addr: str, n: int, timeout: float) -> list[int | str]:
    """``n`` scrapes at once, each on its own connection: the HTTP status, or what failed."""
    host, port = addr.rsplit(":", 1)

    async def one() -> int | str:
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(host, int(port)), timeout
            )
            writer.write(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            data = await asyncio.wait_for(reader.read(), timeout)
            writer.close()
            return int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1 ") else "empty"
        except TimeoutError:
            return "timeout"
        except OSError as exc:
            return type(exc).__name__

    return list(await asyncio.gather(*(one() for _ in range(n))))


def test_slow_clients_are_closed_and_parallel_scrapes_all_answer(rig: Rig) -> None:
    addr = metrics_daemon(rig, "header_timeout_s = 4.0\nmax_connections = 64\n")
    pid = rig.daemon.p.pid
    assert "zigloc_radio_up" in scrape_text(addr)
    threads0 = threads_of(pid)
    host, port = addr.rsplit(":", 1)
    slow = []
    for _ in range(20):  # connect, start a request, never finish it
        s = socket.create_connection((host, int(port)), timeout=10)
        s.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n")
        slow.append(s)
    time.sleep(0.5)
    assert threads_of(pid) <= threads0 + 2  # no thread per client
    t0 = time.monotonic()
    for s in slow:  # each is closed by the daemon once its header deadline passes
        s.settimeout(15)
        with contextlib.suppress(ConnectionResetError):
            assert s.recv(100) == b""
        s.close()
    assert time.monotonic() - t0 < 15
    got = asyncio.run(_scrape_all(addr, 1000, 60.0))
    tally = {str(k): got.count(k) for k in set(got)}
    assert "timeout" not in got and set(got) <= {200, 503}, tally
    assert got.count(200) >= 64
    st = rig.request("STATUS")["counters"]["metrics"]
    assert st["header_timeouts"] == 20 and st["rejected"] == got.count(503)
    assert "zigloc_radio_up" in scrape_text(addr)  # still answering
    assert threads_of(pid) <= threads0 + 2
