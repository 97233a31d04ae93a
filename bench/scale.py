"""Scale: a saturated coordinator (up to 254 robots, ~400 frames/s) through the real fake
coordinator (a pty) into the real daemon, latency measured from outside.

World ``areas:N[:F]`` (``gateway.worlds.world.areas_world``): areas of 20 robots sharing their
area's landmarks, odometry at 10 F Hz sent 10 samples a message, observations every 2/F s;
generic profile, PSO-FastSLAM at 100 particles. Each case reports:

* frames sent by the fake, lost (sent - received; with losses, the stage that lost them from
  the daemon's parser, client and pipeline counters), estimator drops and merged odometry, the
  largest backlog;
* pose latency from outside: a WATCH client (rate 1000 Hz: no client-side hold) stamps each
  POSE on arrival; the pose's ``robot_time`` names the newest sample it includes, whose frame
  the fake sent at a known world time (the bench builds the same world), and the fake's world
  clock is read over its control socket (``truth``), so latency = arrival - that frame's send;
* the daemon's own split (STATUS ``latency``): reorder hold, frame -> estimate, estimate ->
  published, p50/p99;
* daemon CPU in cores over the run, CPU per frame, and RSS (current and peak), with the daemon
  on every core and pinned to one (``taskset -c 0``): what one Pi-class core must do, at ~4x
  this machine's speed per core.

Then MRCLAM7 in the same run: accuracy and replay CPU/wall with the estimator's independent
groups on and off, and with lost detection on and off (the joining search runs only for robots
without a start pose, which MRCLAM's replay does not have).

Run: ``.venv/bin/python bench/scale.py [--robots 25,50,100,150,200,254] [--factors 1,4]
[--seconds 60] [--pin both|on|off] [--no-mrclam]``. The load average is printed with every
figure: on a shared machine compare cases of one run, not runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402
from load import cpu_s, peak_rss_mb  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402

HOLD_S = 0.3  # reorder_window_s


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def send_times(spec: str, seconds: float) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per robot: the data times (robot clock, s) of every sample and observation, sorted, and
    the world time (s) the frame carrying each was sent."""
    from gateway.worlds.world import parse_world

    world = parse_world(spec, duration=seconds)
    rows: dict[int, list[tuple[float, float]]] = {}
    for p in world.packets:
        m = p.message
        samples = getattr(m, "samples", None)
        if samples is not None:
            rows.setdefault(p.robot, []).extend((m.t + s.dt, p.t) for s in samples)
        elif type(m).__name__ == "Observations":
            rows.setdefault(p.robot, []).append((m.t, p.t))
    out = {}
    for r, v in rows.items():
        a = np.array(sorted(v))
        out[r] = (a[:, 0], a[:, 1])
    return out


class Watcher(threading.Thread):
    """A WATCH client: (arrival monotonic s, robot, robot_time) of every located POSE."""

    def __init__(self, sock: Path) -> None:
        super().__init__(daemon=True)
        self.sock, self.poses, self.stop = sock, [], False

    def run(self) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        # the socket's file exists a moment before the daemon listens on it
        wait(lambda: s.connect(str(self.sock)) is None, 30, "daemon socket listening")
        s.sendall(b'{"class": "WATCH", "rate": 1000}\n')
        s.settimeout(0.5)
        buf = b""
        while not self.stop:
            try:
                chunk = s.recv(1 << 16)
            except TimeoutError:
                continue
            if not chunk:
                break
            now = time.monotonic()
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                if b'"POSE"' in line and b'"robot_time"' in line:
                    o = json.loads(line)
                    self.poses.append((now, o["robot"], o["robot_time"]))
        s.close()


def world_offset(ctl: Path) -> float:
    """bench monotonic - fake world time (s), from the quickest of 5 ``truth`` round trips."""
    best = (np.inf, 0.0)
    for _ in range(5):
        t0 = time.monotonic()
        t = control(ctl, "truth")["t"]
        t1 = time.monotonic()
        if t is not None and t1 - t0 < best[0]:
            best = (t1 - t0, 0.5 * (t0 + t1) - t)
        time.sleep(0.05)
    return best[1]


def outside_latency(w: Watcher, offset: float, sends: dict) -> np.ndarray:
    lat = []
    for arrival, rid, rt in w.poses:
        if rid not in sends:
            continue
        data_t, sent = sends[rid]
        i = int(np.searchsorted(data_t, rt - 0.002))
        if i < len(data_t) and abs(data_t[i] - rt) <= 0.002:
            lat.append(arrival - offset - sent[i])
    return np.asarray(lat)


def run_case(robots: int, factor: float, seconds: float, pin: bool, sends: dict) -> dict:
    spec = f"areas:{robots}:{factor:g}"
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-scale-"))
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    cfg = tmp / "zigloc.toml"
    cfg.write_text(
        '[estimator]\nname = "pso-fastslam"\nprofile = "generic"\n'
        "[estimator.filter]\nparticles = 100\n"
        "[estimator.filter.sensor]\nsigma_range_m = 0.1\nsigma_bearing_rad = 0.02\n"
        "[state]\njournal = false\n"
    )
    py = [sys.executable, "-m", "gateway"]
    fake = subprocess.Popen(
        [*py, "fake-coordinator", "--world", spec, "--duration", str(seconds),
         "--link", str(tty), "--control", str(ctl),
         "--max-addresses", str(max(robots, 24))],  # a build that knows the whole fleet
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    wait(lambda: tty.exists() and ctl.exists(), 300, "fake coordinator")
    daemon = subprocess.Popen(
        [*(["taskset", "-c", "0"] if pin else []), *py, "run", "--config", str(cfg),
         "--device", str(tty), "--socket", str(sock), "--state-dir", str(tmp / "state"),
         "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    try:
        wait(sock.exists, 120, "daemon socket")
        watcher = Watcher(sock)
        watcher.start()
        wait(lambda: control(ctl, "truth")["t"] is not None, 120, "world start")
        offset = world_offset(ctl)
        c0, t0 = cpu_s(daemon.pid), time.monotonic()
        wait(lambda: control(ctl, "stats")["finished"], seconds + 600, "world end")
        c_world, t_world = cpu_s(daemon.pid) - c0, time.monotonic() - t0
        with DaemonClient(str(sock)) as c:
            wait(lambda: c.request("STATUS")["counters"]["feed"]["depth"] == 0, 600, "drain")
            drained = time.monotonic() - t0 - t_world
            time.sleep(0.5)
            st = c.request("STATUS")
        rss, peak = rss_mb(daemon.pid), peak_rss_mb(daemon.pid)
        fk = control(ctl, "stats")
        watcher.stop = True
    except BaseException:
        print(f"case {spec} failed: its daemon log and state are kept in {tmp}", file=sys.stderr)
        raise
    finally:
        for p in (daemon, fake):
            p.send_signal(signal.SIGTERM)
            p.wait(30)
    shutil.rmtree(tmp, ignore_errors=True)  # a case that ran keeps nothing behind
    lat = outside_latency(watcher, offset, sends)
    reg, feed = st["counters"]["registry"], st["counters"]["feed"]
    return {
        "robots": robots, "factor": factor, "pinned": pin, "sent": fk["sent"],
        "frames_s": fk["sent"] / seconds, "lost": fk["sent"] - reg["messages"],
        "drop_obs": feed["dropped_observations"], "drop_odo": feed["dropped_odometry"],
        "merged_odo": feed.get("merged_odometry", 0), "backlog_max": feed["max_queue_depth"],
        "newest_first": feed.get("newest_first", 0),
        "late": {k: st["counters"]["estimator"].get(k, 0) for k in ("late", "late_applied")},
        "drain_s": drained, "cores": c_world / t_world, "cpu_ms_frame": 1000 * c_world / fk["sent"],
        "rss": rss, "peak_rss": peak, "latency": st.get("latency", {}),
        "out_p50": float(np.percentile(lat, 50)) * 1000 if lat.size else float("nan"),
        "out_p99": float(np.percentile(lat, 99)) * 1000 if lat.size else float("nan"),
        "out_n": int(lat.size), "load": os.getloadavg()[0],
        "loss_stages": loss_stages(st["counters"], fk),
    }  # fmt: skip


def loss_stages(counters: dict, fake_stats: dict) -> dict[str, int]:
    """Where frames went missing between the fake's pty and the registry: frames the fake did
    not send (not counted in ``sent``; radio drops), the framer's resyncs (bad FCS, bad length,
    skipped bytes, stale partials), undecodable frames, and the pipeline's rejects; zeros are
    left out."""
    parser, client, pipe = counters["parser"], counters["client"], counters["pipeline"]
    stages = {"fake_dropped_radio": fake_stats.get("dropped_radio", 0)}
    stages |= {k: parser.get(k, 0) for k in ("bad_fcs", "bad_length", "skipped_bytes",
                                              "stale_partial")}  # fmt: skip
    stages["undecodable"] = client.get("undecodable", 0)
    stages |= {f"pipeline_{k}": v for k, v in pipe.items() if isinstance(v, int) and "drop" in k}
    return {k: v for k, v in stages.items() if v}


def print_case(r: dict) -> None:
    lat = r["latency"]

    def part(k: str) -> str:
        v = lat.get(k, {})
        return f"{v.get('p50_ms', float('nan')):.0f}/{v.get('p99_ms', float('nan')):.0f}"

    print(
        f"{r['robots']:4d} x{r['factor']:g} {'pinned' if r['pinned'] else 'all   '} "
        f"{r['frames_s']:6.0f} fr/s lost {r['lost']} drops obs {r['drop_obs']} odo "
        f"{r['drop_odo']} merged {r['merged_odo']} newest first {r['newest_first']} (late "
        f"{r['late']['late']}, applied {r['late']['late_applied']}) backlog {r['backlog_max']} "
        f"(drained {r['drain_s']:.1f} s) | outside p50/p99 {r['out_p50']:.0f}/"
        f"{r['out_p99']:.0f} ms (beyond hold {r['out_p99'] - 1000 * HOLD_S:.0f}, n "
        f"{r['out_n']}) | hold {part('reorder_hold')} est {part('frame_to_estimate')} pub "
        f"{part('estimate_to_published')} ms | CPU {r['cores']:.3f} cores, "
        f"{r['cpu_ms_frame']:.3f} ms/frame | RSS {r['rss']:.0f} MB (peak {r['peak_rss']:.0f})"
        f" | load {r['load']:.1f}" + (f" | losses {r['loss_stages']}" if r["lost"] else ""),
        flush=True,
    )


def mrclam_rows() -> None:
    from gateway.estimator.config import mrclam_config
    from gateway.tools.evaluate import run_mrclam

    base = mrclam_config()
    cases = {
        "groups on, lost detection on": {},
        "groups off (one joint set)": {"independent_groups": False},
        "groups on, lost detection off": {
            "tracking": base.tracking.model_copy(update={"lost_frames": 10**9})
        },
    }
    for name, upd in cases.items():
        c0, w0 = time.process_time(), time.monotonic()
        r = run_mrclam(ROOT.parent / "shared" / "datasets" / "mrclam7", "pso-fastslam",
                       base.model_copy(update=upd))  # fmt: skip
        print(
            f"MRCLAM7 {name:32s}: RMSE {r['rmse_position_m']:.4f} m, worst robot "
            f"{r['max_robot_rmse_position_m']:.4f} m; replay CPU {time.process_time() - c0:.1f}"
            f" s, wall {time.monotonic() - w0:.1f} s | load {os.getloadavg()[0]:.1f}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", default="25,50,100,150,200,254")
    ap.add_argument("--factors", default="1,4")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--pin", choices=("both", "on", "off"), default="both")
    ap.add_argument("--no-mrclam", action="store_true")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    pins = {"both": (False, True), "on": (True,), "off": (False,)}[a.pin]
    rows = []
    for factor in (float(f) for f in a.factors.split(",")):
        for n in (int(x) for x in a.robots.split(",")):
            sends = send_times(f"areas:{n}:{factor:g}", a.seconds)
            for pin in pins:
                r = run_case(n, factor, a.seconds, pin, sends)
                print_case(r)
                rows.append(r)
    for factor in {r["factor"] for r in rows}:
        for pin in pins:
            sel = sorted(
                (r for r in rows if r["factor"] == factor and r["pinned"] == pin),
                key=lambda r: r["robots"],
            )
            if len(sel) > 1:
                ratio = sel[-1]["cpu_ms_frame"] / sel[0]["cpu_ms_frame"]
                print(
                    f"x{factor:g} {'pinned' if pin else 'all'}: CPU per frame at "
                    f"{sel[-1]['robots']} robots / at {sel[0]['robots']}: {ratio:.2f}"
                )
    if not a.no_mrclam:
        mrclam_rows()


if __name__ == "__main__":
    main()
