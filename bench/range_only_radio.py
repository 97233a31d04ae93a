"""Range-only MRCLAM *through the radio*: dataset 7 with the bearings dropped, played by the
fake coordinator as ranges messages (SPEC.md 3.6) in AF_INCOMING_MSG frames over a pty, into
the real daemon; scored from the poses it streams (``WATCH``) against Vicon, and compared with
``zigloc eval mrclam --range-only`` on the same data, settings and seed.

Scoring as ``tests/test_e2e_mrclam.py`` and ``zigloc eval``: on eval's 0.5 s grid, the latest
streamed estimate at each grid time, per-robot position RMSE (m). The issue's target: the radio
figure stays within 20 % of eval's (``ratio`` = radio / eval; ``ok`` when every robot's ratio
is within [0.8, 1.2], and the median's).

A particle filter's realisation moves with timing alone (the daemon's batches and clock
offsets change which draws meet which observations), and on range-only data one realisation
differs from the next by as much as one seed from another: a single radio run against a single
eval run measures that spread, not the pipeline. ``--seeds N`` runs both paths on N seeds
(``seed`` .. ``seed + N - 1``) and compares per-robot medians (``ratio`` = median radio /
median eval), printing eval's own seed range beside them. EKF-SLAM is deterministic: one seed
says it all (``tests/test_e2e_range_only.py`` holds it to 10 %).

Run: ``.venv/bin/python bench/range_only_radio.py [--seconds 900] [--speed 8]
[--estimator pso-fastslam] [--known-map] [--seed 0] [--seeds 1]``. Needs both halves of
issue 21: ``fake-coordinator --range-only`` and ``eval mrclam --range-only``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient, DaemonNotRunning  # noqa: E402
from gateway.datasets import mrclam  # noqa: E402
from gateway.datasets.survey import format_survey  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402
from gateway.runtime.feed import drained as feed_drained  # noqa: E402

MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()
SAMPLE_PERIOD_S = 0.5  # zigloc eval's scoring grid
PY = [sys.executable, "-m", "gateway"]


def write_config(tmp: Path, data: mrclam.MrclamData, a: argparse.Namespace) -> Path:
    cfg = tmp / "z.toml"
    text = '[estimator]\nprofile = "mrclam"\nreorder_window_s = 1.0\n'
    text += f"[estimator.filter]\nparticles = {a.particles}\nseed = {a.seed}\n"
    if a.known_map:
        survey = tmp / "anchors.csv"
        sig = {k: np.diag(np.maximum(data.landmark_sigma[k], 0.001) ** 2) for k in data.landmarks}
        survey.write_text(format_survey({k: (v, sig[k]) for k, v in data.landmarks.items()}))
        text += f'[map]\nlandmarks = "{survey}"\n'
    cfg.write_text(text)
    return cfg


def drained(ctl: Path, sock: Path) -> bool:
    """The world has ended and the daemon's estimator has worked through its queue (a backlog
    is one batch whose poses come at its end); a slow reply under load counts as not yet."""
    try:
        if not control(ctl, "stats", timeout=30.0)["finished"]:
            return False
        with DaemonClient(str(sock), timeout=30) as c:
            feed = c.request("STATUS")["counters"]["feed"]
    except (TimeoutError, OSError):
        return False
    return feed_drained(feed)


def stream_poses(tmp: Path, cfg: Path, a: argparse.Namespace) -> tuple[dict, dict, dict]:
    """Run the fake coordinator and the daemon; the streamed poses per robot (robot time s,
    x m, y m), the daemon's STATUS and the fake's stats."""
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    fake = subprocess.Popen(
        [*PY, "fake-coordinator", "--world", f"mrclam:{MRCLAM}", "--range-only",
         "--duration", str(a.seconds), "--speed", str(a.speed),
         "--link", str(tty), "--control", str(ctl)],
        stdout=subprocess.DEVNULL, stderr=(tmp / "fake.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    wait(lambda: tty.exists() and ctl.exists(), 120, "fake")
    daemon = subprocess.Popen(
        [*PY, "run", "--config", str(cfg), "--device", str(tty), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--clock-scale", str(a.speed),
         "--estimator", a.estimator, "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    poses: dict[int, list[tuple[float, float, float]]] = {}
    try:
        clients: list[DaemonClient] = []

        def connected() -> bool:  # the socket's file exists a moment before it listens
            with contextlib.suppress(DaemonNotRunning):
                clients.append(DaemonClient(str(sock)))
            return bool(clients)

        wait(connected, 60, "daemon socket")
        c = clients[0]
        c.send({"class": "WATCH", "rate": 1000, "events": ["pose"]})
        c.sock.settimeout(1.0)
        # The daemon may fall behind the world (a backlog it works through later): wait for
        # it to drain, however long that takes, up to an hour.
        t_end = time.monotonic() + 3600
        last_pose = time.monotonic()
        while time.monotonic() < t_end:
            try:
                o = c.read()
            except TimeoutError:
                if drained(ctl, sock) and time.monotonic() - last_pose > 3:
                    break
                continue
            if o.get("class") == "POSE" and o.get("mode") == 3 and "robot_time" in o:
                last_pose = time.monotonic()
                poses.setdefault(o["robot"], []).append((o["robot_time"], o["x"], o["y"]))
        status = c.request("STATUS")
        stats = control(ctl, "stats")
        c.close()
    finally:
        for p in (daemon, fake):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(120)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return poses, status, stats


def score(poses: dict, data: mrclam.MrclamData, seconds: float) -> dict[int, float]:
    """Per-robot RMSE (m) on eval's grid, the latest streamed estimate at each grid time."""
    grid = np.arange(data.start_time, data.start_time + seconds, SAMPLE_PERIOD_S)
    out = {}
    for rid, rows in sorted(poses.items()):
        arr = np.array(sorted(rows))
        t = arr[:, 0] + data.start_time  # robot clock zero = the world's epoch
        idx = np.searchsorted(t, grid, side="right") - 1
        idx = np.unique(idx[idx >= 0])
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, t[idx])
        err = np.hypot(arr[idx, 1] - truth[:, 0], arr[idx, 2] - truth[:, 1])
        out[rid] = float(np.sqrt(np.mean(err**2)))
    return out


def offline(a: argparse.Namespace, cfg: Path) -> dict[int, float]:
    """``zigloc eval mrclam --range-only`` with the daemon's estimator settings (``cfg``):
    per-robot RMSE (m)."""
    cmd = [*PY, "eval", "mrclam", str(MRCLAM), "--range-only", "--json", "--config", str(cfg),
           "--estimator", a.estimator, "--duration", str(a.seconds),
           "--particles", str(a.particles), "--seed", str(a.seed)]  # fmt: skip
    if a.known_map:
        cmd.append("--known-map")
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    rep = json.loads(p.stdout)
    return {int(k): float(v["rmse_position_m"]) for k, v in rep["robots"].items()}


def one_seed(a: argparse.Namespace, data: mrclam.MrclamData) -> dict[str, Any]:
    """Both paths on seed ``a.seed``: per-robot RMSE through the radio and from eval, and the
    message counts."""
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-range-radio-"))
    cfg = write_config(tmp, data, a)
    poses, status, stats = stream_poses(tmp, cfg, a)
    reg = status["counters"]["registry"]
    return {
        "radio": score(poses, data, a.seconds),
        "eval": offline(a, cfg),
        "messages": {"sent": stats["sent"], "received": reg["messages"], "lost": reg["lost"]},
        "by_type": reg.get("by_type", {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=900.0)
    ap.add_argument("--speed", type=float, default=8.0)
    ap.add_argument("--estimator", default="pso-fastslam")
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1, help="seeds seed .. seed+N-1, medians")
    ap.add_argument("--known-map", action="store_true", help="surveyed anchors (localization)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    data = mrclam.load(MRCLAM, duration=a.seconds)
    first = a.seed
    runs = []
    for seed in range(first, first + a.seeds):
        a.seed = seed
        runs.append(one_seed(a, data))
        if not a.json:
            r = runs[-1]
            print(f"  seed {seed}: " + ", ".join(
                f"r{rid} {r['radio'][rid]:.3f}/{r['eval'].get(rid, float('nan')):.3f}"
                for rid in sorted(r["radio"])) + "  (radio/eval m)", flush=True)  # fmt: skip
    robots = sorted(set.intersection(*(set(r["radio"]) & set(r["eval"]) for r in runs)))
    radio = {rid: float(np.median([r["radio"][rid] for r in runs])) for rid in robots}
    ref = {rid: float(np.median([r["eval"][rid] for r in runs])) for rid in robots}
    spread = {rid: (min(r["eval"][rid] for r in runs), max(r["eval"][rid] for r in runs))
              for rid in robots}  # fmt: skip
    ratio = {r: radio[r] / ref[r] for r in robots if ref[r] > 0}
    med = float(np.median(list(radio.values()))) / float(np.median(list(ref.values())))
    ok = bool(ratio) and all(0.8 <= q <= 1.2 for q in [*ratio.values(), med])
    rep = {
        "case": f"MRCLAM7 range-only, {a.seconds:.0f} s at x{a.speed:g}, {a.estimator}, "
        f"{'surveyed anchors' if a.known_map else 'SLAM'}, known starts, "
        f"seeds {first}..{first + a.seeds - 1}",
        "radio_rmse_m": radio,
        "eval_rmse_m": ref,
        "eval_seed_range_m": spread,
        "ratio": ratio,
        "median_ratio": med,
        "ok": ok,
        "runs": runs,
    }
    if a.json:
        print(json.dumps(rep))
        return
    print(rep["case"] + (" (medians over seeds)" if a.seeds > 1 else ""))
    for rid in robots:
        lo, hi = spread[rid]
        print(f"  robot {rid}: radio {radio[rid]:.3f} m  eval {ref[rid]:.3f} m"
              f" (seeds {lo:.3f}-{hi:.3f})  ratio {ratio.get(rid, float('nan')):.2f}")  # fmt: skip
    msgs = [r["messages"] for r in runs]
    print(f"  median ratio {med:.2f}; within 20 %: {ok}; messages {msgs}")


if __name__ == "__main__":
    main()
