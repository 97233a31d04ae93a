"""Particle Swarm Optimisation over candidate poses (eq. 4-5, 15-16), vectorised.

Each particle of the filter is one swarm member. Its fitness is a log-density, e.g.
``log p(z | x) + log p(x | x_prev, u)`` (eq. 9 uses the likelihood alone; adding the prior makes
the swarm look for the posterior mode, which is what the proposal around it needs).
Velocities follow eq. 4 with a linearly decreasing inertia; they are clamped per particle and per
dimension to ``v_max`` (eq. 4's ``v_max``, here in units of the prior's sigma). Headings wrap.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gateway.estimator import compiled as kernels
from gateway.estimator.config import PSOConfig


@dataclass(slots=True)
class SwarmResult:
    pbest: np.ndarray  # (N,3) each member's best pose
    pbest_fit: np.ndarray  # (N,)
    gbest: np.ndarray  # (3,)
    iterations: int
    history: list[float]  # gbest fitness per iteration (for the convergence plot)


def run_swarm(
    x0: np.ndarray,
    fitness: Callable[[np.ndarray], np.ndarray],
    v_max: np.ndarray,
    cfg: PSOConfig,
    rng: np.random.Generator,
    iterations: int | None = None,
) -> SwarmResult:
    """Run PSO from positions ``x0`` (N,3); ``v_max`` (N,3) or (3,) clamps the velocity."""
    iters = cfg.iterations if iterations is None else iterations
    x = x0.copy()
    vel = np.zeros_like(x)
    vmax = np.ascontiguousarray(np.broadcast_to(np.asarray(v_max, float), x.shape))  # (N,3)
    f = fitness(x)
    pbest, pfit = x.copy(), f.copy()
    g = int(np.argmax(pfit))
    gbest, gfit = pbest[g].copy(), float(pfit[g])
    history = [gfit]
    done = 0
    stalled = 0
    for k in range(iters):
        w = cfg.inertia_start + (cfg.inertia_end - cfg.inertia_start) * k / max(iters - 1, 1)
        r1 = rng.random(x.shape)
        r2 = rng.random(x.shape)
        # velocity (eq. 4, clamped) and position (eq. 5) of every member, in one pass
        kernels.swarm_move(x, vel, pbest, gbest, r1, r2, w, cfg.c1, cfg.c2, vmax)
        f = fitness(x)
        g = int(kernels.swarm_best(x, f, pbest, pfit))
        gain = float(pfit[g]) - gfit
        gbest, gfit = pbest[g].copy(), float(pfit[g])
        history.append(gfit)
        done = k + 1
        stalled = stalled + 1 if gain < cfg.early_stop_tol else 0
        if stalled >= 2:  # no gbest improvement twice in a row
            break
    return SwarmResult(pbest, pfit, gbest, done, history)
