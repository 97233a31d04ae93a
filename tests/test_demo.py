"""``zigloc demo`` (the README's main job) runs on a machine with no hardware and stops cleanly."""

from __future__ import annotations

import re
import subprocess
import sys

from tests.conftest import ROOT


def test_demo_runs_and_summarises() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "demo", "--duration", "8", "--no-view"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    robots = re.findall(r"robot (\d+): (\d+) messages, lost (\d+)", p.stdout)
    assert {r for r, _, _ in robots} == {"1", "2", "3"}
    assert all(int(m) > 20 and int(lost) == 0 for _, m, lost in robots)
    # Scored against the truth at each pose's own time: the sim's robots drive 3 m/s, so
    # scoring against "now" would charge the reorder hold as ~1 m of error.
    rmse = [float(x) for x in re.findall(r"position error RMSE ([0-9.]+) m", p.stdout)]
    assert len(rmse) == 3 and max(rmse) < 0.8, p.stdout
    # No process left behind.
    left = subprocess.run(["pgrep", "-f", "zigloc-demo-"], capture_output=True, text=True)
    assert left.stdout.strip() == ""
