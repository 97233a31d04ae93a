"""TUM trajectory files (``t x y z qx qy qz qw``), z = 0, yaw as a quaternion about +z."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gateway.estimator.metrics import Track


def write_tum(path: Path, track: Track) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for t, m in zip(track.t, track.mean, strict=True):
            yaw = float(m[2])
            f.write(
                f"{t:.6f} {m[0]:.6f} {m[1]:.6f} 0 0 0 {np.sin(yaw / 2):.9f} {np.cos(yaw / 2):.9f}\n"
            )


def read_tum(path: Path) -> np.ndarray:
    """(T,4) t, x, y, yaw."""
    a = np.atleast_2d(np.loadtxt(path))
    yaw = 2 * np.arctan2(a[:, 6], a[:, 7])
    return np.column_stack([a[:, 0], a[:, 1], a[:, 2], yaw])
