"""A full state directory, for real: the daemon's ``--state-dir`` is a 64 kB tmpfs mounted for the
test (Linux, root or a user namespace with mount rights; skipped where mounting is not
allowed). The journal fills it, the journal and snapshot writes fail with ``ENOSPC``, and room
is made again by deleting the journal, as an operator would."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import Rig, wait_for


@pytest.fixture
def small_disk(rig: Rig) -> Iterator[Path]:
    rig.state.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(rig.state)],
                       capture_output=True, text=True)  # fmt: skip
    if p.returncode != 0:
        pytest.skip(f"cannot mount a 64 kB tmpfs here: {p.stderr.strip()}")
    try:
        yield rig.state
    finally:
        rig.stop()
        subprocess.run(["umount", "-l", str(rig.state)], check=False)


def events(rig: Rig, name: str, **match: str) -> list[dict]:
    out = []
    for line in rig.daemon.text().splitlines():
        obj = json.loads(line)  # every line is JSON
        if obj["event"] == name and all(obj.get(k) == v for k, v in match.items()):
            out.append(obj)
    return out


def start(rig: Rig) -> None:
    rig.start_daemon("--estimator", "dead-reckoning", config=rig.tmp / "zigloc.toml")
    rig.wait_running()


def test_a_full_state_directory_is_reported_once_survived_and_resumed(
    rig: Rig, small_disk: Path
) -> None:
    (rig.tmp / "zigloc.toml").write_text(
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n"
        "[serial]\nreconnect_max_s = 1.0\n[state]\nsnapshot_interval_s = 0.5\n"
        "[history]\nenabled = false\n"  # the journal and the snapshot are what is tested
    )
    rig.start_fake("--world", "sim:paper-multi", "--robot-count", "3", "--loop", "--speed", "4")
    start(rig)
    wait_for(lambda: rig.request("STATUS")["counters"]["state"]["journal"]["state"] == "failing",
             60, "the journal fills the disk")  # fmt: skip
    wait_for(lambda: rig.request("STATUS")["counters"]["state"]["snapshot"]["state"] == "failing",
             30, "snapshot writes fail")  # fmt: skip
    time.sleep(4.0)  # 8 more snapshot intervals, all failing
    st = rig.request("STATUS")["counters"]["state"]
    assert st["snapshot"]["write_errors"] >= 8 and "No space" in st["snapshot"]["error"]
    assert st["journal"]["dropped_bytes"] > 0 and st["journal"]["outages"] == 1
    assert len(events(rig, "state_write_failed", file="journal")) == 1  # once, not per write
    assert len(events(rig, "state_write_failed", file="snapshot")) == 1
    assert rig.request("STATUS")["phase"] == "running"  # the daemon keeps serving
    # SIGTERM on a full disk: a clean stop, exit 0, no traceback.
    assert rig.daemon.stop(signal.SIGTERM) == 0
    assert "Traceback" not in rig.daemon.text()
    # A restart on the same directory says the snapshot is older than the journal's data.
    start(rig)
    stale = wait_for(lambda: events(rig, "snapshot_stale"), 10, "snapshot_stale")
    assert stale[0]["behind_journal_s"] > 0
    # Room again: both writers resume by themselves and say so once.
    for f in small_disk.glob("raw.journal*"):
        f.unlink()
    wait_for(lambda: events(rig, "state_write_resumed", file="journal"), 30, "journal resumes")

    def snapshot_resumed() -> list:
        # the resumed journal can fill the 64 kB again before a snapshot is due: keep room
        for f in small_disk.glob("raw.journal*"):
            f.unlink()
        return events(rig, "state_write_resumed", file="snapshot")

    wait_for(snapshot_resumed, 30, "snapshot resumes")
    st = rig.request("STATUS")["counters"]["state"]
    # the journal resumed (its event above); on 64 kB it may have filled the disk again since
    assert st["snapshot"]["state"] == "ok" and st["journal"]["state"] in ("ok", "failing")
    assert rig.daemon.stop(signal.SIGTERM) == 0
    journal = small_disk / "raw.journal"
    if journal.exists():  # the last snapshot follows the journal's last write: no stale mark
        assert os.path.getmtime(small_disk / "snapshot.json") >= os.path.getmtime(journal)
