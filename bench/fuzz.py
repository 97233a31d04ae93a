"""Fuzz the socket API and the robot-message path, 10^5 inputs each (seeded; ``--seed``),
against a real daemon and through the real pipeline. Prints what went in and what came out;
exit status 1 if any input was not answered or accounted for, or the daemon died.

Run: ``.venv/bin/python bench/fuzz.py [--inputs 100000] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gateway.logs import setup_logging  # noqa: E402
from gateway.tools.fuzz import fuzz_robot_messages, fuzz_socket  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    setup_logging("error")
    ok = True
    t0 = time.monotonic()
    rep = fuzz_robot_messages(a.inputs, a.seed)
    print(f"robot messages: {rep} ({time.monotonic() - t0:.1f} s)")
    ok &= rep["accounted"] == rep["inputs"]
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-fuzz-"))
    sock = tmp / "zigloc.sock"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "gateway", "run", "--socket", str(sock), "--state-dir",
         str(tmp / "state"), "--device", str(tmp / "none"), "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 60
        while not sock.exists() and time.monotonic() < t_end:
            time.sleep(0.1)
        t0 = time.monotonic()
        rep = fuzz_socket(sock, a.inputs, a.seed)
        print(f"socket API: {rep} ({time.monotonic() - t0:.1f} s)")
        ok &= rep["replies"] >= rep["non_blank"] and daemon.poll() is None
        tracebacks = (tmp / "daemon.log").read_text().count("Traceback")
        print(f"daemon alive: {daemon.poll() is None}; tracebacks logged: {tracebacks}")
        ok &= tracebacks == 0
    finally:
        daemon.terminate()
        daemon.wait(20)
    print("fuzz: ok" if ok else "fuzz: FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
