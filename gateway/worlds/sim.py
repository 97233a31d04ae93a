"""Simulator on the seed paper's map (35 landmarks, 17 waypoints: Bailey's ``example_webmap``).

Vehicle and sensor parameters from ``../shared/datasets/paper-webmap/SOURCE.md``: speed 3 m/s,
wheel base 4 m, steering limited to 30 deg and 20 deg/s, control every 0.025 s with noise
sigma_V 0.3 m/s and sigma_G 3 deg, observations every 0.2 s up to 30 m.

Deviation, on purpose: the true vehicle moves as a unicycle driven by the bicycle's turn rate
``w = V sin(G) / B`` (motion along the heading). Bailey's simulator moves along ``theta + G``
(a slip angle the (v, w) odometry of eq. 7 cannot express); keeping truth and model in one
family makes the comparison between estimators about the estimators.

Scenarios: ``paper-small-noise`` (sigma_r 0.1 m, sigma_b 1 deg, Bailey's defaults),
``paper-large-noise`` (the paper does not state its values; we use ten times the small noise in
both: sigma_r 1.0 m, sigma_b 10 deg), ``paper-medium-noise`` (sigma_r 1.0 m, sigma_b 5 deg: our
first choice of "large", kept because the ranking of the estimators turns between it and the
large one, see ``bench/paper.py``), ``paper-multi`` (medium noise, robots start spread along the
waypoint loop and observe each other within range; the daemon's demo world).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, MotionNoise, SensorNoise
from gateway.estimator.events import Observations, Odometry, time_order
from gateway.estimator.models import wrap

SPEED = 3.0
WHEEL_BASE = 4.0
MAX_STEER = np.deg2rad(30)
MAX_STEER_RATE = np.deg2rad(20)
DT_CONTROL = 0.025
DT_OBSERVE = 0.2
SIGMA_V = 0.3
SIGMA_G = np.deg2rad(3)
MAX_RANGE = 30.0
WAYPOINT_SWITCH_M = 1.0
# Subjects: robots are 1..R, landmarks 101..135.
LANDMARK_SUBJECT_BASE = 100

SCENARIOS: dict[str, dict[str, float | int]] = {
    "paper-small-noise": {"sigma_r": 0.1, "sigma_b": np.deg2rad(1.0), "robots": 1},
    "paper-medium-noise": {"sigma_r": 1.0, "sigma_b": np.deg2rad(5.0), "robots": 1},
    "paper-large-noise": {"sigma_r": 1.0, "sigma_b": np.deg2rad(10.0), "robots": 1},
    "paper-multi": {"sigma_r": 1.0, "sigma_b": np.deg2rad(5.0), "robots": 3},
    # MRCLAM's geometry and noise (gateway/worlds/arena.py): the default demo world.
    "mrclam-arena": {"sigma_r": 0.04, "sigma_b": 0.025, "robots": 5},
}


def load_webmap(path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(landmarks (35,2), waypoints (17,2)) from the text webmap."""
    p = Path(path) if path else find_webmap()
    lines = [
        ln.split() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")
    ]
    blocks: dict[str, np.ndarray] = {}
    i = 0
    while i < len(lines):
        tag, _, n = lines[i][0], lines[i][1], int(lines[i][2])
        blocks[tag] = np.array([[float(v) for v in row] for row in lines[i + 1 : i + 1 + n]])
        i += 1 + n
    return blocks["lm"], blocks["wp"]


def find_webmap() -> Path:
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        p = base / ".." / "shared" / "datasets" / "paper-webmap" / "webmap.txt"
        if p.exists():
            return p.resolve()
    raise FileNotFoundError("paper-webmap/webmap.txt not found under ../shared/datasets/")


@dataclass
class SimRun:
    events: list[Odometry | Observations]
    truth: dict[int, np.ndarray]  # robot -> (T,4) t, x, y, theta
    initial: dict[int, tuple[float, np.ndarray]]
    landmarks: dict[int, np.ndarray]
    config: FilterConfig


def scenario_config(name: str, particles: int = 100, seed: int = 0) -> FilterConfig:
    if name == "mrclam-arena":
        from gateway.worlds import arena

        return arena.config(particles, seed)
    sc = SCENARIOS[name]
    # Filter noise = simulated noise (discrete white noise per control step -> per-second rate).
    q_v = SIGMA_V**2 * DT_CONTROL
    q_w = (SPEED * SIGMA_G / WHEEL_BASE) ** 2 * DT_CONTROL
    sensor = SensorNoise(
        sigma_range_m=float(sc["sigma_r"]), sigma_bearing_rad=float(sc["sigma_b"]), gate_nis=50.0
    )
    return FilterConfig(
        particles=particles,
        seed=seed,
        motion=MotionNoise(
            alpha_v=0.0,
            q_v=2 * q_v,
            alpha_w=0.0,
            q_w=2 * q_w,
            max_speed_m_s=1.2 * SPEED,
            max_turn_rad_s=float(SPEED * np.sin(MAX_STEER) / WHEEL_BASE),
        ),
        sensor=sensor,
        robot_sensor=sensor,
    )


def simulate(
    name: str,
    robots: int | None = None,
    seed: int = 0,
    duration: float | None = None,
    loops: int = 1,
    particles: int = 100,
    map_path: str | Path | None = None,
) -> SimRun:
    """Simulate ``name``; returns events (robots 1..R, landmarks 101..), truth, config."""
    if name == "mrclam-arena":
        from gateway.worlds import arena

        evs, truth, initial, landmarks = arena.simulate_arena(robots, seed, duration)
        return SimRun(evs, truth, initial, landmarks, arena.config(particles, seed))
    sc = SCENARIOS[name]
    n_rob = int(robots or sc["robots"])
    lms, wps = load_webmap(map_path)
    rng = np.random.default_rng(seed)
    sr, sb = float(sc["sigma_r"]), float(sc["sigma_b"])
    states = []
    for k in range(n_rob):
        w0 = (k * len(wps)) // n_rob
        start = wps[w0 - 1] if w0 else np.array([0.0, 0.0])
        nxt = wps[w0]
        th = float(np.arctan2(*(nxt - start)[::-1]))
        states.append(
            {"x": np.array([start[0], start[1], th]), "g": 0.0, "wp": w0, "laps": 0, "done": False}
        )
    t = 0.0
    evs: list[Odometry | Observations] = []
    truth: dict[int, list[list[float]]] = {k + 1: [] for k in range(n_rob)}
    initial = {k + 1: (0.0, states[k]["x"].copy()) for k in range(n_rob)}
    t_end = duration if duration is not None else 1e9
    next_obs = DT_OBSERVE
    while t < t_end and not all(s["done"] for s in states):
        for k, s in enumerate(states):
            truth[k + 1].append([t, *s["x"]])
            evs.append(_drive(s, k + 1, t, wps, loops, rng))
        t = round(t + DT_CONTROL, 6)
        if t >= next_obs - 1e-9:
            next_obs += DT_OBSERVE
            for k in range(len(states)):
                evs += _sightings(states, k, t, lms, sr, sb, rng)
    evs.sort(key=time_order)
    return SimRun(
        evs,
        {k: np.array(v) for k, v in truth.items()},
        initial,
        {LANDMARK_SUBJECT_BASE + j + 1: lm for j, lm in enumerate(lms)},
        scenario_config(name, particles, seed),
    )


def _drive(
    s: dict[str, Any], rid: int, t: float, wps: np.ndarray, loops: int, rng: np.random.Generator
) -> Odometry:
    """One control step of robot ``rid`` (state ``s``, moved in place) towards its waypoint;
    returns its measured command at ``t``."""
    x = s["x"]
    if s["done"]:
        return Odometry(t, rid, 0.0, 0.0)
    wp = wps[s["wp"]]
    d = wp - x[:2]
    if np.hypot(*d) < WAYPOINT_SWITCH_M:
        s["wp"] += 1
        if s["wp"] >= len(wps):
            s["wp"] = 0
            s["laps"] += 1
            if s["laps"] >= loops:
                s["done"] = True
        wp = wps[s["wp"]]
        d = wp - x[:2]
    want = wrap(np.arctan2(d[1], d[0]) - x[2])
    dg = np.clip(want - s["g"], -MAX_STEER_RATE * DT_CONTROL, MAX_STEER_RATE * DT_CONTROL)
    s["g"] = float(np.clip(s["g"] + dg, -MAX_STEER, MAX_STEER))
    w_true = SPEED * np.sin(s["g"]) / WHEEL_BASE
    v_meas = SPEED + rng.normal(0, SIGMA_V)
    w_meas = v_meas * np.sin(s["g"] + rng.normal(0, SIGMA_G)) / WHEEL_BASE
    mid = x[2] + w_true * DT_CONTROL / 2
    x[0] += SPEED * DT_CONTROL * np.cos(mid)
    x[1] += SPEED * DT_CONTROL * np.sin(mid)
    x[2] = float(wrap(x[2] + w_true * DT_CONTROL))
    return Odometry(t, rid, float(v_meas), float(w_meas))


def _sightings(
    states: list[dict[str, Any]],
    k: int,
    t: float,
    lms: np.ndarray,
    sr: float,
    sb: float,
    rng: np.random.Generator,
) -> list[Observations]:
    """What robot ``k + 1`` sees at ``t``: landmarks and the other robots in range, in
    messages of at most 11."""
    x = states[k]["x"]
    obs: list[Obs] = []
    for j, lm in enumerate(lms):
        o = _observe(x, lm, sr, sb, rng)
        if o:
            obs.append(Obs(LANDMARK_SUBJECT_BASE + j + 1, False, *o))
    for k2, s2 in enumerate(states):
        if k2 != k:
            o = _observe(x, s2["x"][:2], sr, sb, rng)
            if o:
                obs.append(Obs(k2 + 1, True, *o))
    return [Observations(t, k + 1, tuple(obs[c : c + 11])) for c in range(0, len(obs), 11)]


def _observe(
    x: np.ndarray, target: np.ndarray, sr: float, sb: float, rng: np.random.Generator
) -> tuple[float, float] | None:
    dx, dy = target[0] - x[0], target[1] - x[1]
    r = float(np.hypot(dx, dy))
    if r > MAX_RANGE:
        return None
    b = float(wrap(np.arctan2(dy, dx) - x[2] + rng.normal(0, sb)))
    return max(0.0, r + float(rng.normal(0, sr))), b
