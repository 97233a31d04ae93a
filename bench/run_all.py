"""Run every benchmark in turn (``make bench``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

for name in (
    "parser.py",
    "estimator.py",
    "paper.py",
    "mrclam.py",
    "load.py",
    "web.py",
    "faults.py",
    "fuzz.py",
    "unknown_start.py",
    "unknown_start_radio.py",
):
    print(f"\n=== bench/{name} ===", flush=True)
    subprocess.run([sys.executable, str(HERE / name)], check=False)
