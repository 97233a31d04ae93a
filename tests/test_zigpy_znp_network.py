"""zigpy-znp (GPL-3.0, test-only) as an independent reader and writer of Z-Stack's NV layout,
through its own command-line tools, against the fake coordinator (Home 1.2 packed and 3.x
aligned):

- the network zigloc's daemon formed: zigpy-znp's backup and ``zigloc backup`` agree (key,
  PAN, extended PAN, channel, frame counter, devices);
- a zigloc backup restored by zigpy-znp's restore tool onto a blank fake comes up the same
  network for zigloc, and a zigpy-znp backup restored by ``zigloc restore`` the same for
  zigpy-znp.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, Rig, wait_for

pytest.importorskip("zigpy_znp.tools.network_backup")
jsonschema = pytest.importorskip("jsonschema")
SCHEMA = json.loads((ROOT / "gateway" / "network" / "backup_schema.json").read_text())
ZIGPY_MARGIN = 2500  # network_restore's default --counter-increment
ZIGLOC_MARGIN = 10000


def run(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )
    assert p.returncode == 0, p.stderr[-2000:]
    return p


def zigpy_backup(port: Path, out: Path) -> dict:
    run("-m", "zigpy_znp.tools.network_backup", "-o", str(out), str(port))
    return json.loads(out.read_text())


def zigloc_backup(port: Path, out: Path) -> dict:
    run("-m", "gateway", "backup", str(out), "--device", str(port))
    doc = json.loads(out.read_text())
    jsonschema.validate(doc, SCHEMA)
    return doc


def essence(doc: dict) -> dict:
    """What must agree: the network and its devices (padding of hex fields aside)."""
    return {
        "coordinator_ieee": doc["coordinator_ieee"].lower(),
        "pan_id": int(doc["pan_id"], 16),
        "extended_pan_id": doc["extended_pan_id"].lower(),
        "channel": doc["channel"],
        "key": doc["network_key"]["key"].lower(),
        "frame_counter": doc["network_key"]["frame_counter"],
        "devices": sorted(
            (d["ieee_address"].lower(), int(d["nwk_address"], 16)) for d in doc["devices"]
        ),
    }


# Each tool run costs seconds (a new process, zigpy's imports, the probe): the read check runs
# on Home 1.2 (packed, the CC2531), the two restores on 3.x (aligned, extended tables: the
# CC2652 a CC2531 network migrates to); both stacks are written and read by both programs.
@pytest.mark.parametrize("z3", [False], ids=["z-stack-home-1.2"])
def test_zigpy_znp_and_zigloc_read_the_same_network(rig: Rig, z3: bool) -> None:
    rig.start_fake(
        "--world", "sim:paper-multi", "--duration", "4", *(["--z-stack-3"] if z3 else [])
    )
    rig.start_daemon()
    rig.wait_running()
    wait_for(lambda: len(rig.request("ROBOTS")["robots"]) >= 2, 20, "robots")
    rig.daemon.stop()  # the port is the backup tools' now
    theirs = essence(zigpy_backup(rig.tty, rig.tmp / "zigpy.json"))
    ours = essence(zigloc_backup(rig.tty, rig.tmp / "zigloc.json"))
    assert ours == theirs
    assert (
        len(ours["devices"]) >= 2
        and ours["key"]
        == json.loads((rig.state / "network.json").read_text())["network_key"]["key"]
    )


@pytest.mark.parametrize("z3", [True], ids=["z-stack-3.x"])
def test_restores_cross_both_ways(tmp_path: Path, z3: bool) -> None:
    flag = ["--z-stack-3"] if z3 else []
    src = Rig(tmp_path / "src")
    (tmp_path / "src").mkdir()
    try:  # a network zigloc formed, with robots joined
        src.start_fake("--world", "sim:paper-multi", "--duration", "4", *flag)
        src.start_daemon()
        src.wait_running()
        wait_for(lambda: len(src.request("ROBOTS")["robots"]) >= 2, 20, "robots")
        src.daemon.stop()
        original = zigloc_backup(src.tty, tmp_path / "original.json")
    finally:
        src.stop()
    want = essence(original)

    a = Rig(tmp_path / "a")  # zigloc's backup -> zigpy-znp's restore -> zigloc reads it
    (tmp_path / "a").mkdir()
    try:
        a.start_fake("--world", "sim:paper-small-noise", "--duration", "1", "--seed", "5", *flag)
        run(
            "-m",
            "zigpy_znp.tools.network_restore",
            "-i",
            str(tmp_path / "original.json"),
            str(a.tty),
        )
        got = essence(zigloc_backup(a.tty, tmp_path / "a.json"))
        assert got == {**want, "frame_counter": want["frame_counter"] + ZIGPY_MARGIN}
        theirs = zigpy_backup(a.tty, tmp_path / "a-zigpy.json")
    finally:
        a.stop()

    b = Rig(tmp_path / "b")  # zigpy-znp's backup -> zigloc restore -> zigpy-znp reads it
    (tmp_path / "b").mkdir()
    try:
        b.start_fake("--world", "sim:paper-small-noise", "--duration", "1", "--seed", "6", *flag)
        run("-m", "gateway", "restore", str(tmp_path / "a-zigpy.json"), "--device", str(b.tty),
            "--state-dir", str(tmp_path / "b-state"))  # fmt: skip
        got = essence(zigpy_backup(b.tty, tmp_path / "b-zigpy.json"))
        expect = essence(theirs)
        assert got == {**expect, "frame_counter": expect["frame_counter"] + ZIGLOC_MARGIN}
        # and the daemon starts it as zigloc's network, as it is
        b.state = tmp_path / "b-state"
        b.start_daemon()
        st = b.wait_running()
        assert st["counters"]["network"]["resumed"] == 1
        assert st["device"]["network"]["pan_id"] == f"0x{want['pan_id']:04x}"
    finally:
        b.stop()
