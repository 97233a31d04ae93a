"""The site against the real daemon and fake coordinator on the demo world, whose truth is
known, as a surveyed site (its landmarks on the plan): every true zone crossing gives one ZONE
event within 1 s of the truth, with no flapping; robots gone offline leave their zones; the MQTT
bridge (a real Mosquitto) follows the events on ``robot_<id>/zone``, ``bridge/event``, the
Home Assistant zone sensor and the tracker's ``in_zones``; ZONES, HISTORY and the CLI answer;
a kill -9 keeps every committed history batch."""

from __future__ import annotations

import contextlib
import json
import signal
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from gateway.tools.demo import site_toml, write_config, write_survey
from gateway.worlds.sim import scenario_config
from gateway.worlds.world import parse_world
from tests.conftest import ROOT, Broker, Proc, Rig, control, wait_for
from tests.test_mqtt import Subscriber

WORLD = "sim:mrclam-arena"
DURATION_S = 90.0
SPEED = 2.0  # replay speed: the estimator keeps up on a busy 2-core machine
TOLERANCE_S = 1.0  # every true crossing's event within this of the truth (the bound)
BRIEF_S = 1.0  # true visits shorter than this may be skipped (the dwell is 0.5 s)
SHALLOW_M = 0.1  # ... and visits never deeper than this (about 2.5 sigma of the estimate)
OFFLINE_S = 10.0  # [registry] offline_after_s: robots silent this long leave their zones
# The tracker sees the estimate, not the truth: an estimate e metres off across an edge the
# robot crosses at v m/s crosses it e / v seconds off the true crossing. The arena's robots cross
# at 5-10 cm/s; on the surveyed site the estimate is within 3 cm across the edges (0.3-0.6 s),
# so the flat 1 s holds. (Mapping the landmarks too, it is 4-8 cm RMS off: 0.5-1.5 s.)
MAX_OFFSET_M = 0.08  # the estimate across an edge at a crossing: ~3x its RMS error there


def boundary_distance(zone, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance (m) from each point to the zone's boundary."""
    p = zone.xy
    a, b = p, np.roll(p, -1, axis=0)
    d = b - a
    q = np.stack([x, y], axis=-1)[:, None, :]
    u = np.clip(((q - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    return np.linalg.norm(q - (a + u[..., None] * d), axis=-1).min(axis=1)


def signed_distance(zone, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance (m) to the zone's boundary, positive inside."""
    return boundary_distance(zone, x, y) * np.where(zone.contains(x, y), 1.0, -1.0)


def edge_offset(zone, track: np.ndarray, poses: list[dict], t: float) -> float:
    """The estimate's offset (m) across the edge of ``zone`` at a true crossing at world time
    ``t`` by the robot whose truth is ``track`` (rows t, x, y, ...): the median, over its
    published mode-3 ``poses`` within 1 s of ``t``, of (estimate's signed distance - truth's)."""
    near = [p for p in poses if abs(p["robot_time"] - t) <= 1.0]
    if t <= 0 or not near:
        return 0.0
    pt = np.array([p["robot_time"] for p in near])
    k = np.clip(np.searchsorted(track[:, 0], pt), 0, len(track) - 1)
    est = signed_distance(zone, np.array([p["x"] for p in near]), np.array([p["y"] for p in near]))
    return float(np.median(est - signed_distance(zone, track[k, 1], track[k, 2])))


def true_crossings(zones, tracks: dict) -> list[tuple[int, str, str, float, bool]]:
    """(robot, zone, entered/left, world time, optional) from the world's own truth. A robot
    that starts inside a zone enters it at its first instant. The two crossings around a visit
    (in or out) shorter than BRIEF_S or never deeper than SHALLOW_M are optional: the
    estimate's own error (3-7 cm) cannot resolve them."""
    out = []
    for rid, tr in tracks.items():
        for z in zones:
            inside = z.contains(tr[:, 1], tr[:, 2])
            depth = boundary_distance(z, tr[:, 1], tr[:, 2])
            edges = [0] if inside[0] else []
            edges += list(np.flatnonzero(inside[1:] != inside[:-1]) + 1)
            optional = [False] * len(edges)
            bounds = [*edges, len(tr)]
            for k in range(len(edges)):
                lo, hi = bounds[k], bounds[k + 1]
                short = tr[hi - 1, 0] - tr[lo, 0] < BRIEF_S
                if (short or depth[lo:hi].max() < SHALLOW_M) and k + 1 < len(edges):
                    optional[k] = optional[k + 1] = True
            out += [(rid, z.name, "entered" if inside[i] else "left", float(tr[i, 0]), opt)
                    for i, opt in zip(edges, optional, strict=True)]  # fmt: skip
    return sorted(out, key=lambda c: c[3])


def check_mqtt(sub: Subscriber, events: list[dict], zones: dict) -> None:
    """bridge/event has every ZONE in order; robot_<id>/zone, the zone sensor's config and the
    tracker's in_zones say where each robot is now."""
    wait_for(lambda: len(sub.on(r"zigloc/hall/bridge/event")) > 0, 10, "bridge events")
    zone_events = [d for _, d in sub.on(r"zigloc/hall/bridge/event") if d["type"][:5] == "zone_"]
    bridge = [(d["data"]["robot"], d["data"]["zone"], d["type"]) for d in zone_events]
    assert bridge == [(e["robot"], e["zone"], "zone_" + e["event"]) for e in events]
    now = {r["robot"]: r["zones"] for r in zones["robots"]}
    for rid, inside in now.items():
        state = sub.last(f"zigloc/hall/robot_{rid}/zone")
        mine = [e for e in events if e["robot"] == rid]
        if not mine:
            continue
        assert state["in_zones"] == inside, (rid, state)
        assert state["zone"] == (inside[-1] if inside else "none") or state["zone"] in inside
        assert state["last_event"]["zone"] == mine[-1]["zone"]
        wait_for(lambda r=rid, z=inside: sub.last(f"zigloc/hall/robot_{r}")["in_zones"] == z,
                 10, "in_zones on the tracker's state topic")  # fmt: skip
        cfg = sub.last(f"homeassistant/sensor/zigloc_hall/robot_{rid}_zone/config")
        assert cfg["state_topic"] == f"zigloc/hall/robot_{rid}/zone"
        assert cfg["value_template"] == "{{ value_json.zone }}"
        tracker = sub.last(f"homeassistant/device_tracker/zigloc_hall/robot_{rid}/config")
        assert "in_zones" in tracker["json_attributes_template"]
    late = Subscriber(sub.broker, "zigloc/hall/+/zone")  # joins now: gets the retained states
    try:
        wait_for(lambda: len(late.on(r"zigloc/hall/robot_\d+/zone")) >= len(
            {e["robot"] for e in events}), 10, "retained zone states")  # fmt: skip
    finally:
        late.close()


def cli(rig: Rig, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gateway", *args, "--socket", str(rig.sock)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)  # fmt: skip


def test_zone_events_match_the_truth_and_history_survives_kill_9(
    rig: Rig, broker: Broker, tmp_path: Path
) -> None:
    cfg = tmp_path / "site.toml"
    filt = scenario_config("mrclam-arena").model_dump(include={"motion", "sensor", "robot_sensor"})
    # A site with zones is a surveyed site: its landmarks are on the plan (``[map] landmarks``).
    survey = write_survey(tmp_path / "hall.csv", WORLD)
    write_config(cfg, filt, "pso-fastslam", "generic", survey=survey)
    # offline 10 s after the world ends: after the zone checks (done within a few seconds)
    text = cfg.read_text()
    assert "offline_after_s = 15.0" in text
    cfg.write_text(text.replace("offline_after_s = 15.0", f"offline_after_s = {OFFLINE_S}"))
    with cfg.open("a") as f:
        f.write("\n[history]\nbatch_interval_s = 0.5\nmin_interval_s = 0.2\n")
        f.write(f'[mqtt]\nurl = "{broker.url}"\ngateway_id = "hall"\npose_hz = 2.0\n')
        f.write("[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n" + site_toml(WORLD))
    from gateway.config import load_config

    zones = load_config(cfg, env={}).site.zone_list()
    sub = Subscriber(broker, "homeassistant/#", "zigloc/#")
    rig.fake = Proc(  # the world takes a while to simulate on a busy machine
        ["fake-coordinator", "--link", str(rig.tty), "--control", str(rig.ctl), "--world", WORLD,
         "--duration", str(DURATION_S), "--speed", str(SPEED)], rig.tmp / "fake.log")  # fmt: skip
    tracks = parse_world(WORLD, None, DURATION_S, 0).truth  # while the fake builds it too
    wait_for(lambda: rig.tty.exists() and rig.ctl.exists(), 120, "fake coordinator")
    rig.start_daemon("--clock-scale", str(SPEED), config=cfg)
    events: list[dict] = []
    published: list[dict] = []  # the mode-3 POSE stream
    client = rig.client()
    client.request("WATCH", events=["zone", "pose"], rate=20)
    client.sock.settimeout(None)  # zone events are minutes apart at times

    def read() -> None:
        with contextlib.suppress(ConnectionError, OSError):  # the kill -9 at the end
            for o in client.stream():
                if o.get("class") == "ZONE":
                    events.append(o)
                elif o.get("class") == "POSE" and o.get("mode") == 3:
                    published.append(o)

    threading.Thread(target=read, daemon=True).start()
    rig.wait_running(60)
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 180, "world finished")
    wait_for(lambda: rig.request("STATUS")["counters"]["feed"]["depth"] == 0, 30, "queue drained")
    # --- every true crossing: one event, same robot, zone and direction, within 1 s ----------
    truth = true_crossings(zones, tracks)
    assert sum(not c[4] for c in truth) >= 5, (
        truth
    )  # the world crosses boundaries often enough to mean something
    by_name = {z.name: z for z in zones}
    crossed = [e for e in events if "reason" not in e]  # not the robots gone offline
    unmatched, missed, lags, offsets = list(crossed), [], [], []
    for rid, zone, kind, t, optional in truth:
        mine = [p for p in published if p["robot"] == rid]
        near = [e for e in unmatched if (e["robot"], e["zone"], e["event"]) == (rid, zone, kind)
                and abs(e["robot_time"] - t) <= TOLERANCE_S]  # fmt: skip
        if not optional:
            offsets.append(edge_offset(by_name[zone], tracks[rid], mine, t))
        if len(near) > 1 or (not near and not optional):
            missed.append((rid, zone, kind, t))
        elif near:
            lags.append(near[0]["robot_time"] - t)
            unmatched.remove(near[0])
    got = [(e["robot"], e["zone"], e["event"], e["robot_time"]) for e in events]
    (tmp_path / "zones.json").write_text(json.dumps({"events": got, "truth": truth,
                                                     "offsets": offsets}))  # fmt: skip
    print("estimate offset across the edge at each crossing, m:", np.round(offsets, 3).tolist())
    assert max(map(abs, offsets)) <= MAX_OFFSET_M, offsets  # the estimate is where the robot is
    assert missed == [], (missed, got, truth)
    assert unmatched == [], (unmatched, truth)  # no flapping: no event without a true crossing
    print("zone event lag vs truth, s:", np.round(lags, 2).tolist())
    check_mqtt(sub, events, rig.request("ZONES"))
    # --- ZONES and the CLI agree with the last event of each robot and zone -----------------
    zrep = rig.request("ZONES")
    last = {}
    for e in events:
        last[(e["robot"], e["zone"])] = e["event"]
    for z in zrep["zones"]:
        assert z["robots"] == sorted(
            r for (r, n), k in last.items() if n == z["name"] and k == "entered"
        )
    out = cli(rig, "zones")
    assert out.returncode == 0 and "loading bay" in out.stdout
    # --- HISTORY over the socket and the CLI ------------------------------------------------
    at = cli(rig, "history", "--at", "now", "--json")
    assert at.returncode == 0, at.stderr
    now_rows = json.loads(at.stdout)
    assert sorted(p["robot"] for p in now_rows) == [1, 2, 3, 4, 5]
    # The world has stopped: the newest stored pose is the last one published. (POSES may
    # differ by millimetres: another robot's later sighting moves a robot's estimate on to
    # that sighting's time without publishing it.)
    poses = {p["robot"]: p for p in published}
    for p in now_rows:
        assert (
            abs(p["x"] - poses[p["robot"]]["x"]) < 2e-3
            and abs(p["y"] - poses[p["robot"]]["y"]) < 2e-3
        )
    csv = cli(rig, "history", "--robot", "3", "--from=-10m", "--csv")
    lines = csv.stdout.splitlines()
    assert lines[0].startswith("robot,time,x,y,yaw") and len(lines) > 50
    tum = cli(rig, "history", "--robot", "3", "--from=-10m", "--tum").stdout.splitlines()
    assert len(tum) == len(lines) - 1 and len(tum[0].split()) == 8
    bad = cli(rig, "history", "--at", "half past teatime")
    assert bad.returncode == 2 and "unknown time format 'half past teatime'" in bad.stderr
    err = rig.request("HISTORY", at="never")
    assert err["class"] == "ERROR" and "unknown time format" in err["message"]
    # --- kill -9: every batch the daemon reported committed is in the file ------------------
    # --- silent for OFFLINE_S: each robot leaves the zones it was in ----------------------
    end = {(e["robot"], e["zone"]): e["event"] for e in crossed}
    inside = {key for key, kind in end.items() if kind == "entered"}
    assert inside, end  # robots end the world inside zones

    def offline() -> set[tuple[int, str]]:
        return {(e["robot"], e["zone"]) for e in events if e.get("reason") == "offline"}

    wait_for(lambda: offline() == inside, 40, "robots gone offline leave their zones")
    assert all(e["event"] == "left" for e in events if "reason" in e)
    assert rig.request("ZONES")["robots"] == []
    rid = min(r for r, _ in inside)
    topic = f"zigloc/hall/robot_{rid}"
    wait_for(lambda: sub.last(f"{topic}/zone")["zone"] == "none"
             and sub.last(topic)["in_zones"] == [], 10, "zone none, in_zones []")  # fmt: skip
    assert sub.last(f"{topic}/zone")["last_event"]["reason"] == "offline"
    sub.close()
    written = rig.request("STATUS")["counters"]["history"]["rows_written"]
    assert written > 0
    rig.daemon.stop(signal.SIGKILL)
    with sqlite3.connect(rig.state / "history.sqlite") as db:
        assert db.execute("SELECT count(*) FROM poses").fetchone()[0] >= written
