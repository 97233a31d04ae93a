"""``zigloc demo`` (the README's main job) runs on a machine with no hardware and stops cleanly."""

from __future__ import annotations

import re
import subprocess
import sys

from tests.conftest import ROOT


def test_demo_runs_and_summarises() -> None:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "gateway",
            "demo",
            "--duration",
            "8",
            "--no-view",
            "--web-port",
            "0",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    robots = re.findall(r"robot (\d+): (\d+) messages, lost (\d+)", p.stdout)
    # The default world is MRCLAM's geometry and noise (sim:mrclam-arena): five robots.
    assert {r for r, _, _ in robots} == {"1", "2", "3", "4", "5"}
    assert all(int(m) > 20 and int(lost) == 0 for _, m, lost in robots)
    # Scored against the truth at each pose's own time (not "now": an estimate is as old as
    # its reorder hold). A newcomer sees centimetres, as on the real robots.
    rmse = [float(x) for x in re.findall(r"position error RMSE ([0-9.]+) m", p.stdout)]
    assert len(rmse) == 5 and max(rmse) < 0.25, p.stdout
    assert re.search(r"live map at http://127\.0\.0\.1:\d+/", p.stdout), p.stdout
    # No process left behind.
    left = subprocess.run(["pgrep", "-f", "zigloc-demo-"], capture_output=True, text=True)
    assert left.stdout.strip() == ""
