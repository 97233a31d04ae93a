"""The real daemon process against the fake coordinator on a pseudo-terminal, talked to only
through its socket and CLI: start-up, robots, poses, faults, slow and malformed clients,
bad configuration."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack

from tests.conftest import MRCLAM, ROOT, Rig, control, wait_for

MRCLAM_WORLD = ["--world", f"mrclam:{MRCLAM}", "--duration", "40", "--speed", "4"]


def cli(rig: Rig, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gateway", *args, "--socket", str(rig.sock)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )


def start(rig: Rig, *fake_args: str, daemon_args: tuple[str, ...] = ("--clock-scale", "4")) -> None:
    rig.start_fake(*(fake_args or MRCLAM_WORLD))
    rig.start_daemon(*daemon_args)
    rig.wait_running()


def robots_online(rig: Rig, n: int) -> list[dict]:
    return wait_for(
        lambda: (
            (r := rig.request("ROBOTS")["robots"])
            and sum(x["state"] == "online" for x in r) >= n
            and r
        ),
        30,
        f"{n} robots",
    )


def test_startup_robots_poses_and_cli(rig: Rig) -> None:
    start(rig)
    st = rig.request("STATUS")
    assert st["device"]["firmware"] == "2.6.3" and st["device"]["activated"]
    robots = robots_online(rig, 5)
    assert {r["robot"] for r in robots} == {1, 2, 3, 4, 5}
    r1 = robots[0]
    assert r1["nwk_addr"] == "0x1001" and r1["ieee_addr"] == "00:12:4b:00:00:00:00:01"
    assert 0 < r1["lqi"] <= 255 and r1["firmware"] == "1.0" and r1["relayed"] is False
    poses = wait_for(lambda: len(p := rig.request("POSES")["poses"]) == 5 and p, 20, "poses")
    for p in poses:
        assert p["class"] == "POSE" and p["frame"] == "world" and len(p["cov"]) == 9
        assert "robot_time" in p and p["n_eff"] > 0
    # CLI: human tables, JSON, exit codes.
    out = cli(rig, "robots")
    assert out.returncode == 0 and "online" in out.stdout
    out = cli(rig, "poses", "--json")
    assert out.returncode == 0 and len(json.loads(out.stdout)) == 5
    out = cli(rig, "status")
    assert out.returncode == 0 and "radio: up" in out.stdout
    out = cli(rig, "watch", "--json", "--count", "8")
    objs = [json.loads(x) for x in out.stdout.splitlines()]
    assert objs[0]["class"] == "WATCH" and objs[1]["class"] == "DEVICES"
    assert any(o["class"] == "POSE" for o in objs)
    assert cli(rig, "map").returncode in (0, 1)


def test_cli_exit_code_when_daemon_not_running(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "status", "--socket", str(tmp_path / "none.sock")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert p.returncode == 3 and "not running" in p.stderr


def test_port_unplug_and_return_keeps_state(rig: Rig) -> None:
    # Robots whose odometry resumes after more than rejoin_gap_s of robot time are re-found
    # (held); how long the reconnect takes in robot time depends on the machine's load (at
    # clock scale 4, 2.5 s of wall time is 10 s), so this test, about state kept across an
    # unplug, keeps them tracked: re-finding is tested in test_unknown_start.
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        '[estimator]\nprofile = "mrclam"\n'
        "[estimator.filter.tracking]\nrejoin_gap_s = 120.0\n"
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n"
        "probe_total_s = 5.0\n[serial]\nreconnect_max_s = 1.0\n"
        "[state]\nsnapshot_interval_s = 1.0\n"
    )
    rig.start_fake(*MRCLAM_WORLD)
    rig.start_daemon("--clock-scale", "4", config=cfg)
    rig.wait_running()
    robots_online(rig, 5)
    # A robot is online from its first frame, and has a pose once the reorder window released
    # its hello: the state to keep is every robot's.
    before = wait_for(
        lambda: len(b := {p["robot"]: p for p in rig.request("POSES")["poses"]}) == 5 and b,
        30,
        "every robot's pose",
    )
    with rig.client() as watcher:  # a connected client survives the unplug
        watcher.send({"class": "WATCH", "events": ["link"]})
        assert control(rig.ctl, "unplug 1.5")["ok"]
        wait_for(
            lambda: rig.request("STATUS")["counters"]["link"]["port_lost"] >= 1,
            20,
            "port loss noticed",
        )
        st = rig.wait_running(30)
        assert st["counters"]["link"]["port_opens"] >= 2
        seen = []
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not any(
            o.get("class") == "DEVICE" and o["activated"] for o in seen
        ):
            seen.append(watcher.read())
        assert any(o.get("class") == "DEVICE" and not o["activated"] for o in seen)
        assert any(o.get("class") == "DEVICE" and o["activated"] for o in seen)
    after = {p["robot"]: p for p in rig.request("POSES")["poses"]}
    assert set(after) == set(before)  # no robot state lost
    robots_online(rig, 5)


def test_coordinator_reset_reruns_startup_and_counts_losses(rig: Rig) -> None:
    start(rig)
    robots_online(rig, 5)
    assert control(rig.ctl, "reset")["ok"]
    wait_for(lambda: rig.request("STATUS")["counters"]["link"]["resets_seen"] >= 1, 20, "reset")
    st = rig.wait_running(30)
    assert st["counters"]["link"]["startups"] >= 2
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    time.sleep(1.0)
    fake = control(rig.ctl, "stats")
    reg = rig.request("STATUS")["counters"]["registry"]
    # Every packet the radio could not deliver while it restarted shows up as a sequence gap.
    assert reg["lost"] == fake["dropped_radio"]
    assert reg["messages"] == fake["sent"]
    assert len(rig.request("POSES")["poses"]) == 5


def test_line_faults_counted_and_survived(rig: Rig) -> None:
    start(rig)
    robots_online(rig, 5)
    for cmd in ("garbage 300", "bad-fcs 4", "truncated 2"):
        assert control(rig.ctl, cmd)["ok"]
    wait_for(lambda: rig.request("STATUS")["counters"]["parser"]["bad_fcs"] >= 4, 20, "bad fcs")
    st = rig.request("STATUS")
    p = st["counters"]["parser"]
    # Each injected bad frame is one failure: a bad FCS, or for a truncated frame either a bad
    # FCS (the next frame's bytes completed its claimed length) or a stale partial.
    assert p["bad_fcs"] >= 4
    assert p["bad_fcs"] + p["stale_partial"] == 4 + 2
    assert p["skipped_bytes"] >= 300
    assert st["phase"] == "running"
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    time.sleep(1.0)
    fake = control(rig.ctl, "stats")
    reg = rig.request("STATUS")["counters"]["registry"]
    assert reg["messages"] == fake["sent"] and reg["lost"] == 0  # no valid frame lost


def test_frozen_radio_recovers(rig: Rig) -> None:
    start(rig)
    robots_online(rig, 5)
    assert control(rig.ctl, "freeze 3")["ok"]
    wait_for(
        lambda: rig.request("STATUS")["counters"]["link"]["pings_failed"] >= 1, 20, "ping failure"
    )
    st = rig.wait_running(30)
    assert st["counters"]["link"]["recoveries"] + st["counters"]["link"]["pings_failed"] >= 1
    robots_online(rig, 5)


def test_bootloader_wait_is_skipped(rig: Rig) -> None:
    start(rig, *MRCLAM_WORLD, "--bootloader")
    st = rig.request("STATUS")
    assert st["device"]["bootloader_skipped"] is True
    robots_online(rig, 5)


def test_malformed_requests_get_errors_and_connection_survives(rig: Rig) -> None:
    start(rig)
    with rig.client() as c:
        assert c.version["class"] == "VERSION" and c.version["proto_major"] == 1
        for bad in (
            '{"class": "STATUS"',
            "nonsense",
            '{"no": "class"}',
            "[1,2]",
            '{"class":"WATCH","rate":-1}',
        ):
            c.send(bad)
            reply = c.read()
            assert reply["class"] == "ERROR", bad
        c.send("x" * 10000)  # over the line limit
        assert c.read()["class"] == "ERROR"
        wait_for(lambda: c.request("STATUS")["class"] == "STATUS", 10, "status after errors")
        assert c.request("version")["release"]


def test_msgpack_mode(rig: Rig) -> None:
    start(rig)
    robots_online(rig, 1)
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(10)
        s.connect(str(rig.sock))
        f = s.makefile("rb")
        assert json.loads(f.readline())["class"] == "VERSION"  # always a JSON line on connect
        s.sendall(msgpack.packb({"class": "POLL"}))
        unp = msgpack.Unpacker(raw=False)
        got = []
        while not got:
            unp.feed(s.recv(65536))
            got += list(unp)
    assert got[0]["class"] == "POLL" and got[0]["robots"]


def test_slow_client_is_disconnected_others_unaffected(rig: Rig) -> None:
    start(rig)
    cfg = rig.tmp / "zigloc.toml"
    assert cfg.exists()
    slow = socket.socket(socket.AF_UNIX)
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect(str(rig.sock))
    slow.sendall(b"status\n" * 3000)  # ~6 MB of replies it never reads
    t0 = time.monotonic()
    # Meanwhile another client is served promptly.
    for _ in range(5):
        t = time.monotonic()
        assert rig.request("STATUS")["class"] == "STATUS"
        assert time.monotonic() - t < 2.0
    wait_for(
        lambda: rig.request("STATUS")["counters"]["server"]["stalled"] >= 1,
        30,
        "stalled client dropped",
    )
    assert time.monotonic() - t0 < 30
    slow.close()


def test_bad_config_file_names_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[serial]\nbaudrate = "fast"\n[radio]\nnope = 1\n')
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode == 2
    assert "serial.baudrate" in p.stderr and "radio.nope" in p.stderr
    broken = tmp_path / "broken.toml"
    broken.write_text("[serial\n")
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "run", "--config", str(broken)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert p.returncode == 2 and "not valid TOML" in p.stderr


def test_missing_device_keeps_daemon_serving(rig: Rig) -> None:
    rig.start_daemon()  # no fake coordinator: the port does not exist
    st = wait_for(
        lambda: (s := rig.request("STATUS"))["counters"]["link"]["port_open_failures"] >= 2 and s,
        20,
        "retries",
    )
    assert st["phase"] == "disconnected" and "retrying" in st["status"]
    # The coordinator appears later: the daemon picks it up.
    rig.start_fake(*MRCLAM_WORLD)
    rig.wait_running(30)
    robots_online(rig, 5)


def test_sigterm_writes_snapshot_and_restart_restores(rig: Rig) -> None:
    start(rig)
    robots_online(rig, 5)
    wait_for(lambda: rig.request("STATUS")["counters"]["registry"]["messages"] > 300, 30, "data")
    assert rig.daemon is not None
    assert rig.daemon.stop() == 0
    snap = json.loads((rig.state / "snapshot.json").read_text())
    assert len(snap["poses"]) == 5
    assert (rig.state / "raw.journal").stat().st_size > 1000
    assert rig.fake is not None
    rig.fake.stop()  # no radio traffic after the restart: what is served is what was restored
    rig.start_daemon("--clock-scale", "4")
    poses = rig.request("POSES")["poses"]
    assert {p["robot"] for p in poses} == {1, 2, 3, 4, 5}
    mapped = {lm["id"]: lm for lm in rig.request("MAP")["landmarks"]}
    assert snap["landmarks"] and set(mapped) == {lm["id"] for lm in snap["landmarks"]}
    for lm in snap["landmarks"]:  # the map comes back where it was
        assert abs(mapped[lm["id"]]["x"] - lm["x"]) < 1e-3
        assert abs(mapped[lm["id"]]["y"] - lm["y"]) < 1e-3


def test_doctor_reports_the_fake_radio_and_a_missing_port(rig: Rig, tmp_path: Path) -> None:
    rig.start_fake(*MRCLAM_WORLD, "--bootloader")
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "doctor", "--device", str(rig.tty), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    rep = json.loads(p.stdout)
    assert p.returncode == 0 and rep["protocol"] == "znp" and rep["firmware"] == "2.6.3"
    assert rep["bootloader_skipped"] is True and rep["product"] == "Z-Stack Home 1.2"
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "doctor", "--device", str(tmp_path / "nope"), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert p.returncode == 1 and json.loads(p.stdout)["problem"] == "no such device"


def test_at_dialect_transport_end_to_end(rig: Rig) -> None:
    rig.start_fake(*MRCLAM_WORLD, "--protocol", "at")
    cfg = rig.tmp / "at.toml"
    cfg.write_text(
        '[radio]\nprotocol = "at"\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n'
        "[serial]\nreconnect_max_s = 1.0\n"
    )
    rig.start_daemon("--clock-scale", "4", config=cfg)
    st = rig.wait_running()
    assert st["device"]["protocol"] == "at" and st["device"]["firmware"] == "zigloc-at-1.0"
    robots = robots_online(rig, 5)
    assert robots[0]["ieee_addr"] == "00:12:4b:00:00:00:00:01"
    assert control(rig.ctl, "reset")["ok"]  # +BOOT: start-up runs again
    wait_for(lambda: rig.request("STATUS")["counters"]["link"]["startups"] >= 2, 20, "re-start")
    assert control(rig.ctl, "garbage 200")["ok"]  # binary noise on an AT line
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    time.sleep(1.0)
    fake = control(rig.ctl, "stats")
    st = rig.request("STATUS")
    reg = st["counters"]["registry"]
    # The garbage burst corrupts at most the line it lands in: that message is a counted loss.
    assert reg["messages"] + reg["lost"] == fake["sent"] + fake["dropped_radio"]
    assert fake["sent"] - reg["messages"] <= 1
    assert (
        st["counters"]["parser"].get("noise", 0) + st["counters"]["parser"].get("overlong", 0) >= 1
        or fake["sent"] == reg["messages"]
    )
    assert len(rig.request("POSES")["poses"]) == 5


def test_z_stack_3_scheduled_fault_tcp_and_systemd_notify(rig: Rig, tmp_path: Path) -> None:
    rig.start_fake(*MRCLAM_WORLD, "--z-stack-3", "--fault", "1:garbage:100")
    notify = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(notify))
    ns.settimeout(10)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cfg = tmp_path / "z3.toml"
    cfg.write_text(f'[server]\ntcp = "127.0.0.1:{port}"\n[radio]\nping_interval_s = 1.0\n')
    rig.daemon = None
    from tests.conftest import Proc

    rig.daemon = Proc(
        [
            "run",
            "--config",
            str(cfg),
            "--device",
            str(rig.tty),
            "--socket",
            str(rig.sock),
            "--state-dir",
            str(rig.state),
            "--clock-scale",
            "4",
        ],
        tmp_path / "d.log",
        env={"NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "2000000"},
    )
    msgs = []
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and not any("WATCHDOG=1" in m for m in msgs):
        msgs.append(ns.recv(4096).decode())
    assert any("READY=1" in m for m in msgs) and any("WATCHDOG=1" in m for m in msgs)
    assert any("STATUS=radio" in m for m in msgs)
    st = rig.wait_running()
    assert st["device"]["z_stack_3"] is True
    from gateway.api.client import DaemonClient

    with DaemonClient(f"127.0.0.1:{port}") as c:  # the loopback TCP listener
        assert c.version["class"] == "VERSION"
        wait_for(
            lambda: c.request("STATUS")["counters"]["parser"]["skipped_bytes"] >= 100,
            20,
            "scheduled garbage",
        )
    rig.daemon.p.send_signal(signal.SIGHUP)
    got = []
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end and not any("READY=1" in m for m in got):
        got.append(ns.recv(4096).decode())
    assert any("RELOADING=1" in m for m in got)
    assert rig.request("STATUS")["phase"] == "running"  # still serving after the reload
    ns.close()


def test_tcp_refuses_non_loopback_without_allow_remote(tmp_path: Path) -> None:
    cfg = tmp_path / "remote.toml"
    cfg.write_text('[server]\ntcp = "0.0.0.0:2948"\n')
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "gateway",
            "run",
            "--config",
            str(cfg),
            "--socket",
            str(tmp_path / "s.sock"),
            "--state-dir",
            str(tmp_path / "st"),
            "--device",
            str(tmp_path / "none"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    # Refused when the configuration is read (exit 2, issue 13), not after start-up (was 1).
    assert p.returncode == 2 and "allow_remote" in (p.stdout + p.stderr)


def test_journal_replays_through_the_same_pipeline(rig: Rig) -> None:
    start(rig)
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    time.sleep(1.0)
    live = rig.request("STATUS")["counters"]["registry"]
    assert rig.daemon is not None and rig.daemon.stop() == 0
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "gateway",
            "replay",
            str(rig.state / "raw.journal"),
            "--clock-scale",
            "4",
            "--estimator",
            "ekf-slam",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["registry"]["messages"] == live["messages"]
    assert out["registry"]["lost"] == live["lost"] == 0
    assert out["parser"]["bad_fcs"] == 0
    assert {q["robot"] for q in out["poses"]} == {1, 2, 3, 4, 5}


def test_systemd_socket_activation(tmp_path: Path) -> None:
    import shutil

    if shutil.which("systemd-socket-activate") is None:
        import pytest

        pytest.skip("systemd-socket-activate not installed")
    act = tmp_path / "activated.sock"
    p = subprocess.Popen(
        [
            "systemd-socket-activate",
            "-l",
            str(act),
            sys.executable,
            "-m",
            "gateway",
            "run",
            "--device",
            str(tmp_path / "none"),
            "--socket",
            str(tmp_path / "unused.sock"),
            "--state-dir",
            str(tmp_path / "st"),
            "--log-format",
            "json",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        from gateway.api.client import DaemonClient

        wait_for(act.exists, 20, "activation socket")
        c = wait_for(lambda: DaemonClient(str(act), timeout=10), 30, "activated daemon")
        assert c.version["class"] == "VERSION"
        assert c.request("STATUS")["class"] == "STATUS"
        c.close()
        assert not (tmp_path / "unused.sock").exists()  # it did not bind its own socket
    finally:
        p.terminate()
        p.wait(20)
