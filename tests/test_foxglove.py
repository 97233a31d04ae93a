"""Foxglove: the live WebSocket server read by a client that is not zigloc's (the
``websockets`` library speaking ws-protocol: advertise -> subscribe -> decode), the MCAP
recordings read back with the ``mcap`` package's readers (a clean close, and a ``kill -9``),
``zigloc export`` of an MRCLAM7 journal against ``zigloc replay``'s TUM export, and the bad
inputs that must each be one line."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import websockets
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from gateway.outputs.foxglove.channels import TOPICS, ChannelBuilder, ellipse, fault_log
from gateway.outputs.foxglove.live import WebSocketSink
from tests.conftest import MRCLAM, ROOT, Rig, control, free_port, wait_for

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]  # the SDK answers the second
TOL = 1e-6


def _zigloc(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gateway", *args], capture_output=True, text=True, cwd=ROOT,
        timeout=120, check=check,
    )  # fmt: skip


def _yaw(q: dict[str, float]) -> float:
    return 2 * math.atan2(q["z"], q["w"])


def _cov_of_ellipse(cyl: dict[str, Any]) -> np.ndarray:
    """The 2x2 covariance a 1-sigma ellipse cylinder stands for."""
    a, b = cyl["size"]["x"] / 2, cyl["size"]["y"] / 2
    th = _yaw(cyl["pose"]["orientation"])
    r = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return r @ np.diag([a * a, b * b]) @ r.T


class FoxgloveClient:
    """A ws-protocol client written from the protocol, not from zigloc's code: it subscribes
    to every channel advertised, and keeps every message it receives (topic, log time,
    decoded JSON). ``stall`` subscribes and then never reads."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.channels: dict[int, dict[str, Any]] = {}
        self.subs: dict[int, dict[str, Any]] = {}
        self.messages: list[tuple[str, int, dict[str, Any]]] = []
        self.subprotocol: str | None = None
        self.pose_arrivals: list[float] = []  # monotonic s when each pose came

    async def run(self, until: asyncio.Event, stall: bool = False) -> None:
        async with websockets.connect(
            self.url, subprotocols=SUBPROTOCOLS, max_size=None, max_queue=1 if stall else 16
        ) as ws:
            self.subprotocol = ws.subprotocol
            while not until.is_set():
                if stall and self.subs:
                    await asyncio.sleep(0.1)  # subscribed, reads nothing more
                    continue
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    op = json.loads(m)
                    if op["op"] == "advertise":
                        new = []
                        for c in op["channels"]:
                            self.channels[c["id"]] = c
                            sid = len(self.subs) + 1
                            self.subs[sid] = c
                            new.append({"id": sid, "channelId": c["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                assert m[0] == 0x01  # Message Data: opcode, u32 subscription, u64 log time
                sid, log_ns = struct.unpack_from("<IQ", m, 1)
                topic = self.subs[sid]["topic"]
                self.messages.append((topic, log_ns, json.loads(m[13:])))
                if topic == "/tf":
                    self.pose_arrivals.append(time.monotonic())

    def last(self, prefix: str) -> dict[str, dict[str, Any]]:
        out = {}
        for topic, _, msg in self.messages:
            if topic.startswith(prefix):
                out[topic] = msg
        return out


def read_mcap_stream(path: Path) -> tuple[dict[int, Schema], dict[int, Channel], list[Message]]:
    """Every record up to the last complete one (a torn file has no summary)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    with path.open("rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    messages.append(rec)
        except (McapError, EOFError):
            pass  # the torn end
    return schemas, channels, messages


def _transforms(items: list[tuple[str, int, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Every transform of every ``/tf`` message (``foxglove.FrameTransforms``), in order."""
    return [tf for topic, _, msg in items if topic == "/tf" for tf in msg["transforms"]]


def _pose_rows(items: list[tuple[str, int, dict[str, Any]]]) -> dict[tuple[str, int], tuple]:
    """(frame robot_<id>, stamp ns) -> (x, y, yaw) of each robot's transform."""
    out = {}
    for tf in _transforms(items):
        ts = tf["timestamp"]
        p = tf["translation"]
        out[(tf["child_frame_id"], ts["sec"] * 10**9 + ts["nsec"])] = (
            p["x"], p["y"], _yaw(tf["rotation"]),
        )  # fmt: skip
    return out


def test_a_foxglove_client_sees_zigloc_poses_and_map_and_the_recording_matches(rig: Rig) -> None:
    port = free_port()
    rec = rig.tmp / "rec"
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        '[estimator]\nprofile = "generic"\n'
        f'[foxglove]\nlisten = "127.0.0.1:{port}"\ntruth_control = "{rig.ctl}"\n'
        f'[record]\nmcap = "{rec}"\n'
    )
    rig.start_fake("--world", "sim:mrclam-arena", "--duration", "45", "--speed", "3")
    rig.start_daemon("--clock-scale", "3", config=cfg)
    url = f"ws://127.0.0.1:{port}"
    good, stalled = FoxgloveClient(url), FoxgloveClient(url)
    recorder_file = rig.tmp / "recorded.mcap"
    done: dict[str, Any] = {}

    async def session() -> None:
        stop = asyncio.Event()
        tasks = [asyncio.create_task(good.run(stop)), asyncio.create_task(stalled.run(stop, True))]
        recorder = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gateway", "record", str(recorder_file), "--url", url, cwd=ROOT
        )
        t_end = time.monotonic() + 40
        while time.monotonic() < t_end and (
            not recorder_file.exists() or recorder_file.stat().st_size < 3 * 8192
        ):
            await asyncio.sleep(0.2)  # a few chunks written
        await asyncio.sleep(0.3)
        recorder.send_signal(signal.SIGKILL)  # the recorder dies mid-chunk
        await recorder.wait()
        while not control(rig.ctl, "stats")["finished"]:
            await asyncio.sleep(0.2)
        done["world_end"] = time.monotonic()
        # The world has ended; once the estimator is idle and a snapshot tick has gone out,
        # what a client last saw is the daemon's current state.
        while rig.request("STATUS")["counters"]["feed"]["depth"]:
            await asyncio.sleep(0.1)
        await asyncio.sleep(2.5)
        done["poses"] = json.loads(_zigloc("poses", "--json", "--socket", str(rig.sock)).stdout)
        done["map"] = json.loads(_zigloc("map", "--json", "--socket", str(rig.sock)).stdout)
        await asyncio.sleep(1.5)
        done["status"] = rig.request("STATUS")
        stop.set()
        await asyncio.gather(*tasks)

    asyncio.run(session())
    assert rig.daemon is not None and rig.daemon.stop() == 0  # SIGTERM: the recording is closed

    # What the client was offered: Foxglove's own schema names, the frames map -> robot_<id>.
    names = {c["topic"]: c["schemaName"] for c in good.channels.values()}
    assert good.subprotocol in SUBPROTOCOLS
    assert names["/robots/poses"] == "foxglove.PosesInFrame"
    assert names["/tf"] == "foxglove.FrameTransforms"
    assert names["/scene/landmarks"] == names["/scene/robots"] == "foxglove.SceneUpdate"
    assert names["/zigloc/log"] == "foxglove.Log"
    assert {"/zigloc/links", "/zigloc/status", "/zigloc/estimates"} <= set(names)
    tfs = _transforms(good.messages)
    assert tfs and {tf["parent_frame_id"] for tf in tfs} == {"map"}
    truth = good.last("/truth/robots/")  # the simulator's true poses, on their own topics
    assert names["/truth/robots/1/pose"] == "foxglove.PoseInFrame" and len(truth) >= 3

    # Poses: each robot's last transform map -> robot_<id> is `zigloc poses --json`, to 1e-6;
    # the last /robots/poses has them all, in robot id order.
    last = {tf["child_frame_id"]: tf for tf in tfs}
    fixed = sorted((p for p in done["poses"] if p["mode"] == 3), key=lambda p: p["robot"])
    assert len(fixed) >= 3
    for p in fixed:
        tf = last[f"robot_{p['robot']}"]
        pos = tf["translation"]
        assert abs(pos["x"] - p["x"]) <= TOL and abs(pos["y"] - p["y"]) <= TOL
        assert abs(math.remainder(_yaw(tf["rotation"]) - p["yaw"], math.tau)) <= TOL
        assert tf["timestamp"]["sec"] > 1.7e9  # Unix time
    every = good.last("/robots/poses")["/robots/poses"]
    assert every["frame_id"] == "map" and len(every["poses"]) == len(fixed)
    for p, q in zip(fixed, every["poses"], strict=True):
        assert abs(q["position"]["x"] - p["x"]) <= TOL and abs(q["position"]["y"] - p["y"]) <= TOL

    # Landmarks: the last map update is `zigloc map --json`: position and 1-sigma ellipse.
    scene = good.last("/scene/landmarks")["/scene/landmarks"]
    ents = {e["id"]: e for e in scene["entities"]}
    assert done["map"] and len(ents) == len(done["map"])
    for lm in done["map"]:
        e = ents[f"landmark_{lm['id']}"]
        cyl = e["cylinders"][0]
        assert abs(cyl["pose"]["position"]["x"] - lm["x"]) <= TOL
        assert abs(cyl["pose"]["position"]["y"] - lm["y"]) <= TOL
        assert np.abs(_cov_of_ellipse(cyl) - np.reshape(lm["cov"], (2, 2))).max() <= TOL
        kind = {kv["key"]: kv["value"] for kv in e["metadata"]}["kind"]
        assert kind == ("surveyed" if lm.get("surveyed") else "mapped")

    # The stalled client did not hold the others back: the good one got poses all along,
    # and the daemon's own socket and estimator kept up.
    arrivals = np.array([t for t in good.pose_arrivals if t < done["world_end"] - 1.0])
    # Poses kept coming to the end of the world (a stall would end them); the gaps allow for
    # a 2-core machine shared with other jobs (load average 20 measured: 5.5 s once).
    assert len(arrivals) > 30 and np.diff(arrivals).max() < 10.0
    assert arrivals[-1] > done["world_end"] - 6.0
    assert len(stalled.messages) < len(good.messages) / 2
    feed = done["status"]["counters"]["feed"]
    assert feed["dropped_observations"] == 0 and feed["dropped_odometry"] == 0
    fox = done["status"]["counters"]["foxglove"]
    assert fox["build_errors"] == 0 and "dropped" in fox

    # The daemon's recording, closed cleanly: every channel has its schema, and its poses are
    # the socket's at the same times.
    files = sorted(rec.glob("zigloc-*.mcap"))
    assert len(files) == 1
    with files[0].open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            assert ch.schema_id in summary.schemas and summary.schemas[ch.schema_id].name
        recorded = [
            (ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()
        ]
    socket_poses = _pose_rows(good.messages)
    file_poses = _pose_rows(recorded)
    common = set(socket_poses) & set(file_poses)
    assert len(common) >= 0.9 * len(socket_poses)
    for key in common:
        assert np.allclose(socket_poses[key], file_poses[key], atol=TOL, rtol=0)

    # `zigloc record`, killed with -9: readable up to its last complete chunk.
    schemas, channels, messages = read_mcap_stream(recorder_file)
    assert len(messages) > 50
    for m in messages:
        ch = channels[m.channel_id]
        assert ch.schema_id in schemas and schemas[ch.schema_id].name
    killed = _pose_rows([(channels[m.channel_id].topic, 0, json.loads(m.data)) for m in messages])
    assert killed and set(killed) <= set(file_poses)
    for key, v in killed.items():
        assert np.allclose(v, file_poses[key], atol=TOL, rtol=0)


def test_export_of_an_mrclam7_journal_is_replays_trajectory(rig: Rig, tmp_path: Path) -> None:
    """A journal recorded through the radio (30 s of MRCLAM7 at 10x), exported to MCAP, has
    the trajectory `zigloc replay --trajectory-dir` writes as TUM, to 1e-6."""
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", "30", "--speed", "10")
    rig.start_daemon("--clock-scale", "10")
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "the world's end")
    time.sleep(0.5)
    rig.stop()
    journal = rig.state / "raw.journal"
    cfg = str(rig.tmp / "zigloc.toml")
    out = tmp_path / "mrclam7.mcap"
    # Each in its own process, as a user runs them.
    res = json.loads(
        _zigloc("export", str(journal), "--mcap", str(out), "--config", cfg,
                "--clock-scale", "10", "--raw").stdout
    )  # fmt: skip
    assert res["robots"] == [1, 2, 3, 4, 5]
    _zigloc("replay", str(journal), "--config", cfg, "--clock-scale", "10",
            "--trajectory-dir", str(tmp_path / "tum"))  # fmt: skip

    topics, rows = _transform_rows(out)
    assert {"/zigloc/raw/znp", "/zigloc/raw/robot", "/scene/landmarks"} <= topics
    _assert_same_as_tum(rows, tmp_path / "tum")


def test_export_of_the_mrclam7_directory_is_evals_trajectory(tmp_path: Path) -> None:
    """The MRCLAM7 directory exported to MCAP has the trajectory `zigloc eval mrclam
    --trajectory-dir` writes as TUM, to 1e-6, with the ground truth beside it."""
    out = tmp_path / "eval.mcap"
    res = json.loads(_zigloc("export", str(MRCLAM), "--duration", "20", "--mcap", str(out)).stdout)
    assert res["robots"] == [1, 2, 3, 4, 5] and res["rmse_position_m"] < 0.2
    _zigloc("eval", "mrclam", str(MRCLAM), "--duration", "20",
            "--trajectory-dir", str(tmp_path / "tum"))  # fmt: skip
    topics, rows = _transform_rows(out)
    assert {"/truth/robots/1/pose", "/robots/poses", "/scene/landmarks"} <= topics
    _assert_same_as_tum(rows, tmp_path / "tum")


def _transform_rows(path: Path) -> tuple[set[str], dict[int, np.ndarray]]:
    """The file's topics, and each robot's (t, x, y, yaw) rows from ``/tf`` in file order."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        rows: dict[int, list[tuple[float, float, float, float]]] = {}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            if ch.topic != "/tf":  # in the order written (times may repeat)
                continue
            for tf in json.loads(m.data)["transforms"]:
                ts, p = tf["timestamp"], tf["translation"]
                rows.setdefault(int(tf["child_frame_id"].removeprefix("robot_")), []).append(
                    (ts["sec"] + ts["nsec"] / 1e9, p["x"], p["y"], _yaw(tf["rotation"]))
                )
    return topics, {rid: np.array(r) for rid, r in rows.items()}


def _assert_same_as_tum(rows: dict[int, np.ndarray], tum_dir: Path) -> None:
    from gateway.tools.tum import read_tum

    for rid in range(1, 6):
        tum, a = read_tum(tum_dir / f"robot{rid}.tum"), rows[rid]
        assert a.shape == tum.shape and len(a) > 20
        assert np.abs(a[:, :3] - tum[:, :3]).max() <= TOL
        assert np.abs(np.remainder(a[:, 3] - tum[:, 3] + np.pi, 2 * np.pi) - np.pi).max() <= TOL


def test_the_daemons_recording_survives_a_kill_9(rig: Rig) -> None:
    """The daemon's own recorder (``[record]``, 4 KiB chunks) killed with -9 mid-run: the file
    has no footer, and the stream reader reads it up to its last complete chunk, every
    channel with its schema, the transforms the robots' poses."""
    rec = rig.tmp / "rec"
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text(
        f'[estimator]\nprofile = "generic"\n[record]\nmcap = "{rec}"\nchunk_bytes = 4096\n'
    )
    rig.start_fake("--world", "load:5", "--duration", "30")  # bench/load.py's world: fast
    rig.start_daemon(config=cfg)

    def chunks_on_disk() -> Path | None:
        files = list(rec.glob("zigloc-*.mcap"))
        return files[0] if files and files[0].stat().st_size >= 8 * 1024 else None

    path = wait_for(chunks_on_disk, 40, "a few chunks recorded")
    assert rig.daemon is not None and rig.daemon.stop(signal.SIGKILL) == -signal.SIGKILL
    data = path.read_bytes()
    assert not data.endswith(b"\x89MCAP0\r\n")  # torn: no footer, no summary
    schemas, channels, messages = read_mcap_stream(path)
    assert len(messages) > 20
    for m in messages:
        ch = channels[m.channel_id]
        assert ch.schema_id in schemas and schemas[ch.schema_id].name
    topics = {channels[m.channel_id].topic for m in messages}
    assert {"/tf", "/robots/poses", "/zigloc/estimates"} <= topics
    tfs = _transforms([(channels[m.channel_id].topic, 0, json.loads(m.data)) for m in messages])
    assert len({tf["child_frame_id"] for tf in tfs}) >= 3
    assert all(tf["parent_frame_id"] == "map" for tf in tfs)


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    remote = tmp_path / "remote.toml"
    remote.write_text('[foxglove]\nlisten = "0.0.0.0:8765"\n')
    p = _zigloc("run", "--config", str(remote), "--state-dir", str(tmp_path), check=False)
    assert p.returncode == 2 and "allow_remote" in p.stderr and p.stderr.count("\n") == 1

    not_journal = tmp_path / "notes.txt"
    not_journal.write_text("not a journal\n")
    p = _zigloc("export", str(not_journal), "--mcap", str(tmp_path / "o.mcap"), check=False)
    assert p.returncode == 2 and "not a zigloc journal" in p.stderr
    assert p.stderr.count("\n") == 1 and not (tmp_path / "o.mcap").exists()

    p = _zigloc("record", str(tmp_path / "r.mcap"), "--url", f"ws://127.0.0.1:{free_port()}",
                check=False)  # fmt: skip
    assert p.returncode == 3 and "no Foxglove server" in p.stderr and p.stderr.count("\n") == 1


def test_unwritable_record_directory_stops_the_start_with_one_line(rig: Rig) -> None:
    cfg = rig.tmp / "zigloc.toml"
    cfg.write_text('[estimator]\nprofile = "mrclam"\n[record]\nmcap = "/proc/zigloc-records"\n')
    controller, port = os.openpty()  # a pseudo-terminal: the start fails before it is opened
    try:
        p = _zigloc(
            "run", "--config", str(cfg), "--device", os.ttyname(port), "--socket",
            str(rig.sock), "--state-dir", str(rig.state), "--log-format", "json", check=False,
        )  # fmt: skip
    finally:
        os.close(controller)
        os.close(port)
    assert p.returncode == 1
    errors = [json.loads(line) for line in p.stdout.splitlines() + p.stderr.splitlines()
              if '"error"' in line and "server_start_failed" in line]  # fmt: skip
    assert len(errors) == 1 and "not writable" in errors[0]["error"]


def test_channels_are_pure_values() -> None:
    """The ellipse is the covariance's 1 sigma; faults become Log levels; landmarks that
    leave the map are deleted from the scene."""
    cov = [0.09, 0.03, 0.0, 0.03, 0.04, 0.0, 0.0, 0.0, 0.01]
    major, minor, angle = ellipse(cov, 3)
    r = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    back = r @ np.diag([major**2, minor**2]) @ r.T
    assert np.allclose(back, [[0.09, 0.03], [0.03, 0.04]], atol=1e-12)
    b = ChannelBuilder(epoch_s=100.0)
    pose = {"class": "POSE", "robot": 2, "time": 1.5, "mode": 3, "x": 1.0, "y": 2.0,
            "yaw": 0.5, "cov": cov}  # fmt: skip
    other = {**pose, "robot": 1, "time": 1.4, "x": -1.0}
    msgs = b.pose_tick([pose, other])  # one tick, two robots: one message per topic
    assert [m.topic for m in msgs] == ["/tf", "/robots/poses", "/zigloc/estimates",
                                       "/scene/robots"]  # fmt: skip
    assert all(m.stamp_ns == 101_500_000_000 for m in msgs)  # the newest pose's time
    tfs = msgs[0].value()["transforms"]  # format-string JSON, as json.loads reads it
    assert [tf["child_frame_id"] for tf in tfs] == ["robot_2", "robot_1"]
    assert tfs[0]["translation"] == {"x": 1.0, "y": 2.0, "z": 0.0}
    assert abs(2 * math.atan2(tfs[0]["rotation"]["z"], tfs[0]["rotation"]["w"]) - 0.5) < 1e-8
    assert tfs[0]["timestamp"] == {"sec": 101, "nsec": 500_000_000}
    assert tfs[1]["timestamp"] == {"sec": 101, "nsec": 400_000_000}
    every = msgs[1].value()  # every robot with a fix, in id order
    assert [q["position"]["x"] for q in every["poses"]] == [-1.0, 1.0]
    assert [e["robot"] for e in msgs[2].value()["robots"]] == [1, 2]
    assert len(msgs[3].value()["entities"]) == 2
    later = b.pose_tick([{**pose, "time": 1.6}])  # estimates and scene not due yet
    assert [m.topic for m in later] == ["/tf", "/robots/poses"]
    assert len(later[1].value()["poses"]) == 2  # robot 1 is still drawn
    unread = b.pose_tick([{**pose, "time": 2.0}], want=lambda t: t == "/tf")
    assert [m.topic for m in unread] == ["/tf"]  # a topic no sink reads is not built
    lm = {"id": 7, "x": 0.0, "y": 0.0, "cov": [0.01, 0, 0, 0.01]}
    b.landmarks({"landmarks": [lm, {**lm, "id": 8}]}, 2.0)
    upd = b.landmarks({"landmarks": [lm]}, 3.0)[0].value()
    assert [d["id"] for d in upd["deletions"]] == ["landmark_8"]
    assert b.sightings([(2, [9])], 2.0) == []  # no pose of robot 9: no line
    lines = b.sightings([(2, [1]), (1, [2]), (2, [1])], 2.0)[0].value()["entities"]
    assert sorted(e["id"] for e in lines) == ["sighting_1_2", "sighting_2_1"]

    from gateway.core.bus import CoordinatorReset, InvalidMessage, RobotJoined

    assert fault_log(RobotJoined(robot=1)) is None
    assert fault_log(CoordinatorReset(reason="watchdog"))[0] == 4  # type: ignore[index]
    level, _, text = fault_log(InvalidMessage(nwk=1, robot=3, field="seq", reason="bad"))  # type: ignore[misc]
    assert level == 3 and "robot 3" in text


FULL_DISK_SCRIPT = r"""
import os, resource, sys, time
from pathlib import Path
from types import SimpleNamespace
from gateway.logs import setup_logging
from gateway.outputs.foxglove.recording import RotatingRecorder
from gateway.outputs.foxglove.schemas import ESTIMATES

setup_logging("info", "json", stream=sys.stdout)
# The disk is "full" at 256 KiB: writes past it fail with EFBIG (Python ignores SIGXFSZ).
resource.setrlimit(resource.RLIMIT_FSIZE, (256 * 1024, 256 * 1024))
cfg = SimpleNamespace(queue=100000, file_bytes=1 << 30, file_age_s=3600.0, keep_files=4,
                      chunk_bytes=16 * 1024)
rec = RotatingRecorder(Path(sys.argv[1]), cfg)
rec.start()
for i in range(3000):  # ~3 MB of incompressible messages, in batches
    rec.write("/zigloc/estimates", ESTIMATES, b'{"n":"%s"}' % os.urandom(500).hex().encode(), i)
    if i % 100 == 0:
        time.sleep(0.01)
rec.stop()
print("REPORT", rec.report(), rec.wants("/tf"))
"""


def test_a_full_disk_is_logged_once_and_recording_stops(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-c", FULL_DISK_SCRIPT, str(tmp_path / "rec")], capture_output=True,
        text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    stopped = [line for line in p.stdout.splitlines() if "recording_stopped" in line]
    assert len(stopped) == 1 and "File too large" in stopped[0]
    report = next(line for line in p.stdout.splitlines() if line.startswith("REPORT"))
    assert "'write_errors': 1" in report and "'stopped'" in report and report.endswith("False")
    files = list((tmp_path / "rec").glob("zigloc-*.mcap"))
    schemas, channels, messages = read_mcap_stream(files[0])
    assert messages and all(channels[m.channel_id].schema_id in schemas for m in messages)


def test_the_layout_and_the_demo_config_name_real_channels(tmp_path: Path) -> None:
    """``docs/foxglove-layout.json`` opens on ``map`` and reads only topics zigloc serves;
    ``zigloc demo --foxglove-port`` writes a config the daemon accepts."""
    import re

    from gateway.config import load_config
    from gateway.outputs.foxglove.channels import TOPICS
    from gateway.tools.demo import write_config

    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert panels["3D!zigloc-map"]["followTf"] == "map"
    patterns = [re.compile("^" + re.escape(t).replace("<id>", r"\d+") + "$") for t in TOPICS]
    topics = set(panels["3D!zigloc-map"]["topics"])
    topics |= {re.split(r"[.{]", p["value"])[0] for p in panels["Plot!zigloc-sigma"]["paths"]}
    topics.add(panels["Table!zigloc-links"]["topicPath"].split(".")[0])
    topics.add(panels["RosOut!zigloc-log"]["topicToRender"])
    assert topics and all(any(p.match(t) for p in patterns) for t in topics), topics
    cfg = tmp_path / "demo.toml"
    write_config(cfg, {}, "pso-fastslam", foxglove_port=8765, truth_control=tmp_path / "ctl")
    fox = load_config(cfg).foxglove
    assert fox is not None and fox.listen == "127.0.0.1:8765" and fox.truth_control


def test_the_recorder_rotates_by_size_and_age_and_keeps_the_newest(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from gateway.outputs.foxglove.recording import RotatingRecorder
    from gateway.outputs.foxglove.schemas import ESTIMATES

    cfg = SimpleNamespace(queue=10000, file_bytes=20_000, file_age_s=3600.0, keep_files=3,
                          chunk_bytes=4096)  # fmt: skip
    rec = RotatingRecorder(tmp_path / "rec", cfg)
    rec.start()
    rng = np.random.default_rng(0)
    for i in range(400):  # ~400 KB of incompressible messages: rotations by size
        rec.write("/zigloc/estimates", ESTIMATES, b'{"n":"%s"}' % rng.bytes(500).hex().encode(), i)
        if i % 50 == 0:
            time.sleep(0.05)
    rec.stop()
    files = sorted((tmp_path / "rec").glob("zigloc-*.mcap"))
    report = rec.report()
    assert report["rotations"] >= 5 and report["files"] == report["rotations"] + 1
    assert len(files) == 3  # keep_files: the oldest were deleted
    for f in files:
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count > 0
    cfg.file_age_s = 0.2  # and by age
    rec = RotatingRecorder(tmp_path / "age", cfg)
    rec.start()
    for i in range(6):
        rec.write("/zigloc/estimates", ESTIMATES, b'{"n":1}', i)
        time.sleep(0.15)
    rec.stop()
    assert rec.report()["rotations"] >= 2


STALLED_CLIENT = """
import asyncio, json, sys, websockets
async def main():
    async with websockets.connect(sys.argv[1], subprotocols=sys.argv[2:], max_queue=1) as ws:
        while (op := json.loads(await ws.recv()))["op"] != "advertise":
            pass
        subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(op["channels"], 1)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        await asyncio.sleep(120)  # subscribed; reads nothing more
asyncio.run(main())
"""


def test_a_client_that_stopped_reading_does_not_hold_the_servers_stop() -> None:
    """The SDK's server and a client process that subscribed and then stopped reading, its
    socket filled by 2 s of 20 KiB messages. The SDK's own ``stop`` then waits for that client
    (its close frame cannot be written); ``WebSocketSink.stop`` waits ``wait_s`` and returns."""
    sink = WebSocketSink("127.0.0.1:0", allow_remote=False, client_backlog=16)
    sink.start()
    topic = "/zigloc/log"
    sink.write_schema_only(topic, TOPICS[topic])
    client = subprocess.Popen(
        [sys.executable, "-c", STALLED_CLIENT, f"ws://{sink.address}", *SUBPROTOCOLS], cwd=ROOT
    )
    try:
        wait_for(lambda: sink.active() or None, 20, "subscribed")
        payload = json.dumps({"message": "x" * 20480}).encode()
        t_end = time.monotonic() + 2
        while time.monotonic() < t_end:
            sink.write(topic, TOPICS[topic], payload, time.time_ns())
            time.sleep(0.001)
        t0 = time.monotonic()
        closed = sink.stop(wait_s=1.0)
        took = time.monotonic() - t0
    finally:
        client.kill()
        client.wait()
    assert not closed and 0.9 <= took < 3, took
