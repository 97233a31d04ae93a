"""The demo world's filter models the demo world's motion noise (``gateway/worlds/arena.py``).

``simulate_arena`` executes each (v, w) command with a speed error and a turn-rate error held
0.2 s; the filter's ``MotionNoise`` (continuous white noise: path-length variance
``(alpha_v v^2 + q_v) dt``, heading variance ``(alpha_w w^2 + q_w) dt``) must model that
error, times the filter's own stated inflation (``arena.FILTER_NOISE_FACTOR``): the
speed-proportional part ``alpha_v`` and the turn-rate part ``q_w`` (the floor ``q_v`` is the
filter's, not the world's: ``arena.Q_V_FLOOR``). Measured here from the simulation itself: over
1 s windows, the executed path length and heading change against the commanded ones."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.estimator.events import Odometry
from gateway.worlds import arena

WINDOW_STEPS = 50  # 1 s of 50 Hz commands


def _window_ratios(seed: int) -> tuple[float, float]:
    """Mean over 1 s windows of (executed - commanded)^2 / the filter's variance, for the
    path length (m; its speed-proportional part ``alpha_v v^2``, windows the robot moved in)
    and the heading change (rad; ``alpha_w w^2 + q_w``), over five robots and 200 s."""
    events, truth, _, _ = arena.simulate_arena(5, seed, 200.0)
    mo = arena.config().motion
    dist, head = [], []
    for rid, tr in truth.items():
        cmd = np.array([(e.v, e.w) for e in events if isinstance(e, Odometry) and e.robot == rid])
        step = np.hypot(np.diff(tr[:, 1]), np.diff(tr[:, 2]))  # executed: |v| dt per step
        turn = np.diff(np.unwrap(tr[:, 3]))
        n = (len(step) // WINDOW_STEPS) * WINDOW_STEPS
        v, w = cmd[:n, 0], cmd[:n, 1]
        dt = arena.DT_ODOM
        d_err = (step[:n] - v * dt).reshape(-1, WINDOW_STEPS).sum(1)
        h_err = (turn[:n] - w * dt).reshape(-1, WINDOW_STEPS).sum(1)
        d_var = (mo.alpha_v * v * v * dt).reshape(-1, WINDOW_STEPS).sum(1)
        h_var = ((mo.alpha_w * w * w + mo.q_w) * dt).reshape(-1, WINDOW_STEPS).sum(1)
        moved = d_var > 0
        dist.append(d_err[moved] ** 2 / d_var[moved])
        head.append(h_err**2 / h_var)
    return float(np.concatenate(dist).mean()), float(np.concatenate(head).mean())


@pytest.mark.parametrize("seed", [0, 1])
def test_the_arena_filter_covers_the_simulated_motion_noise_without_overstating_it(
    seed: int,
) -> None:
    """A filter whose noise is ``k`` times the world's sees squared errors ``1/k`` of its
    variance on average. MRCLAM's motion noise (real robots; the arena's filter before)
    overstated this world's ~200 times in path length and ~25 in heading (ratios 0.005 and
    0.04)."""
    k = arena.FILTER_NOISE_FACTOR
    d, h = _window_ratios(seed)
    assert 0.8 / k <= d <= 1.25 / k, (d, 1 / k)
    assert 0.8 / k <= h <= 1.25 / k, (h, 1 / k)
