"""Shared fixtures: paths to the shared data, and real processes (fake coordinator, daemon)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from gateway.fake.coordinator import control  # also re-exported for tests

if TYPE_CHECKING:
    from gateway.runtime.feed import EstimatorFeed

ROOT = Path(__file__).resolve().parents[1]
SHARED = (ROOT / ".." / "shared").resolve()
MRCLAM = SHARED / "datasets" / "mrclam7"
WEBMAP = SHARED / "datasets" / "paper-webmap" / "webmap.txt"


def h(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


def wait_for(cond, timeout: float = 20.0, what: str = "condition", interval: float = 0.05):
    t_end = time.monotonic() + timeout
    last_exc = None
    while time.monotonic() < t_end:
        try:
            v = cond()
            if v:
                return v
        except Exception as exc:
            last_exc = exc
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what} (last error: {last_exc})")


class Proc:
    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.log = log
        self.fh = log.open("w")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "gateway", *args],
            stdout=self.fh,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.send_signal(signal.SIGUSR2)  # the daemon writes every thread's stack
                time.sleep(1.0)
                self.p.kill()
                self.p.wait()
                self.fh.close()
                tail = "\n".join(self.text().splitlines()[-60:])
                print(f"--- {self.log.name}: no exit {timeout} s after signal {sig}:\n{tail}")
                return self.p.returncode
        self.fh.close()
        return self.p.returncode

    def text(self) -> str:
        return self.log.read_text()


class Rig:
    """A fake coordinator and a daemon, real processes on a pseudo-terminal."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.tty = tmp / "tty"
        self.ctl = tmp / "fake.ctl"
        self.sock = tmp / "zigloc.sock"
        self.state = tmp / "state"
        self.fake: Proc | None = None
        self.daemon: Proc | None = None

    def start_fake(self, *args: str) -> Proc:
        self.fake = Proc(
            ["fake-coordinator", "--link", str(self.tty), "--control", str(self.ctl), *args],
            self.tmp / "fake.log",
        )
        wait_for(lambda: self.tty.exists() and self.ctl.exists(), 90, "fake coordinator")
        return self.fake

    def start_daemon(self, *args: str, config: Path | None = None) -> Proc:
        cfg = config or self.tmp / "zigloc.toml"
        if config is None:
            cfg.write_text(  # the rig's worlds are MRCLAM's: its profile, picked explicitly
                '[estimator]\nprofile = "mrclam"\n'
                "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n"
                "probe_total_s = 5.0\n[serial]\nreconnect_max_s = 1.0\n"
                "[state]\nsnapshot_interval_s = 1.0\n"
            )
        self.daemon = Proc(
            [
                "run",
                "--config",
                str(cfg),
                "--device",
                str(self.tty),
                "--socket",
                str(self.sock),
                "--state-dir",
                str(self.state),
                "--log-format",
                "json",
                *args,
            ],
            self.tmp / "daemon.log",
        )
        wait_for(self._answers, 30, "daemon socket")  # listening, not merely bound
        return self.daemon

    def _answers(self) -> bool:
        from gateway.api.client import DaemonClient

        if not self.sock.exists():
            return False
        with DaemonClient(str(self.sock), timeout=5) as c:
            return c.version["class"] == "VERSION"

    def client(self):
        from gateway.api.client import DaemonClient

        return DaemonClient(str(self.sock), timeout=10)

    def request(self, cls: str, **kw):
        with self.client() as c:
            return c.request(cls, **kw)

    def wait_running(self, timeout: float = 30.0) -> dict:
        return wait_for(
            lambda: (s := self.request("STATUS"))["phase"] == "running" and s,
            timeout,
            "radio running",
        )

    def stop(self) -> None:
        for p in (self.daemon, self.fake):
            if p:
                p.stop()


@pytest.fixture(scope="session", autouse=True)
def compiled_estimator_kernels() -> None:
    """Compile the numba kernels once into their on-disk cache before any test starts a
    daemon (on a new machine that takes seconds; every process after loads the cache)."""
    from gateway.estimator.fastslam import warm_up

    warm_up()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    yield r
    r.stop()


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    """A real Mosquitto on a loopback port with its own config (no persistence, so a restart
    loses every retained message, as a broker without a persistence file does)."""

    def __init__(self, tmp: Path) -> None:
        import shutil

        exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        if not Path(exe).exists():
            raise RuntimeError("mosquitto is not installed: run scripts/system-packages.sh")
        self.exe = exe
        self.port = free_port()
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        )
        self.log = tmp / "mosquitto.log"
        self.p: subprocess.Popen[bytes] | None = None
        self.url = f"mqtt://127.0.0.1:{self.port}"

    def start(self) -> None:
        import socket

        self.p = subprocess.Popen(
            [self.exe, "-c", str(self.conf)], stdout=self.log.open("a"), stderr=subprocess.STDOUT
        )

        def up() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", self.port)) == 0

        wait_for(up, 10, "mosquitto listening")

    def stop(self) -> None:
        if self.p and self.p.poll() is None:
            self.p.terminate()
            self.p.wait(10)


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path)
    b.start()
    yield b
    b.stop()


def drained(rig: Rig) -> bool:
    """The fake's world has ended and the daemon's estimator has worked through its queue (a
    backlog is processed in one batch, its poses published at the end; a control reply slow
    under load counts as not yet)."""
    try:
        if not control(rig.ctl, "stats", timeout=30.0)["finished"]:
            return False
        feed = rig.request("STATUS")["counters"]["feed"]
    except (TimeoutError, OSError):
        return False
    from gateway.runtime.feed import drained as feed_drained

    return feed_drained(feed)


DRAINED_CHECK_S = 0.5  # how often a watcher asks whether the daemon is done
LAST_PUBLISH_S = 1.0  # read this long after it is, for the poses of the last batch


def watch_until_drained(rig: Rig, max_s: float, on_object: Callable[[dict], None]) -> None:
    """A ``WATCH`` of every pose (rate 1000 Hz), each object given to ``on_object``, until the
    world has ended and the daemon has drained its queue (then ``LAST_PUBLISH_S`` more), or
    ``max_s`` seconds."""
    with rig.client() as c:
        c.sock.settimeout(0.2)
        c.send({"class": "WATCH", "rate": 1000, "events": ["pose"]})
        t_end = time.monotonic() + max_s
        next_check, stop_at = 0.0, t_end
        while time.monotonic() < stop_at:
            with contextlib.suppress(TimeoutError):
                on_object(c.read())
            now = time.monotonic()
            if stop_at == t_end and now >= next_check:
                next_check = now + DRAINED_CHECK_S
                if drained(rig):
                    stop_at = min(t_end, now + LAST_PUBLISH_S)


_CPU: dict[str, float] = {}


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    """With ZIGLOC_TEST_CPU set, measure each test's CPU seconds (its own and that of the
    processes it started and reaped) for the report at the end of the session."""
    if not os.environ.get("ZIGLOC_TEST_CPU"):
        return (yield)
    import resource

    def used() -> float:
        who = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
        return sum(r.ru_utime + r.ru_stime for r in map(resource.getrusage, who))

    t0 = used()
    try:
        return (yield)
    finally:
        _CPU[item.nodeid] = used() - t0


def pytest_terminal_summary(terminalreporter) -> None:
    if _CPU:
        terminalreporter.write_sep("=", f"CPU seconds per test (total {sum(_CPU.values()):.0f})")
        for nodeid, cpu in sorted(_CPU.items(), key=lambda kv: -kv[1])[:40]:
            terminalreporter.write_line(f"{cpu:8.1f}  {nodeid}")


def feed_on_a_fake_clock(particles: int) -> tuple[EstimatorFeed, list[float]]:
    """A PSO-FastSLAM ``EstimatorFeed`` (0.3 s reorder window, nothing published) whose clock
    is ``now[0]``: the returned list's one element, set by the test before each step."""
    from gateway.estimator.config import FilterConfig
    from gateway.runtime.feed import EstimatorFeed

    now = [0.0]
    feed = EstimatorFeed(FilterConfig(particles=particles), "pso-fastslam", 10**6,
                         lambda p: None, clock=lambda: now[0], reorder_window_s=0.3)  # fmt: skip
    return feed, now
