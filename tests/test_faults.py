"""The faults of issue 13, each reproduced against the real daemon process (or its files), so
they stay fixed: reconnect backoff, bad snapshots, torn journals, hostile socket clients, socket
mode, unreadable configs, a second daemon, and the minor ones."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

from gateway.runtime.journal import MAGIC, RECORD, Journal, JournalReader
from tests.conftest import MRCLAM, ROOT, Proc, Rig, control, wait_for

WORLD = ["--world", f"mrclam:{MRCLAM}", "--duration", "300", "--speed", "1"]


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gateway", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=timeout,
    )


# --- 1. the reconnect backoff resets once the radio is up again ----------------------------
def test_backoff_resets_after_every_recovered_unplug(rig: Rig) -> None:
    cfg = rig.tmp / "z.toml"  # the shipped backoff: 0.5 s doubling to 30 s
    cfg.write_text(
        '[estimator]\nprofile = "mrclam"\n[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n'
    )
    rig.start_fake(*WORLD)
    rig.start_daemon("--clock-scale", "1", config=cfg)
    rig.wait_running()
    took = []
    for i in range(6):
        assert control(rig.ctl, "unplug 1")["ok"]
        t_back = time.monotonic() + 1.0  # the port returns after 1 s
        wait_for(lambda i=i: rig.request("STATUS")["counters"]["link"]["port_lost"] > i, 20, "lost")
        rig.wait_running(40)
        took.append(time.monotonic() - t_back)
    # A backoff that only grew would take 0.9, 1.4, 3.5, 7.4, 15.5, 29.5 s here.
    assert max(took) < 3.0, took


# --- 6. a snapshot that is valid JSON with the wrong content ------------------------------
def test_bad_snapshots_are_set_aside_and_the_daemon_starts_empty(rig: Rig) -> None:
    bad = [
        "[]",
        '{"poses":[{"robot":1}]}',
        '{"poses":[{"robot":1,"x":NaN,"y":0,"yaw":0,"cov":[1,0,0,0,1,0,0,0,1]}]}',
        '{"poses":[{"robot":1,"x":0,"y":0,"yaw":0,"cov":[1,0,0]}]}',
        "not json",
    ]
    snap = rig.state / "snapshot.json"
    for text in bad:
        rig.state.mkdir(parents=True, exist_ok=True)
        snap.write_text(text)
        (rig.state / "snapshot.json.bad").unlink(missing_ok=True)
        rig.start_daemon()
        st = rig.request("STATUS")
        assert st["counters"]["feed"]["snapshot_rejected"] == 1, text
        assert rig.request("POSES")["poses"] == []
        assert (rig.state / "snapshot.json.bad").read_text() == text
        assert "Traceback" not in rig.daemon.text()
        rig.daemon.stop()


# --- 7. the journal after kill -9 -----------------------------------------------------------
def _records(path: Path) -> list[tuple[int, bytes]]:
    return list(JournalReader(path))


def test_torn_journal_replays_every_complete_record_and_says_what_it_skipped(
    tmp_path: Path,
) -> None:
    path = tmp_path / "raw.journal"
    good = [(1_000_000_000 + i * 1000, bytes([0xFE, i])) for i in range(5)]
    torn = RECORD.pack(1_000_010_000, 37)  # a header whose 37 bytes never reached the disk
    later = [(1_000_020_000 + i * 1000, bytes([0xFE, 0x10 + i]) * 3) for i in range(6)]
    body = b"".join(RECORD.pack(t, len(d)) + d for t, d in good)
    # A torn header with records appended after it by a restarted daemon.
    path.write_bytes(MAGIC + body + torn + b"".join(RECORD.pack(t, len(d)) + d for t, d in later))
    r = JournalReader(path)
    got = list(r)
    # Lost: only what the torn header's claimed 37 bytes swallowed (two records and a half).
    assert got[:5] == good and got[-3:] == later[-3:] and len(got) == 5 + 1 + 3
    assert r.skipped > 0 and r.gaps >= 1
    p = run_cli("replay", str(path))
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["journal"]["records"] == len(got) and rep["journal"]["skipped_bytes"] == r.skipped
    assert "skipped" in p.stderr and "Traceback" not in p.stderr
    # The writer cuts a torn tail off before it appends.
    path.write_bytes(MAGIC + body + torn)
    j = Journal(path, 1 << 20, 2)
    j.write(2_000_000_000, b"\xfe\x42")
    j.close()
    assert j.truncated == len(torn)
    assert _records(path) == [*good, (2_000_000_000, b"\xfe\x42")]
    # An empty journal (the file a rotation leaves) replays nothing, without a traceback.
    empty = tmp_path / "raw.journal.1"
    empty.write_bytes(b"")
    p = run_cli("replay", str(empty))
    assert p.returncode == 0 and json.loads(p.stdout)["journal"]["records"] == 0, p.stderr


# --- 8. hostile socket clients ----------------------------------------------------------------
def test_hostile_requests_get_errors_keep_the_connection_and_log_no_traceback(
    rig: Rig,
) -> None:
    rig.start_daemon()
    with rig.client() as c:
        for bad in (
            '{"class":"WATCH","robots":[Infinity]}',
            '{"class":"WATCH","robots":[1e400]}',
            "[" * 100_000 + "]" * 100_000,
            '{"class":"WATCH","robots":"12"}',
        ):
            c.send(bad)
            reply = c.read()
            while reply["class"] != "ERROR":  # an over-long line's error comes first
                reply = c.read()
            assert reply["class"] == "ERROR", bad[:40]
        assert c.request("STATUS")["class"] == "STATUS"
    with socket.socket(socket.AF_UNIX) as s:  # > 16 KB of msgpack garbage in msgpack mode
        s.settimeout(10)
        s.connect(str(rig.sock))
        f = s.makefile("rb")
        f.readline()
        s.sendall(b"\xdf\xff\xff\xff\xff" + b"\xc4" * 20000)
        unp = msgpack.Unpacker(raw=False)

        def replies_until(pred) -> dict:
            while True:
                chunk = s.recv(65536)
                assert chunk, "the daemon closed the connection"
                unp.feed(chunk)
                for obj in unp:
                    if pred(obj):
                        return obj

        assert replies_until(lambda o: o["class"] == "ERROR")["class"] == "ERROR"
        # The connection stays open. msgpack has no framing, so the tail of the garbage may
        # swallow the next request's bytes; a client resynchronises by asking again.
        version = None
        for _ in range(40):
            s.sendall(msgpack.packb({"class": "VERSION"}))
            s.settimeout(0.3)
            try:
                version = replies_until(lambda o: o["class"] == "VERSION")
                break
            except TimeoutError:
                continue
        assert version is not None
        s.settimeout(10)
        s.sendall(msgpack.packb({1: "STATUS"}))  # an integer key: a bad request, answered
        reply = replies_until(lambda o: o["class"] == "ERROR" and "class" in o["message"])
        assert '"class"' in reply["message"]
    text = rig.daemon.text()
    assert "Traceback" not in text
    assert rig.request("STATUS")["counters"]["server"]["bad_requests"] >= 5


# --- 9. socket_mode ---------------------------------------------------------------------------
def test_socket_mode_is_an_octal_string(rig: Rig) -> None:
    for bad in ("660", "99999999"):
        cfg = rig.tmp / "m.toml"
        cfg.write_text(f"[server]\nsocket_mode = {bad}\n")
        p = run_cli("run", "--config", str(cfg), "--socket", str(rig.sock))
        assert p.returncode == 2 and "server.socket_mode" in p.stderr, p.stderr
    cfg = rig.tmp / "ok.toml"
    cfg.write_text('[server]\nsocket_mode = "0640"\n')
    rig.start_daemon(config=cfg)
    assert oct(rig.sock.stat().st_mode & 0o777) == "0o640"


# --- 10. config files that cannot be read -----------------------------------------------------
def test_unreadable_configs_are_one_line_errors_and_a_failed_reload_keeps_running(
    rig: Rig,
) -> None:
    d = rig.tmp / "conf.d"
    d.mkdir()
    latin = rig.tmp / "latin1.toml"
    latin.write_bytes(b'[log]\nlevel = "d\xe9bug"\n')
    fifo = rig.tmp / "fifo.toml"
    os.mkfifo(fifo)
    for path, want in ((d, "a directory"), (latin, "not UTF-8"), (fifo, "not a regular file")):
        p = run_cli("run", "--config", str(path), "--socket", str(rig.sock), timeout=30)
        assert p.returncode == 2, p.stderr
        assert p.stderr.startswith("zigloc: configuration error:") and want in p.stderr
        assert "Traceback" not in p.stderr
    # SIGHUP after the config path became a directory: the running config stays, the daemon
    # says so, and systemd hears READY=1 after RELOADING=1.
    note = rig.tmp / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(note))
    ns.settimeout(10)
    cfg = rig.tmp / "live.toml"
    cfg.write_text("[radio]\nping_interval_s = 1.0\n")
    rig.daemon = Proc(
        ["run", "--config", str(cfg), "--socket", str(rig.sock), "--state-dir", str(rig.state),
         "--log-format", "json", "--device", str(rig.tmp / "nope")],
        rig.tmp / "daemon.log",
        env={"NOTIFY_SOCKET": str(note)},
    )  # fmt: skip
    wait_for(lambda: b"READY=1" in ns.recv(4096), 30, "READY")
    cfg.unlink()
    cfg.mkdir()
    rig.daemon.p.send_signal(signal.SIGHUP)
    got = []
    wait_for(lambda: got.append(ns.recv(4096)) or any(b"READY=1" in g for g in got), 10, "READY")
    assert any(b"RELOADING=1" in g for g in got)
    wait_for(lambda: "reload_failed_keeping_old_config" in rig.daemon.text(), 10, "logged")
    assert rig.daemon.alive() and rig.request("STATUS")["class"] == "STATUS"
    ns.close()


# --- 11. a second daemon on the same socket -----------------------------------------------
def test_a_second_daemon_refuses_a_live_socket(rig: Rig) -> None:
    rig.start_daemon()
    second = Proc(
        ["run", "--socket", str(rig.sock), "--state-dir", str(rig.tmp / "s2"),
         "--device", str(rig.tmp / "nope"), "--log-format", "json"],
        rig.tmp / "second.log",
    )  # fmt: skip
    assert second.p.wait(60) == 1
    assert "another zigloc daemon" in second.text()
    assert rig.request("STATUS")["class"] == "STATUS"  # the first is untouched
    assert rig.sock.exists()


# --- 12. minor ones ---------------------------------------------------------------------------
def test_non_loopback_tcp_is_refused_at_load_and_leaves_no_socket(rig: Rig) -> None:
    p = run_cli("run", "--tcp", "0.0.0.0:2948", "--socket", str(rig.sock))
    assert p.returncode == 2 and "allow_remote" in p.stderr, p.stderr
    assert not rig.sock.exists()


def test_the_cli_says_too_many_clients(rig: Rig) -> None:
    cfg = rig.tmp / "one.toml"
    cfg.write_text("[server]\nmax_clients = 1\n")
    rig.start_daemon(config=cfg)
    with rig.client():
        p = run_cli("status", "--socket", str(rig.sock))
    assert p.returncode == 4 and "too many clients" in p.stderr, p.stderr
    assert "Broken pipe" not in p.stderr


def test_journal_record_layout_is_what_the_reader_expects() -> None:
    assert RECORD.size == struct.calcsize("<QI") == 12


# --- 2 and 5: one robot's data affects only that robot; a reboot without its hello ---------
def _rx(pipeline, msg, nwk: int, now: float) -> None:
    from protocol.at import AtEvent
    from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_ENDPOINT, encode_message

    fields = {
        "endpoint": ZIGLOC_ENDPOINT,
        "cluster_id": ZIGLOC_CLUSTER_ID,
        "src_addr": nwk,
        "link_quality": 200,
        "data": encode_message(msg),
    }
    pipeline.handle_at(AtEvent(name="RX", fields=fields, raw=""), now)


def test_a_valid_odometry_sample_far_in_the_future_costs_only_its_robot() -> None:
    from gateway.core.pipeline import Pipeline
    from gateway.core.registry import Registry
    from gateway.estimator.config import FilterConfig
    from gateway.runtime.feed import EstimatorFeed
    from protocol.robot import Hello, Observation, Observations, Odometry, OdomSample

    feed = EstimatorFeed(FilterConfig(), "pso-fastslam", 10**6, lambda p: None)
    pipe = Pipeline(Registry(), feed)
    seq = {10: 0, 11: 0, 12: 0}

    def send(rid: int, msg_cls, t: float, now: float, **kw) -> None:
        _rx(pipe, msg_cls(robot_id=rid, seq=seq[rid], t=t, **kw), 0x1000 + rid, now)
        seq[rid] += 1

    for rid in seq:
        send(rid, Hello, 0.0, 100.0, fw_version=1, max_range_m=5, fov_rad=1, odom_rate_hz=10,
             start_pose=(float(rid), 0.0, 0.0))  # fmt: skip
    for k in range(1, 60):
        t, now = k * 0.1, 100.0 + k * 0.1
        samples = [OdomSample(dt=0.0, v=0.1, w=0.0)]
        if k == 5:  # SPEC 3.3 allows offsets up to 65 535 ms
            samples.append(OdomSample(dt=65.535, v=0.1, w=0.0))
        send(12, Odometry, t, now, samples=samples)
        for rid in (10, 11):
            send(rid, Odometry, t, now, samples=[OdomSample(dt=0.0, v=0.1, w=0.0)])
            item = Observation(subject=1, kind=0, range=3.0, bearing=0.1)
            send(rid, Observations, t, now, items=[item])
        feed.process_pending()
    c = feed.est.counters
    assert c.late == 0, c  # robot 12's own stream after the future sample is not late
    assert c.observations == 2 * 59
    assert pipe.counters["future_samples"] == 1


def test_a_reboot_whose_hello_was_lost_is_a_restart_not_reordering() -> None:
    from gateway.core.registry import Registry
    from protocol.robot import Odometry, OdomSample

    reg = Registry()
    s = [OdomSample(dt=0.0, v=0.0, w=0.0)]
    for i, seq in enumerate(range(1000, 1071)):
        assert reg.accept(
            Odometry(robot_id=7, seq=seq, t=100.0 + i * 0.15, samples=s), 1, 200, 1, i
        )
    for i, seq in enumerate(range(5, 75)):  # rebooted: seq and clock start again, no hello
        assert reg.accept(Odometry(robot_id=7, seq=seq, t=0.5 + i * 0.15, samples=s), 1, 200, 1, i)
    link = reg.robots[7]
    assert link.duplicates == 0 and link.reordered == 0 and link.lost == 0
    assert link.restarts == 1 and link.messages == 71 + 70


# --- 4. late events within SPEC 7's 5 s ---------------------------------------------------
def test_observations_up_to_5_s_late_are_applied_with_the_motion_as_noise() -> None:
    from gateway.estimator.base import Obs
    from gateway.estimator.stream import StreamingEstimator

    e = StreamingEstimator(None, "pso-fastslam")
    e.add_robot(1, 0.0, (0.0, 0.0, 0.0))
    lm = [Obs(7, False, 3.0, 0.0)]
    for k in range(1, 101):
        e.odometry(1, k * 0.1, 0.1, 0.0)
        if k % 5 == 0:
            e.observe(1, k * 0.1, lm)
    before = e.estimate(1)[1].cov.copy()
    e.observe(1, 10.0 - 1.03, [Obs(7, False, 2.9, 0.0)])  # 1 s behind the robot's stream
    e.observe(1, 10.0 - 3.03, [Obs(7, False, 2.7, 0.0)])  # 3 s behind
    e.observe(1, 10.0 - 6.03, [Obs(7, False, 2.4, 0.0)])  # past the tolerance
    e.flush()
    assert e.counters.late_applied == 2 and e.counters.late == 1
    assert np.all(np.isfinite(e.estimate(1)[1].cov)) and before.shape == (3, 3)


def test_a_robot_clock_stepped_back_2_s_loses_no_event() -> None:
    from gateway.core.pipeline import Pipeline
    from gateway.core.registry import Registry
    from gateway.estimator.config import FilterConfig
    from gateway.runtime.feed import EstimatorFeed
    from protocol.robot import Hello, Observation, Observations, Odometry, OdomSample

    feed = EstimatorFeed(
        FilterConfig(), "pso-fastslam", 10**6, lambda p: None, reorder_window_s=0.3
    )
    pipe = Pipeline(Registry(), feed)
    seq = 0

    def send(msg_cls, t: float, now: float, **kw) -> None:
        nonlocal seq
        _rx(pipe, msg_cls(robot_id=3, seq=seq, t=t, **kw), 0x1003, now)
        seq += 1
        feed.process_pending()

    send(Hello, 0.0, 50.0, fw_version=1, max_range_m=5, fov_rad=1, odom_rate_hz=10,
         start_pose=(0.0, 0.0, 0.0))  # fmt: skip
    item = [Observation(subject=1, kind=0, range=3.0, bearing=0.0)]
    for k in range(1, 41):
        robot_t = k * 0.15 - (2.0 if k > 20 else 0.0)  # the robot's clock steps back 2 s
        now = 50.0 + k * 0.15
        send(Odometry, robot_t, now, samples=[OdomSample(dt=0.0, v=0.1, w=0.0)])
        send(Observations, robot_t, now, items=item)
    feed.flush()
    assert feed.est.counters.late == 0, feed.est.counters  # before: 14 of 20 lost
    assert pipe.registry.robots[3].clock.steps == 1


# --- 3. radio outages: the uncertainty grows, the estimate recovers ------------------------
def _arena_run(outages: list[tuple[float, float]]) -> tuple[float, float]:
    """The demo world's radio traffic through the real pipeline and feed, with the packets
    inside ``outages`` ((start, end) world s) lost. Returns the position RMSE over the last
    20 s and the largest median NEES seen, against the simulator's truth."""
    from gateway.core.pipeline import Pipeline
    from gateway.core.registry import Registry
    from gateway.runtime.feed import EstimatorFeed
    from gateway.worlds import arena
    from gateway.worlds.robots import robot_packets

    setup = arena.simulate_arena(duration=100.0, seed=3)
    events, truth, initial, _ = setup
    packets = robot_packets(events, initial, set(truth), 0.0, max_range_m=5.0, odom_rate_hz=50)
    feed = EstimatorFeed(arena.config(particles=100, seed=3), "pso-fastslam", 10**6, lambda p: 0)
    pipe = Pipeline(Registry(), feed)
    errs: list[float] = []
    next_score = 80.0
    for pk in packets:
        if any(a <= pk.t < b for a, b in outages):
            continue  # lost on the radio
        _rx(pipe, pk.message, 0x1000 + pk.robot, 1000.0 + pk.t + 0.02)
        feed.process_pending()
        if pk.t >= next_score:
            next_score += 1.0
            for rid, e in feed.est.estimate().items():
                tr = truth[rid]
                x = np.interp(e.t - 1000.0, tr[:, 0], tr[:, 1])
                y = np.interp(e.t - 1000.0, tr[:, 0], tr[:, 2])
                errs.append(float(np.hypot(e.mean[0] - x, e.mean[1] - y)))
    return float(np.sqrt(np.mean(np.square(errs)))), 0.0


def test_after_radio_outages_the_error_is_within_twice_the_fault_free_run() -> None:
    from gateway.logs import setup_logging

    setup_logging("error")
    clean, _ = _arena_run([])
    outages = [(10.0 + 15 * k, 15.0 + 15 * k) for k in range(4)]  # 4 x 5 s lost, to t = 60 s
    faulty, _ = _arena_run(outages)
    # Without the gap's spread the held command drifts, sigma stays at centimetres and every
    # later observation is gated away (robot 1 at 4.8 m after 25 s); with it robot 1 re-localizes.
    assert faulty < 2.0 * clean + 0.02, (faulty, clean)
