"""Motion (eq. 7) and range/bearing observation (eq. 8) models, vectorised over particles.

Frames: world frame, metres; heading yaw in radians, CCW from +x; bearings in the robot's body
frame, CCW positive. Arrays are structure-of-arrays: poses ``(N, 3)`` = ``x, y, theta``.

Motion: the paper's eq. 7 advances the position along ``theta + w*dt`` (the heading at the end of
the step); we use the midpoint heading ``theta + w*dt/2``, which is second-order accurate for the
same cost. A run of odometry segments is integrated in one shot with cumulative sums, and its
linearised noise is returned as ``(G, Q)`` with ``Sigma_new = G Sigma G^T + Q``.
"""

from __future__ import annotations

import numpy as np

from gateway.estimator.config import MotionNoise, SensorNoise

TWO_PI = 2.0 * np.pi
# A position uncertainty of s metres turns into a bearing uncertainty of about s / range; below
# this range (m) the bearing is taken to be this uncertain at most.
MIN_BEARING_RANGE_M = 0.3


def wrap(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % TWO_PI - np.pi


def integrate(
    pose: np.ndarray, segs: np.ndarray, noise: MotionNoise
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate ``segs`` (K, 3) rows ``dt, v, w`` from ``pose`` (N, 3).

    Returns ``(pose_T (N,3), G (N,3,3), Q (N,3,3))``: the deterministic end pose, the Jacobian of
    the end pose w.r.t. the start pose, and the accumulated process noise covariance.

    The commands are the same for every particle, so the path is integrated once in the frame
    of the start heading (O(K)) and rotated into each particle's frame (O(N)): exact, and
    independent of the number of segments per particle.
    """
    # Imported here: the compiled kernels load only where motion is integrated,
    # not with every module that needs the models' plain-numpy helpers (the daemon's start).
    from gateway.estimator.compiled import motion_in_frames, path_moments

    m = path_moments(
        np.ascontiguousarray(segs, dtype=float), noise.alpha_v, noise.q_v, noise.alpha_w, noise.q_w
    )
    return motion_in_frames(np.ascontiguousarray(pose, dtype=float), m, noise.q_xy)


def calibrated_range(r: np.ndarray, b: np.ndarray, sensor: SensorNoise) -> np.ndarray:
    """True range (m) from measured ranges ``r`` (m) at bearings ``b`` (rad): the inverse of
    ``r_measured = r * (1 + k0 + k2 * b**2) + bias`` (``SensorNoise.range_*``), with |b| held
    at the calibration's validity limit (the config guarantees a scale >= 0.5 there)."""
    bc = np.minimum(np.abs(b), sensor.range_calibration_max_bearing_rad)
    return np.maximum(r - sensor.range_bias_m, 0.0) / sensor.range_scale(bc)  # bias > r: 0 m


def range_sigma(r: np.ndarray, sensor: SensorNoise) -> np.ndarray:
    return sensor.sigma_range_m + sensor.sigma_range_per_m * np.abs(r)


def predict_obs(pose: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, ...]:
    """Predicted range/bearing of targets (..., 2) from poses (..., 3), with Jacobians.

    Returns ``(r, b, dx, dy, q)``; the Jacobian w.r.t. the target is
    ``[[dx/r, dy/r], [-dy/q, dx/q]]``; w.r.t. the pose ``[[-dx/r, -dy/r, 0], [dy/q, -dx/q, -1]]``.
    """
    dx = target[..., 0] - pose[..., 0]
    dy = target[..., 1] - pose[..., 1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    b = wrap(np.arctan2(dy, dx) - pose[..., 2])
    return r, b, dx, dy, q
