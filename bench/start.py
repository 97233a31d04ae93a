"""Start and memory: seconds from ``zigloc run`` until ``zigloc status`` answers, and the idle
daemon's RSS, with numba's cache empty (a machine that never ran zigloc) and filled.

Each case runs the real daemon (no radio attached: the serial link keeps retrying, which is
what a board without its coordinator does) with its own ``NUMBA_CACHE_DIR``:

* ``jit cold``: numba's JIT (``ZIGLOC_KERNELS=jit``) with an empty cache directory (the first
  start on a new board without the compiled library);
* ``jit warm``: the second start after that (numba's cache filled);
* ``aot``: the library ``zigloc warm-up`` compiled ahead of time (``make install`` and the
  systemd unit's ``ExecStartPre`` run it): what the product ships; no numba, no LLVM.

RSS is read from ``/proc/<pid>/status`` 5 s after ``status`` first answered (idle: no robots),
and again once the estimator's kernels are loaded (``estimator_phase`` ``ready``).

Run: ``.venv/bin/python bench/start.py [--repeat 2] [--jit-cold]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def status(sock: Path) -> dict:
    with DaemonClient(str(sock), timeout=2.0) as c:
        return c.request("STATUS")


def one_start(cache: Path | None, tmp: Path, jit: bool) -> dict[str, float]:
    """Start the daemon with ``cache`` as numba's cache; seconds to a STATUS answer, the
    seconds until the estimator is ready, and idle RSS (MB) then."""
    sock = tmp / "sock"
    env = dict(os.environ) if cache is None else {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    if jit:
        env["ZIGLOC_KERNELS"] = "jit"
    t0 = time.monotonic()
    p = subprocess.Popen(
        [sys.executable, "-m", "gateway", "run", "--device", str(tmp / "no-such-tty"),
         "--socket", str(sock), "--state-dir", str(tmp / "state"), "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), env=env, cwd=ROOT,
    )  # fmt: skip
    try:
        wait(lambda: status(sock), 120, "status")
        answered = time.monotonic() - t0
        cpu_at_answer = cpu_s(p.pid)
        wait(lambda: status(sock).get("estimator_phase", "ready") == "ready", 300, "ready")
        ready = time.monotonic() - t0
        time.sleep(5.0)
        rss = rss_mb(p.pid)
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(20)
        if sock.exists():
            sock.unlink()
    return {"status_s": answered, "status_cpu_s": cpu_at_answer, "ready_s": ready, "rss_mb": rss}


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--jit-cold", action="store_true", help="also start with an empty cache")
    a = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for k in range(a.repeat):
        tmp = Path(tempfile.mkdtemp(prefix="zigloc-start-"))
        cache = tmp / "numba-cache"
        runs = {}
        if a.jit_cold:  # minutes on a loaded machine: numba compiles every kernel
            runs["jit cold"] = one_start(cache, tmp, jit=True)
            runs["jit warm"] = one_start(cache, tmp, jit=True)
        else:  # numba's default cache (__pycache__ beside the sources), filled by earlier use
            runs["jit warm"] = one_start(None, tmp, jit=True)
        runs["aot"] = one_start(cache, tmp, jit=False)
        for name, r in runs.items():
            print(
                f"run {k + 1} {name:8s}: status answers {r['status_s']:.2f} s (daemon CPU "
                f"{r['status_cpu_s']:.2f} s), estimator ready {r['ready_s']:.2f} s, idle RSS "
                f"{r['rss_mb']:.0f} MB | load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
