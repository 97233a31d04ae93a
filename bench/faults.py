"""Fault soak: the demo world through the real daemon while the fake coordinator's port is
unplugged and the coordinator reset at random times, side by side with the same run without
faults. Reports each fault's recovery time (the port back / reset -> radio running again),
messages lost against what the radio dropped, and the position error and NEES against the
fake's truth (at each pose's own time) before, during and after the faults.

Consistency: per robot, the mean NEES of x-y (the served 2x2 covariance, dof 2) and of
x-y-heading (3x3, dof 3) over the samples of a phase, against the 95 % chi-square band of a
consistent estimate's mean over as many independent samples as the correlated series is worth.
Beside the per-robot 95 % verdicts, a family-wise one: the fleet's 2 x robots means against
Sidak-corrected bands (``family_level``), a 95 % test of the whole fleet (ten 95 % verdicts
pass together only 60 % of the time when every robot is consistent).

Run: ``.venv/bin/python bench/faults.py [--faults 20] [--reset-fraction 0.3]
[--estimator pso-fastslam] [--world sim:mrclam-arena] [--speed 3] [--seconds-after 30]
[--seed 0] [--trace FILE] [--filter KEY=JSON ...]``. ``--faults 100`` is the long soak;
``--reset-fraction 0`` makes every fault an unplug; ``--filter serve_gap_posterior=false``
sets an ``[estimator.filter]`` key for both runs.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple, TextIO

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _util import wait  # noqa: E402

from gateway.api.client import DaemonClient  # noqa: E402
from gateway.estimator.metrics import (  # noqa: E402
    family_level,
    nees_band,
    nees_effective_samples,
)
from gateway.estimator.models import wrap  # noqa: E402
from gateway.fake.coordinator import control  # noqa: E402
from gateway.tools.demo import write_config  # noqa: E402
from gateway.worlds.sim import scenario_config  # noqa: E402

SAMPLE_S = 0.5


class Score(NamedTuple):
    """One served pose against the truth at its own time: position error (m), the x-y NEES
    (2x2 covariance, dof 2) and the x-y-heading NEES (3x3 covariance, dof 3), and the
    whitened errors ``L^-1 e`` behind them (``L`` the covariance's Cholesky factor; NaN if
    the covariance is not positive definite)."""

    robot: int
    error_m: float
    nees2: float
    nees3: float
    z2: tuple[float, float] = (math.nan, math.nan)
    z3: tuple[float, float, float] = (math.nan, math.nan, math.nan)


def scores(c: DaemonClient, ctl: Path, trace: TextIO | None = None) -> list[Score]:
    """Every robot's served pose with a fix, scored against the fake's truth at its time;
    each pose and its truth written to ``trace`` as a JSON line."""
    out = []
    for p in c.request("POSES")["poses"]:
        if "robot_time" not in p or "cov" not in p:
            continue
        tr = control(ctl, f"truth {p['robot_time']}")["robots"].get(str(p["robot"]))
        if not tr:
            continue
        e = np.array([p["x"] - tr[0], p["y"] - tr[1], float(wrap(p["yaw"] - tr[2]))])
        cov = np.asarray(p["cov"], float).reshape(3, 3)
        try:
            z2 = np.linalg.solve(np.linalg.cholesky(cov[:2, :2]), e[:2])
            z3 = np.linalg.solve(np.linalg.cholesky(cov), e)
            n2, n3 = float(z2 @ z2), float(z3 @ z3)
            w2, w3 = (float(z2[0]), float(z2[1])), (float(z3[0]), float(z3[1]), float(z3[2]))
            out.append(Score(int(p["robot"]), math.hypot(e[0], e[1]), n2, n3, w2, w3))
        except np.linalg.LinAlgError:
            out.append(Score(int(p["robot"]), math.hypot(e[0], e[1]), math.inf, math.inf))
        if trace is not None:
            trace.write(json.dumps({"wall": time.monotonic(), "pose": p, "truth": tr}) + "\n")
    return out


def _setting(kv: str) -> tuple[str, object]:
    """``KEY=JSON`` as (key, value)."""
    key, _, value = kv.partition("=")
    return key.strip(), json.loads(value)


def run(a: argparse.Namespace, faults: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="zigloc-faults-"))
    tty, ctl, sock = tmp / "tty", tmp / "ctl", tmp / "sock"
    cfg = tmp / "z.toml"
    # The demo's configuration for a simulated world (its noise; no MRCLAM range calibration).
    scenario = a.world.removeprefix("sim:")
    over = scenario_config(scenario).model_dump(include={"motion", "sensor", "robot_sensor"})
    over.update(a.filter)
    write_config(cfg, over, a.estimator, "generic")
    cfg.write_text(cfg.read_text() + "\n[radio]\nping_interval_s = 2.0\n")
    py = [sys.executable, "-m", "gateway"]
    fake = subprocess.Popen(
        [*py, "fake-coordinator", "--world", a.world, "--speed", str(a.speed),
         "--duration", str(a.world_seconds), "--loop",
         "--link", str(tty), "--control", str(ctl), "--seed", str(a.seed)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    wait(lambda: tty.exists() and ctl.exists(), 120, "fake")
    daemon = subprocess.Popen(
        [*py, "run", "--config", str(cfg), "--device", str(tty), "--socket", str(sock),
         "--state-dir", str(tmp / "state"), "--clock-scale", str(a.speed), "--log-format", "json"],
        stdout=subprocess.DEVNULL, stderr=(tmp / "daemon.log").open("w"), cwd=ROOT,
    )  # fmt: skip
    rng = random.Random(a.seed)
    trace = Path(a.trace).with_suffix(f".{faults}.jsonl").open("w") if a.trace else None
    phases: dict[str, list[Score]] = {"before": [], "during": [], "after": []}
    recoveries: list[float] = []
    try:
        clients: list[DaemonClient] = []
        wait(lambda: clients.append(DaemonClient(str(sock))) or clients, 60, "socket")
        c = clients[0]
        wait(lambda: c.request("STATUS")["phase"] == "running", 60, "running")
        wait(lambda: len(c.request("POSES")["poses"]) >= 3, 60, "poses")

        def sample(phase: str, seconds: float) -> None:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                phases[phase] += scores(c, ctl, trace)
                time.sleep(SAMPLE_S)

        sample("before", a.seconds_before)
        for _ in range(faults):
            kind = "reset" if rng.random() < a.reset_fraction else "unplug"
            sample("during", rng.uniform(0.5, 3.0))
            link0 = c.request("STATUS")["counters"]["link"]
            key = "port_lost" if kind == "unplug" else "resets_seen"

            def noticed(c: DaemonClient = c, n: int = link0[key], key: str = key) -> bool:
                return c.request("STATUS")["counters"]["link"][key] > n

            if kind == "unplug":
                control(ctl, "unplug 1")
                t0 = time.monotonic() + 1.0  # the port returns after 1 s
            else:
                control(ctl, "reset")
                t0 = time.monotonic()
            wait(noticed, 30, f"{kind} noticed")
            while True:
                try:
                    c.close()
                    c = DaemonClient(str(sock))
                    if c.request("STATUS")["phase"] == "running":
                        break
                except OSError:
                    pass
                time.sleep(0.05)
            recoveries.append(max(0.0, time.monotonic() - t0))
            if trace is not None:
                trace.write(json.dumps({"wall": time.monotonic(), "fault": kind}) + "\n")
        sample("after", a.seconds_after)
        st = c.request("STATUS")
        fk = control(ctl, "stats")
        alive = daemon.poll() is None
        c.close()
    except BaseException:
        print(f"run failed: its daemon log and state are kept in {tmp}", file=sys.stderr)
        raise
    finally:
        if trace is not None:
            trace.close()
        for p in (daemon, fake):
            p.send_signal(signal.SIGTERM)
            p.wait(20)
    if alive:  # a run that went through keeps nothing behind
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"the daemon died: its log and state are kept in {tmp}", file=sys.stderr)
    return {"phases": phases, "recoveries": recoveries, "status": st, "fake": fk, "alive": alive}


def summary(label: str, r: dict) -> None:
    print(f"--- {label}")
    for ph, xs in r["phases"].items():
        if not xs:
            continue
        err = [x.error_m for x in xs]
        nees = [x.nees2 for x in xs if math.isfinite(x.nees2)]
        rmse = math.sqrt(sum(e * e for e in err) / len(err))
        print(
            f"{ph:>7}: position RMSE {rmse:.3f} m, max {max(err):.2f} m, "
            f"median NEES(x,y) {statistics.median(nees):.1f} ({len(err)} samples)"
        )
    rec = r["recoveries"]
    if rec:
        print(
            f"recovery: median {statistics.median(rec):.2f} s, max {max(rec):.2f} s, n {len(rec)}"
        )
    reg, fk = r["status"]["counters"]["registry"], r["fake"]
    print(
        f"messages: sent {fk['sent']}, received {reg['messages']}, sequence gaps {reg['lost']}, "
        f"dropped by the radio {fk.get('dropped_radio', 0)}; daemon alive: {r['alive']}"
    )
    for ph in ("during", "after"):
        if r["phases"][ph]:
            consistency(ph, r["phases"][ph])


class Verdict(NamedTuple):
    """One robot's mean NEES of one dof in a phase, against the two-sided band at the
    per-robot level (95 %) and at the family level (the Sidak level making the fleet's
    verdict a 95 % test)."""

    robot: int
    dof: int
    mean: float
    n_eff: float
    band: tuple[float, float]
    family_band: tuple[float, float]


def _call(v: float, band: tuple[float, float]) -> str:
    lo, hi = band
    return "ok" if lo <= v <= hi else ("OVER" if v > hi else "UNDER")


def verdicts(xs: list[Score], level: float = 0.95) -> list[Verdict]:
    """Per robot with at least 3 finite scores, its mean NEES2 and NEES3 against the band of
    ``level`` and against the band of ``family_level(level, tests)``, ``tests`` = 2 per robot,
    so that a consistent fleet passes every family band with probability ``level``."""
    mine = {
        r: [x for x in xs if x.robot == r and math.isfinite(x.nees3)]
        for r in sorted({x.robot for x in xs})
    }
    mine = {r: v for r, v in mine.items() if len(v) >= 3}
    fam = family_level(level, max(1, 2 * len(mine)))
    out = []
    for robot, ys in mine.items():
        for dof, v, z in (
            (2, np.array([x.nees2 for x in ys]), np.array([x.z2 for x in ys])),
            (3, np.array([x.nees3 for x in ys]), np.array([x.z3 for x in ys])),
        ):
            n_eff = nees_effective_samples(z)
            band, fband = nees_band(n_eff, dof, level), nees_band(n_eff, dof, fam)
            out.append(Verdict(robot, dof, float(v.mean()), n_eff, band, fband))
    return out


def consistency(phase: str, xs: list[Score]) -> tuple[bool, bool]:
    """Per robot, in ``phase``: the mean NEES of x-y (2x2 covariance, dof 2) and of
    x-y-heading (3x3, dof 3) against the two-sided 95 % band of a consistent estimate's mean
    over as many independent samples as the correlated series is worth
    (``nees_effective_samples`` of the whitened errors: the samples of one robot 0.5 s apart
    are far from independent). Each robot's verdict: ok, OVER (over-confident) or UNDER
    (under-confident). Beside it, the fleet's family-wise verdict: the same means against
    the Sidak-corrected band (``family_level``), so that a consistent fleet of five robots
    passes it 95 % of the time (all ten 95 % verdicts together: ``0.95 ** 10`` = 60 %).
    Returns (every robot inside its 95 % band, every robot inside its family band)."""
    vs = verdicts(xs)
    print(f"{phase}, per robot:")
    for robot in sorted({v.robot for v in vs}):
        mine = [x for x in xs if x.robot == robot and math.isfinite(x.nees3)]
        worst = max(mine, key=lambda x: x.nees2)
        parts = [
            f"NEES{v.dof} {v.mean:.2f} in [{v.band[0]:.2f}, {v.band[1]:.2f}] (n_eff "
            f"{v.n_eff:.1f}) {_call(v.mean, v.band)}, family [{v.family_band[0]:.2f}, "
            f"{v.family_band[1]:.2f}] {_call(v.mean, v.family_band)}"
            for v in vs
            if v.robot == robot
        ]
        rmse = math.sqrt(sum(x.error_m**2 for x in mine) / len(mine))
        print(
            f"  robot {robot}: {len(mine)} samples, "
            f"RMSE {rmse:.3f} m, {'; '.join(parts)}; worst {worst.error_m:.3f} m at "
            f"NEES2 {worst.nees2:.1f} ({math.sqrt(worst.nees2):.1f} sigma)"
        )
    ok = all(_call(v.mean, v.band) == "ok" for v in vs)
    fleet = all(_call(v.mean, v.family_band) == "ok" for v in vs)
    level = family_level(0.95, max(1, len(vs)))
    print(f"{phase}: every robot consistent (95 % band): {ok}")
    print(
        f"{phase}: fleet consistent (family-wise 95 %, Sidak: {len(vs)} tests at "
        f"{100 * level:.2f} % each): {fleet}"
    )
    return ok, fleet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faults", type=int, default=20)
    ap.add_argument("--world", default="sim:mrclam-arena")
    ap.add_argument("--speed", type=float, default=3.0)
    ap.add_argument("--seconds-before", type=float, default=20.0)
    ap.add_argument("--seconds-after", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--estimator", default="pso-fastslam", help="the demo's unless given")
    ap.add_argument("--trace", help="write every scored pose to TRACE.<faults>.jsonl")
    ap.add_argument(
        "--reset-fraction", type=float, default=0.3, help="faults that are coordinator resets"
    )
    ap.add_argument(
        "--world-seconds",
        type=float,
        default=1200.0,
        help="world length: a looping world's restart teleports every robot (a kidnapping, "
        "not a radio fault), so the run must end before it",
    )
    ap.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="an [estimator.filter] setting for both runs, e.g. serve_gap_posterior=false",
    )
    a = ap.parse_args()
    a.filter = dict(_setting(kv) for kv in a.filter)
    clean = run(a, 0)
    faulty = run(a, a.faults)
    summary("no faults", clean)
    summary(f"{a.faults} faults (unplug 1 s / coordinator reset {a.reset_fraction:.0%})", faulty)
    after_clean = [x.error_m for x in clean["phases"]["after"]]
    after_faulty = [x.error_m for x in faulty["phases"]["after"]]
    if after_clean and after_faulty:
        rc = math.sqrt(sum(e * e for e in after_clean) / len(after_clean))
        rf = math.sqrt(sum(e * e for e in after_faulty) / len(after_faulty))
        print(f"after the faults / without: {rf / rc:.2f}x position RMSE")


if __name__ == "__main__":
    main()
