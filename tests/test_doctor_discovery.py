"""``zigloc doctor`` without ``--device`` lists the /dev/serial/by-id candidates (here a temp
directory of by-id-style symlinks to fake coordinators' ptys, through ZIGLOC_SERIAL_BY_ID),
probes each, names chip, firmware and support level, and prints the config line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT, Rig


def test_doctor_finds_and_names_fakes_on_by_id_symlinks(tmp_path: Path) -> None:
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    rigs = {}
    names = {
        False: "usb-Texas_Instruments_TI_CC2531_USB_CDC___0X00124B0018ED3DDA-if00",
        True: "usb-ITead_Sonoff_Zigbee_3.0_USB_Dongle_Plus_c0a8f1e2-if00-port0",
    }
    try:
        for z3, name in names.items():
            d = tmp_path / ("z3" if z3 else "z12")  # short: a Unix socket path has 108 bytes
            d.mkdir()
            r = rigs[z3] = Rig(d)
            r.start_fake("--world", "sim:paper-small-noise", "--duration", "5",
                         *(["--z-stack-3"] if z3 else []))  # fmt: skip
            os.symlink(os.path.realpath(r.tty), by_id / name)
        (by_id / "usb-dead_adapter-if00").symlink_to(tmp_path / "nowhere")
        p = subprocess.run(
            [sys.executable, "-m", "gateway", "doctor", "--json", "--timeout", "4"],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
            env={**os.environ, "ZIGLOC_SERIAL_BY_ID": str(by_id)},
        )  # fmt: skip
        reps = {Path(r["device"]).name: r for r in json.loads(p.stdout.split("\n", 1)[1])}
        assert p.returncode == 0
        cc2531, cc2652 = reps[names[False]], reps[names[True]]
        assert cc2531["chip"].startswith("CC2530/CC2531") and cc2531["firmware"] == "2.6.3"
        assert cc2531["support"] == "works, not recommended: ~20 devices"
        assert cc2652["chip"].startswith("CC2652/CC1352") and cc2652["support"] == "recommended"
        assert cc2652["config"] == f'[serial] device = "{by_id / names[True]}"'
        assert reps["usb-dead_adapter-if00"]["problem"] == "no such device"
        text = subprocess.run(
            [sys.executable, "-m", "gateway", "doctor", "--by-id", str(by_id), "--timeout", "4"],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        ).stdout  # fmt: skip
        assert "3 candidate(s)" in text and "recommended" in text and "[serial] device" in text
    finally:
        for r in rigs.values():
            r.stop()
