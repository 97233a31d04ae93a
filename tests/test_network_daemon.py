"""The network zigloc owns, with the real daemon against the fake coordinator on a pty: a blank
dongle gets a random network that survives a restart; a foreign one is not overwritten; a rogue
cannot join while joining is closed, and once in, every message it sends as robot 3 is rejected
(robot 3's pose error as without it, MRCLAM7 through the radio); a node outside ``allow`` is
asked to leave; a dead dongle replaced by a blank one gets the backup and the five robots go on
without re-pairing or losses beyond the outage; bindings survive rejoin and restart; bad state
files and backups are one-line errors that overwrite nothing."""

from __future__ import annotations

import json
import math
import secrets
import subprocess
import sys
import time
from pathlib import Path

from gateway.fake.radio import IEEE
from gateway.fake.zstack import ZStackNv
from protocol import nv
from tests.conftest import MRCLAM, ROOT, Proc, Rig, control, wait_for

MRCLAM_WORLD = ["--world", f"mrclam:{MRCLAM}", "--speed", "4"]
ROGUE = "00:12:4b:00:de:ad:be:ef"


def cli(rig: Rig, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gateway", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=90,
    )


def counters(rig: Rig) -> dict:
    return rig.request("STATUS")["counters"]


def fake_nv_key(rig: Rig) -> str:
    img = control(rig.ctl, "nv")["image"]
    return img["osal"][f"0x{nv.OsalNv.NWK_ACTIVE_KEY_INFO:04x}"][2:34]


def test_blank_dongle_gets_a_random_network_that_a_restart_keeps(rig: Rig) -> None:
    rig.start_fake("--world", "sim:paper-multi", "--duration", "60")
    rig.start_daemon()
    st = rig.wait_running()
    net_file = rig.state / "network.json"
    assert net_file.stat().st_mode & 0o777 == 0o600
    doc = json.loads(net_file.read_text())
    key = doc["network_key"]["key"]
    assert bytes.fromhex(key) != nv.DEFAULT_NETWORK_KEY and len(key) == 32
    assert doc["pan_id"] not in ("0000", "ffff", "fffe") and doc["channel"] in (11, 15, 20, 25)
    assert st["device"]["network"]["pan_id"] == f"0x{doc['pan_id']}"
    assert fake_nv_key(rig) == key  # the coordinator runs it
    assert counters(rig)["network"]["formed"] == 1
    wait_for(lambda: list((rig.state / "backups").glob("backup-*.json")), 10, "a backup")
    rig.daemon.stop()
    rig.start_daemon()
    rig.wait_running()
    c = counters(rig)["network"]
    assert (c["formed"], c["resumed"]) == (0, 1)
    assert json.loads(net_file.read_text())["network_key"]["key"] == key
    assert json.loads(net_file.read_text())["pan_id"] == doc["pan_id"]
    assert fake_nv_key(rig) == key
    wait_for(lambda: rig.request("ROBOTS")["robots"], 20, "robots still talking")


def _foreign_image(path: Path) -> bytes:
    s = ZStackNv.blank(False, IEEE, seed=7)
    s.osal[nv.OsalNv.PRECFGKEY] = key = secrets.token_bytes(16)
    s.start({})
    path.write_text(json.dumps(s.to_image()))
    return key


def test_a_foreign_network_is_not_overwritten_without_form_new(rig: Rig) -> None:
    key = _foreign_image(rig.tmp / "foreign.json")
    rig.start_fake(
        "--world",
        "sim:paper-small-noise",
        "--duration",
        "30",
        "--nv",
        str(rig.tmp / "foreign.json"),
    )
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text("[radio]\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n")
    base = ["run", "--config", str(cfg), "--device", str(rig.tty), "--socket", str(rig.sock),
            "--state-dir", str(rig.state)]  # fmt: skip
    p = Proc(base, rig.tmp / "refused.log")
    assert p.p.wait(60) != 0
    text = p.text()
    assert "not overwritten" in text and "--form-new" in text
    assert fake_nv_key(rig) == key.hex()  # untouched
    assert not (rig.state / "network.json").exists()
    rig.daemon = Proc([*base, "--form-new"], rig.tmp / "daemon.log")
    wait_for(rig._answers, 30, "daemon")
    rig.wait_running()
    assert fake_nv_key(rig) != key.hex()
    assert json.loads((rig.state / "network.json").read_text())["network_key"][
        "key"
    ] == fake_nv_key(rig)


def test_a_network_whose_forming_was_cut_off_is_formed_again_not_refused(rig: Rig) -> None:
    """A start-up cut off while writing the network (the coordinator holds a network with a key
    no one kept) finishes the job on the next start: the state directory says which
    coordinator zigloc was writing onto."""
    key = _foreign_image(rig.tmp / "half.json")
    rig.start_fake("--world", "sim:paper-small-noise", "--duration", "30",
                   "--nv", str(rig.tmp / "half.json"))  # fmt: skip
    rig.state.mkdir(parents=True, exist_ok=True)
    record = {"coordinator_ieee": IEEE, "action": "form"}
    (rig.state / "forming.json").write_text(json.dumps(record))
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text("[radio]\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n")
    rig.start_daemon(config=cfg)
    rig.wait_running()
    assert fake_nv_key(rig) != key.hex()
    kept = json.loads((rig.state / "network.json").read_text())
    assert kept["network_key"]["key"] == fake_nv_key(rig)
    assert not (rig.state / "forming.json").exists()
    assert rig.request("STATUS")["counters"]["network"]["formed"] == 1


def _pose_error(rig: Rig, robot: int) -> float:
    p = next(p for p in rig.request("POSES")["poses"] if p["robot"] == robot)
    truth = control(rig.ctl, f"truth {p['robot_time']}")["robots"][str(robot)]
    return math.hypot(p["x"] - truth[0], p["y"] - truth[1])


def _mrclam_run(rig: Rig, rogue: bool) -> dict:
    try:
        return _mrclam(rig, rogue)
    finally:
        rig.stop()


def _mrclam(rig: Rig, rogue: bool) -> dict:
    rig.start_fake(*MRCLAM_WORLD, "--duration", "48")
    # Deterministic, as in test_e2e_mrclam.py: a forged message that got through shows in
    # EKF-SLAM's estimate, while a particle filter's realisation moves with timing alone.
    rig.start_daemon("--clock-scale", "4", "--estimator", "ekf-slam")
    rig.wait_running()
    out: dict = {}
    if rogue:  # joining is closed: the rogue's attempts are refused
        control(rig.ctl, "rogue 3")
        time.sleep(2.5)
        st = control(rig.ctl, "stats")
        out["refused_while_closed"] = st["network"].get("joins_refused", 0)
        out["forged_while_closed"] = st.get("forged_sent", 0)
        out["rejected_while_closed"] = counters(rig)["pipeline"]["rejected_wrong_node"]
    assert rig.request("PERMIT_JOIN", seconds=120)["seconds"] == 120
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "the world's end")
    time.sleep(1.0)
    out["stats"] = control(rig.ctl, "stats")
    out["counters"] = counters(rig)
    out["error3"] = _pose_error(rig, 3)
    out["robot3"] = next(r for r in rig.request("ROBOTS")["robots"] if r["robot"] == 3)
    return out


def test_rogue_node_cannot_join_closed_and_is_rejected_as_robot_3(tmp_path: Path) -> None:
    (tmp_path / "clean").mkdir()
    (tmp_path / "rogue").mkdir()
    clean = _mrclam_run(Rig(tmp_path / "clean"), rogue=False)
    attacked = _mrclam_run(Rig(tmp_path / "rogue"), rogue=True)
    assert attacked["refused_while_closed"] >= 2
    assert attacked["forged_while_closed"] == 0 and attacked["rejected_while_closed"] == 0
    forged = attacked["stats"]["forged_sent"]
    print(f"robot 3 error: {clean['error3']:.3f} m clean, {attacked['error3']:.3f} m under attack; "
          f"{forged} forged messages rejected")  # fmt: skip
    assert forged > 20  # once joining opened, the rogue spoke as robot 3 all along
    c = attacked["counters"]
    assert c["pipeline"]["rejected_wrong_node"] == forged
    assert c["network"]["bindings"]["rejected_by_robot"] == {"3": forged}
    assert c["network"]["bindings"]["rejected_by_source"] == {ROGUE: forged}
    assert attacked["robot3"]["duplicates"] == 0 and attacked["robot3"]["ieee_addr"].endswith(":03")
    assert attacked["robot3"]["messages"] == clean["robot3"]["messages"]
    # the forged messages change nothing: the estimate is as good as without the rogue (the two
    # runs differ only in the daemon's timing, which moves the error by a few centimetres)
    assert attacked["error3"] < 0.5
    assert attacked["error3"] < clean["error3"] + 0.1, (attacked["error3"], clean["error3"])


def test_a_node_outside_allow_is_asked_to_leave(rig: Rig) -> None:
    rig.start_fake("--world", "sim:paper-multi", "--duration", "60")
    allow = [f"00:12:4b:00:00:00:00:{r:02x}" for r in range(1, 6)]
    cfg = rig.tmp / "allow.toml"
    cfg.write_text(
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\nprobe_total_s = 5.0\n"
        f"[network]\nallow = {json.dumps(allow)}\n"
    )
    rig.start_daemon(config=cfg)
    rig.wait_running()
    assert cli(rig, "permit-join", "60", "--socket", str(rig.sock)).returncode == 0
    assert control(rig.ctl, "join 00:12:4b:00:aa:bb:cc:dd")["joined"]
    c = wait_for(
        lambda: (n := counters(rig)["network"])["leave_requests"] >= 1 and n, 10, "leave request"
    )
    assert c["refused_nodes"] == 1
    nodes = control(rig.ctl, "nodes")
    assert nodes["left_on_request"] == 1
    assert nodes["nodes"]["00:12:4b:00:aa:bb:cc:dd"]["joined"] is False
    assert "node_not_allowed_asking_to_leave" in rig.daemon.text()


def test_dead_dongle_replaced_by_a_blank_one_keeps_every_robot(rig: Rig) -> None:
    rig.start_fake(*MRCLAM_WORLD, "--duration", "60")
    rig.start_daemon("--clock-scale", "4")
    rig.wait_running()
    wait_for(lambda: len(rig.request("ROBOTS")["robots"]) == 5, 30, "five robots")

    def newest() -> dict:
        return json.loads(sorted((rig.state / "backups").glob("backup-*.json"))[-1].read_text())

    wait_for(lambda: len(newest()["devices"]) == 5, 15, "a backup holding the five robots")
    assert control(rig.ctl, "replace", timeout=20)["ok"]
    wait_for(lambda: "network_restored" in rig.daemon.text(), 40, "backup restored")
    rig.wait_running()
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "the world's end")
    time.sleep(1.5)
    st = control(rig.ctl, "stats")
    nodes = control(rig.ctl, "nodes")
    reg = counters(rig)["registry"]
    assert st["replacements"] == 1 and st["lost_injected"] == 0
    assert nodes.get("re_pairings", 0) == 0
    assert all(n["pairings"] == 1 and n["joined"] for n in nodes["nodes"].values())
    assert st["dropped_radio"] > 0  # the outage
    assert reg["lost"] == st["dropped_radio"]  # nothing lost beyond it
    assert all(r["state"] == "online" or r["age_s"] < 5 for r in rig.request("ROBOTS")["robots"])


def test_bindings_survive_rejoin_and_restart_and_unbind_releases(rig: Rig) -> None:
    rig.start_fake("--world", "sim:paper-multi", "--duration", "80")
    rig.start_daemon()
    rig.wait_running()
    wait_for(lambda: counters(rig)["network"]["bindings"]["bound"] >= 2, 20, "bindings")
    new = control(rig.ctl, "rejoin 1")["nwk"]
    assert new != 0x1001
    before = next(r for r in rig.request("ROBOTS")["robots"] if r["robot"] == 1)["messages"]
    wait_for(
        lambda: (
            next(r for r in rig.request("ROBOTS")["robots"] if r["robot"] == 1)["nwk_addr"]
            == f"0x{new:04x}"
        ),
        10,
        "robot 1 on its new address",
    )
    want = {"ieee": "00:12:4b:00:00:00:00:01", "nwk": new}
    wait_for(
        lambda: json.loads((rig.state / "bindings.json").read_text())["robots"]["1"] == want,
        5,
        "the new address saved",  # a burst of binding changes is written once, 0.2 s on
    )
    rig.daemon.stop()
    rig.start_daemon()
    rig.wait_running()
    wait_for(
        lambda: next(r for r in rig.request("ROBOTS")["robots"] if r["robot"] == 1)["messages"] > 5,
        20,
        "robot 1 accepted after the restart",
    )
    assert counters(rig)["network"]["bindings"]["rejected"] == 0 and before > 0
    out = cli(rig, "robots", "unbind", "1", "--socket", str(rig.sock))
    assert out.returncode == 0 and "unbound" in out.stdout
    assert cli(rig, "robots", "unbind", "42", "--socket", str(rig.sock)).returncode != 0


def test_unreadable_state_file_and_torn_backup_overwrite_nothing(rig: Rig) -> None:
    rig.start_fake("--world", "sim:paper-small-noise", "--duration", "30")
    rig.state.mkdir()
    (rig.state / "network.json").write_text("{ torn")
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text("[radio]\nsreq_timeout_s = 1.0\n")
    base = ["run", "--config", str(cfg), "--device", str(rig.tty), "--socket", str(rig.sock),
            "--state-dir", str(rig.state)]  # fmt: skip
    p = subprocess.run([sys.executable, "-m", "gateway", *base], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)  # fmt: skip
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "network.json" in p.stderr
    assert (rig.state / "network.json").read_text() == "{ torn"
    before = control(rig.ctl, "nv")["image"]
    torn = rig.tmp / "torn.json"
    torn.write_text('{"metadata": {"version": 1, "source": "zigloc@x"}, "pan_id": "1a')
    r = cli(rig, "restore", str(torn), "--device", str(rig.tty), "--state-dir", str(rig.state))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "torn" in r.stderr
    assert control(rig.ctl, "nv")["image"] == before
    assert (rig.state / "network.json").read_text() == "{ torn"
