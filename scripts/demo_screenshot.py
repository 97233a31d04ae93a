"""Retake ``docs/demo-map.png``: ``zigloc demo`` (the arena world with its floor plan and
zones) in headless Chromium at 1400x900, after ``--wait`` seconds of driving.

Run: ``.venv/bin/python scripts/demo_screenshot.py [--wait 40] [--out docs/demo-map.png]``.
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.test_web import browser  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--wait", type=float, default=40.0)
    ap.add_argument("--out", default=str(ROOT / "docs" / "demo-map.png"))
    a = ap.parse_args()
    demo = subprocess.Popen(
        [sys.executable, "-m", "gateway", "demo", "--web-port", "0", "--no-view",
         "--duration", str(a.wait + 120)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert demo.stdout is not None
        url = None
        for line in demo.stdout:
            m = re.search(r"live map at (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            raise SystemExit("zigloc demo printed no map address")
        page = browser()
        try:
            page.get(url)
            time.sleep(a.wait)
            page.save_screenshot(a.out)
        finally:
            page.quit()
        print(f"wrote {a.out}")
    finally:
        demo.send_signal(signal.SIGINT)
        try:
            demo.wait(30)
        except subprocess.TimeoutExpired:
            demo.kill()


if __name__ == "__main__":
    main()
