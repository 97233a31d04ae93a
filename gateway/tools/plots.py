"""Plots (matplotlib, an optional extra): trajectories vs truth with landmark 2-sigma ellipses,
position error over time, and the PSO convergence of the last swarm (the paper's Fig. 10-11)."""

from __future__ import annotations

from typing import Any

import numpy as np


def plot_result(res: dict[str, Any], path: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("plots need matplotlib: .venv/bin/pip install -e '.[plot]'") from None
    tracks, truths = res["_tracks"], res["_truth"]
    est = res["_estimator"]
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.5))
    ax = axes[0]
    for rid, tr in tracks.items():
        m = np.asarray(tr.mean)
        (line,) = ax.plot(m[:, 0], m[:, 1], lw=1, label=f"robot {rid} estimate")
        t = truths[rid]
        ax.plot(t[:, 0], t[:, 1], "--", lw=0.8, color=line.get_color(), alpha=0.6)
    lt = res["_landmarks_truth"]
    if lt:
        xy = np.array(list(lt.values()))
        ax.plot(xy[:, 0], xy[:, 1], "k*", ms=7, label="landmarks (truth)")
    for _, (mu, cov) in est.landmarks().items():
        vals, vecs = np.linalg.eigh(cov)
        ang = np.linspace(0, 2 * np.pi, 40)
        ell = vecs @ (
            2 * np.sqrt(np.maximum(vals, 0))[:, None] * np.stack([np.cos(ang), np.sin(ang)])
        )
        ax.plot(mu[0] + ell[0], mu[1] + ell[1], "r-", lw=0.6)
        ax.plot(*mu, "r+", ms=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{res['estimator']}: estimate (solid), truth (dashed), map 2σ (red)")
    ax.legend(fontsize=7, loc="best")
    ax = axes[1]
    for rid, tr in tracks.items():
        m, t = np.asarray(tr.mean), truths[rid]
        ax.plot(
            np.asarray(tr.t) - tr.t[0],
            np.hypot(m[:, 0] - t[:, 0], m[:, 1] - t[:, 1]),
            lw=0.8,
            label=f"robot {rid}",
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m]")
    ax.set_title(f"position RMSE {res['rmse_position_m']:.3f} m, NEES {res['nees_mean']:.1f}")
    ax.legend(fontsize=7)
    ax = axes[2]
    hist = getattr(est.backend, "last_swarm_history", [])
    if hist:
        ax.plot(range(len(hist)), hist, "o-")
        ax.set_title("PSO convergence (last swarm): gbest log-fitness")
        ax.set_xlabel("iteration")
    else:
        ax.set_title("no swarm (estimator without PSO)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
