"""Shared types for estimator back ends: observations, estimates, the back-end interface."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from gateway.estimator.config import FilterConfig, SensorNoise
from gateway.estimator.models import calibrated_range, range_sigma


class EstimatorError(ValueError):
    """Caller error: a bad value or an impossible event. The estimator state is untouched."""


@dataclass(frozen=True, slots=True)
class Obs:
    """One range/bearing observation: metres, radians in the observer's body frame."""

    subject: int
    is_robot: bool
    range: float
    bearing: float
    # Variance added to the sensor's (m^2, rad^2): what the observer may have moved since the
    # observation was taken, for one applied late (``StreamingEstimator``); 0 otherwise.
    extra_range_var: float = 0.0
    extra_bearing_var: float = 0.0


@dataclass(frozen=True, slots=True)
class RobotEstimate:
    """World-frame pose (x m, y m, yaw rad), its 3x3 covariance, and filter health."""

    robot: int
    t: float
    mean: np.ndarray
    cov: np.ndarray
    n_eff: float = 1.0
    updates: int = 0


@dataclass(slots=True)
class UpdateStats:
    pso_iterations: int = 0
    pso_moved_m: float = 0.0
    resampled: bool = False
    rejected: int = 0
    n_eff: float = 0.0
    nis: float = 0.0  # mean normalised innovation squared per observation at the prior (2: fit)


def obs_arrays(obs: list[Obs], sensor: SensorNoise, factor: float = 1.0) -> tuple[np.ndarray, ...]:
    """(z (K,2), r11 (K,), r22 (K,)): ranges calibrated, variances scaled by ``factor``.

    The calibration inverts the sensor model ``r_measured = r * (1 + k0 + k2 * b**2) + bias``
    (b the bearing, measured far more precisely than the range, so dividing by the factor
    adds no noise worth modelling); ``range_sigma`` is then taken at the calibrated range.
    """
    z = np.array([[o.range, o.bearing] for o in obs], dtype=float)
    z[:, 0] = calibrated_range(z[:, 0], z[:, 1], sensor)
    sr = range_sigma(z[:, 0], sensor)
    r11 = factor * sr * sr
    r22 = np.full(len(obs), factor * sensor.sigma_bearing_rad**2)
    if any(o.extra_range_var or o.extra_bearing_var for o in obs):
        r11 = r11 + np.array([o.extra_range_var for o in obs])
        r22 = r22 + np.array([o.extra_bearing_var for o in obs])
    return z, r11, r22


class Backend(ABC):
    """An estimator over all robots and landmarks, fed in time order by the stream front end."""

    name: str = "backend"

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.robot_sensor = config.robot_sensor or config.sensor

    @abstractmethod
    def add_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None: ...

    @abstractmethod
    def reset_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        """Robot ``rid`` is re-found at ``pose`` with ``cov`` at time ``t``: its old estimate
        (and, for a joint filter, its correlation with the map) is forgotten."""

    @abstractmethod
    def predict(self, rid: int, dt: float, v: float, w: float) -> None:
        """Advance robot ``rid`` by ``dt`` s under command (v m/s, w rad/s)."""

    @abstractmethod
    def update(self, rid: int, t: float, obs: list[Obs]) -> UpdateStats:
        """Fuse one batch of observations taken by ``rid`` at time ``t``."""

    @abstractmethod
    def diffuse(self, rid: int, cov: np.ndarray) -> None:
        """Add ``cov`` (3x3, m^2 / rad^2) to robot ``rid``'s pose uncertainty: motion the
        odometry did not see (a radio gap)."""

    @abstractmethod
    def robot_estimate(self, rid: int, t: float) -> RobotEstimate: ...

    def robot_estimates(self, rids: list[int]) -> dict[int, RobotEstimate]:
        """Estimates of several robots (a back end may do them in one pass)."""
        return {r: self.robot_estimate(r, 0.0) for r in rids}

    @abstractmethod
    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Landmark id -> (mean (2,), covariance (2,2)), world frame."""

    def robots(self) -> list[int]:
        return sorted(self._robot_ids())

    @abstractmethod
    def _robot_ids(self) -> list[int]: ...
