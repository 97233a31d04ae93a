"""Unknown starts, the surveyed map and a 60 s silence *through the radio*: MRCLAM dataset 7
from the fake coordinator (hellos without start poses) through the real daemon, scored from
the poses it streams (``WATCH``), as ``bench/unknown_start.py`` scores ``zigloc eval``.

Per robot: position RMSE (m) after the first 60 s, against the truth at each pose's own
robot time; unknown starts without a surveyed map after one rigid 2-D alignment of all robots
together. The silence cases start from the Vicon poses, as in ``bench/unknown_start.py``.
"join" is the data time (s) of each robot's first mode-3 pose; silence rows add robot 3's
largest error in the 60 s after it is back, and its first pose time after the silence.

Run: ``.venv/bin/python bench/unknown_start_radio.py [--speed 8] [--seconds 900]
[--estimator pso-fastslam] [--case unknown|map|reboot|kidnap ...]``.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.datasets import mrclam  # noqa: E402
from gateway.datasets.survey import format_survey  # noqa: E402
from gateway.estimator.metrics import rigid_fit  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402

SETTLE_S = 60.0
SILENT = (3, 300.0, 60.0)
# The silence cases start from the Vicon poses (as in bench/unknown_start.py): what they test
# is the re-finding; the rebooted robot's hello carries no start pose.
CASES = {
    "unknown": ["--no-start-poses"],
    "map": ["--no-start-poses"],
    "reboot": ["--silence", f"{SILENT[0]}:{SILENT[1]}:{SILENT[2]}:reboot"],
    "kidnap": ["--silence", f"{SILENT[0]}:{SILENT[1]}:{SILENT[2]}"],
}


def run(case: str, a: argparse.Namespace) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-unknown-"))
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    data = mrclam.load(MRCLAM, duration=a.seconds)
    cfg = tmp / "z.toml"
    text = '[estimator]\nprofile = "mrclam"\nreorder_window_s = 1.0\n'
    if case == "map":
        survey = tmp / "hall.csv"
        sig = {k: np.diag(np.maximum(data.landmark_sigma[k], 0.001) ** 2) for k in data.landmarks}
        survey.write_text(format_survey({k: (v, sig[k]) for k, v in data.landmarks.items()}))
        text += f'[map]\nlandmarks = "{survey}"\n'
    cfg.write_text(text)
    py = [sys.executable, "-m", "gateway"]
    fake = subprocess.Popen(
        [*py, "fake-coordinator", "--world", f"mrclam:{MRCLAM}", "--duration", str(a.seconds),
         "--speed", str(a.speed), *CASES[case],
         "--link", str(tty), "--control", str(ctl)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    wait(lambda: tty.exists() and ctl.exists(), 120, "fake")
    daemon = subprocess.Popen(
        [*py, "run", "--config", str(cfg), "--device", str(tty), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--clock-scale", str(a.speed),
         "--estimator", a.estimator, "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    wait(lambda: sock.exists(), 60, "daemon socket")
    poses: dict[int, list[tuple[float, float, float]]] = {}
    try:
        c = DaemonClient(str(sock))
        c.send({"class": "WATCH", "rate": 2, "events": ["pose"]})
        c.sock.settimeout(1.0)
        t_end = time.monotonic() + a.seconds / a.speed + 120
        while time.monotonic() < t_end:
            try:
                o = c.read()
            except TimeoutError:
                if control(ctl, "stats")["finished"]:
                    break
                continue
            if o.get("class") == "POSE" and o.get("mode") == 3 and "robot_time" in o:
                poses.setdefault(o["robot"], []).append((o["robot_time"], o["x"], o["y"]))
        status = c.request("STATUS")
        c.close()
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(30)
        fake.terminate()
        fake.wait(30)
    est_counters = status["counters"]["estimator"]
    per, E, T = {}, [], []
    for rid, rows in poses.items():
        arr = np.array(rows)  # in arrival order: a rebooted robot's clock starts again at 0
        if case == "reboot" and rid == SILENT[0]:
            back = np.flatnonzero(np.diff(arr[:, 0]) < -1.0)
            if len(back):
                arr[back[0] + 1 :, 0] += SILENT[1] + SILENT[2]
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, arr[:, 0] + data.start_time)
        per[rid] = (arr, truth)
        late = arr[:, 0] > SETTLE_S
        E.append(arr[late, 1:3]), T.append(truth[late, :2])
    R, t = (np.eye(2), np.zeros(2))
    if case == "unknown":
        R, t = rigid_fit(np.concatenate(E), np.concatenate(T))
    out = {"case": case, "robots": {}, "counters": est_counters}
    for rid, (arr, truth) in sorted(per.items()):
        xy = arr[:, 1:3] @ R.T + t
        err = np.hypot(*(xy - truth[:, :2]).T)
        late = arr[:, 0] > SETTLE_S
        out["robots"][rid] = {
            "rmse": float(np.sqrt(np.mean(err[late] ** 2))),
            "join": float(arr[0, 0]),
        }
        if case in ("reboot", "kidnap") and rid == SILENT[0]:
            back = arr[:, 0] >= SILENT[1] + SILENT[2]
            if back.any():
                t_back = float(arr[back, 0][0])
                sel = back & (arr[:, 0] < t_back + 60)
                out["refound_s"] = t_back - SILENT[1] - SILENT[2]
                out["jump_m"] = float(err[sel].max())
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=8.0)
    ap.add_argument("--seconds", type=float, default=900.0)
    ap.add_argument("--estimator", default="pso-fastslam")
    ap.add_argument("--case", action="append", choices=list(CASES))
    a = ap.parse_args()
    print(f"MRCLAM7 through the radio, {a.seconds:.0f} s at x{a.speed:g}, {a.estimator}")
    for case in a.case or list(CASES):
        r = run(case, a)
        cells = "  ".join(f"{k}: {v['rmse']:.3f} (join {v['join']:.0f} s)"
                          for k, v in r["robots"].items())  # fmt: skip
        extra = ""
        if "refound_s" in r:
            c = r["counters"]
            extra = (f"  | robot {SILENT[0]} back after {r['refound_s']:.1f} s, max error "
                     f"{r['jump_m']:.2f} m in the 60 s after; kept {c['rejoins_kept']}, "
                     f"relocalized {c['rejoins_relocalized']}")  # fmt: skip
        print(f"{case:<8} {cells}{extra}", flush=True)


if __name__ == "__main__":
    main()
