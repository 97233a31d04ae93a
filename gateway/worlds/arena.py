"""``sim:mrclam-arena``: a simulated world whose geometry and noise match the UTIAS MRCLAM
robots, so the demo shows the product as it performs on real robots (the default demo world).

Geometry (like MRCLAM's indoor arena, not a copy of it): a 6 m x 10 m floor, x in [-1.5, 4.5],
y in [-5, 5], fifteen landmarks in clusters along its edges, five robots. The robots wander
between random waypoints at 0.05-0.12 m/s (MRCLAM's robots drive <= 0.09 m/s) turning at
<= 0.5 rad/s, and keep 0.6 m from the walls.

Sensors (MRCLAM's camera, as ``../shared/notes/estimation.md`` and the calibration measured):
a forward camera with a +-0.59 rad field of view up to 5 m, one frame every 0.38 s per robot
(2.6 Hz, each robot at its own phase), range sigma 0.04 m + 0.03 m per metre, bearing sigma
0.025 rad, no range bias (the gateway's calibration is MRCLAM-specific; this camera is
calibrated). Odometry: (v, w) commands at 50 Hz; the robot executes them with a 5 % speed error
and a 0.03 rad/s turn-rate error, each drawn anew every 0.2 s.

The filter (:func:`config`) takes MRCLAM's motion noise, fitted to real robots, which is far
larger than this world's: as white noise of the same long-run rate the held errors are
``alpha_v = 0.05^2 * 0.2`` (m^2 per (m/s)^2 per s) and ``q_w = 0.03^2 * 0.2`` rad^2/s, and
MRCLAM's noise overstates them 200-280 times in path length and ~25 times in heading (1 s
windows). Modelled on this world's instead (5 times those rates plus a path-length jitter),
the fault-free error halved but after radio outages the served sigma came out
over-confident (README "The demo world's own noise, tried"): the overstated motion noise is
what keeps it honest after re-finds here, so it stays.
"""

from __future__ import annotations

import numpy as np

from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig, SensorNoise, mrclam_config
from gateway.estimator.events import Observations, Odometry, time_order
from gateway.estimator.models import wrap

NAME = "mrclam-arena"
X_RANGE, Y_RANGE = (-1.5, 4.5), (-5.0, 5.0)
WALL_MARGIN_M = 0.6
LANDMARKS = np.array(  # clusters along the edges and two in the middle of the floor
    [
        [-1.2, -4.6], [0.2, -4.8], [1.6, -4.7], [3.0, -4.8], [4.2, -4.4],
        [4.3, -2.0], [4.4, 0.2], [4.2, 2.5], [4.1, 4.6], [2.4, 4.8],
        [0.6, 4.7], [-1.2, 4.4], [-1.3, 1.5], [-1.3, -1.6], [1.6, 0.0],
    ]
)  # fmt: skip
LANDMARK_SUBJECT_BASE = 100
ROBOTS = 5
DT_ODOM = 0.02
DT_FRAME = 0.38
NOISE_HOLD_S = 0.2
SPEED_RANGE = (0.05, 0.12)
MAX_TURN = 0.5
WAYPOINT_REACHED_M = 0.3
HALF_FOV = 0.59
MAX_RANGE = 5.0
SIGMA_R0, SIGMA_R_PER_M, SIGMA_B = 0.04, 0.03, 0.025
SPEED_ERROR, TURN_NOISE = 0.05, 0.03


def config(particles: int = 100, seed: int = 0) -> FilterConfig:
    """The filter for this world: MRCLAM's motion noise (larger than this world's, see the
    module's docstring) without its command lead, this camera's (calibrated) noise."""
    camera = SensorNoise(
        sigma_range_m=SIGMA_R0,
        sigma_range_per_m=SIGMA_R_PER_M,
        sigma_bearing_rad=SIGMA_B,
        gate_nis=30.0,
    )
    base = mrclam_config(particles=particles, seed=seed)
    # These robots execute a command the moment it is sent (``simulate_arena``): no command
    # lead, unlike MRCLAM's robots (0.2 s). Left at 0.2 s, every estimate trailed the truth.
    motion = base.motion.model_copy(update={"command_delay_s": 0.0})
    return base.model_copy(update={"sensor": camera, "robot_sensor": camera, "motion": motion})


def _waypoint(rng: np.random.Generator) -> np.ndarray:
    lo = np.array([X_RANGE[0], Y_RANGE[0]]) + WALL_MARGIN_M
    hi = np.array([X_RANGE[1], Y_RANGE[1]]) - WALL_MARGIN_M
    return rng.uniform(lo, hi)


def _sight(
    x: np.ndarray, target: np.ndarray, rng: np.random.Generator
) -> tuple[float, float] | None:
    d = target - x[:2]
    r = float(np.hypot(*d))
    b = float(wrap(np.arctan2(d[1], d[0]) - x[2]))
    if r > MAX_RANGE or abs(b) > HALF_FOV or r < 0.2:
        return None
    r_meas = r + rng.normal(0, SIGMA_R0 + SIGMA_R_PER_M * r)
    return max(0.0, float(r_meas)), float(wrap(b + rng.normal(0, SIGMA_B)))


def simulate_arena(
    robots: int | None = None, seed: int = 0, duration: float | None = None
) -> tuple[
    list[Odometry | Observations],
    dict[int, np.ndarray],
    dict[int, tuple[float, np.ndarray]],
    dict[int, np.ndarray],
]:
    """Events (robots 1..R, landmarks 101..115), truth (T, 4: t, x, y, theta), start poses and
    landmark positions; ``duration`` s (default 300)."""
    n = int(robots or ROBOTS)
    rng = np.random.default_rng(seed)
    t_end = 300.0 if duration is None else duration
    x = np.array([[0.3 + 0.8 * k, -3.0 + 1.5 * k, rng.uniform(-np.pi, np.pi)] for k in range(n)])
    x[:, 0] = np.clip(x[:, 0], X_RANGE[0] + 1, X_RANGE[1] - 1)
    goal = np.array([_waypoint(rng) for _ in range(n)])
    speed = rng.uniform(*SPEED_RANGE, size=n)
    err_v = np.ones(n)
    err_w = np.zeros(n)
    initial = {k + 1: (0.0, x[k].copy()) for k in range(n)}
    truth: dict[int, list[list[float]]] = {k + 1: [] for k in range(n)}
    events: list[Odometry | Observations] = []
    frame_phase = rng.uniform(0, DT_FRAME, size=n)
    next_frame = frame_phase.copy()
    next_noise = 0.0
    steps = round(t_end / DT_ODOM)
    for i in range(steps + 1):
        t = round(i * DT_ODOM, 6)
        if t >= next_noise:
            next_noise += NOISE_HOLD_S
            err_v = 1 + rng.normal(0, SPEED_ERROR, size=n)
            err_w = rng.normal(0, TURN_NOISE, size=n)
        for k in range(n):
            rid = k + 1
            truth[rid].append([t, *x[k]])
            d = goal[k] - x[k, :2]
            if np.hypot(*d) < WAYPOINT_REACHED_M:
                goal[k] = _waypoint(rng)
                speed[k] = rng.uniform(*SPEED_RANGE)
                d = goal[k] - x[k, :2]
            turn = float(wrap(np.arctan2(d[1], d[0]) - x[k, 2]))
            w_cmd = float(np.clip(1.5 * turn, -MAX_TURN, MAX_TURN))
            v_cmd = float(speed[k] * max(0.0, np.cos(turn)))  # slow down to turn on the spot
            events.append(Odometry(t, rid, round(v_cmd, 3), round(w_cmd, 3)))
            v, w = v_cmd * err_v[k], w_cmd + err_w[k]
            mid = x[k, 2] + w * DT_ODOM / 2
            x[k, 0] += v * DT_ODOM * np.cos(mid)
            x[k, 1] += v * DT_ODOM * np.sin(mid)
            x[k, 2] = float(wrap(x[k, 2] + w * DT_ODOM))
        for k in range(n):
            if t + 1e-9 < next_frame[k]:
                continue
            next_frame[k] += DT_FRAME
            seen: list[Obs] = []
            for j, lm in enumerate(LANDMARKS):
                o = _sight(x[k], lm, rng)
                if o:
                    seen.append(Obs(LANDMARK_SUBJECT_BASE + j + 1, False, *o))
            for k2 in range(n):
                if k2 != k and (o := _sight(x[k], x[k2, :2], rng)):
                    seen.append(Obs(k2 + 1, True, *o))
            for c in range(0, len(seen), 11):
                events.append(Observations(t, k + 1, tuple(seen[c : c + 11])))
    events.sort(key=time_order)
    landmarks = {LANDMARK_SUBJECT_BASE + j + 1: lm for j, lm in enumerate(LANDMARKS)}
    return events, {k: np.array(v) for k, v in truth.items()}, initial, landmarks
