"""Shared types for estimator back ends: observations, estimates, the back-end interface."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from gateway.estimator.config import FilterConfig, RangeSensor, SensorNoise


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
class RangeObs:
    """One range-only reading (UWB two-way ranging, RSSI): metres as measured.

    ``sigma``: the node's own 1-sigma (m), None for the sensor model's; ``rssi``: the received
    power (dBm) of an RSSI-derived range, which is then weighed in log range by the path-loss
    model (``gateway.estimator.ranging``) and ``range`` is ignored. ``extra_range_var``
    (m^2): as :class:`Obs`.
    """

    subject: int
    is_robot: bool
    range: float
    sigma: float | None = None
    rssi: float | None = None
    extra_range_var: float = 0.0


LOG_2PI = math.log(2.0 * math.pi)
LINEAR, LOG_RANGE = 0, 1  # how a range reading is weighed: metres, or log metres (RSSI)


def range_arrays(
    readings: list[RangeObs], sensor: RangeSensor
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z (K,), var (K,), space (K,) int64): calibrated ranges and their variances.

    A UWB-style reading: ``z = (r - bias) / (1 + scale)`` m (``RangeSensor``), its variance
    the reading's sigma (``use_reported_sigma``) or the sensor's, plus ``extra_range_var``.
    An RSSI reading: ``z = ln d_hat`` with ``d_hat`` the path-loss model's range and variance
    ``sigma_ln^2`` (+ the extra variance over ``d_hat^2``), ``space`` :data:`LOG_RANGE`.
    """
    k = len(readings)
    z, var, space = np.empty(k), np.empty(k), np.zeros(k, dtype=np.int64)
    pl = sensor.rssi
    for j, o in enumerate(readings):
        if o.rssi is not None:
            d = max(float(pl.range_from_rssi(o.rssi)), 1e-3)
            z[j], var[j], space[j] = np.log(d), pl.sigma_ln**2 + o.extra_range_var / d**2, LOG_RANGE
            continue
        r = max(o.range - sensor.range_bias_m, 0.0) / (1.0 + sensor.range_scale_error)
        if o.sigma is not None and sensor.use_reported_sigma:
            sd = o.sigma
        else:
            sd = sensor.sigma_range_m + sensor.sigma_range_per_m * r
        z[j], var[j] = r, sd * sd + o.extra_range_var
    return z, var, space


def range_bearing_scale(readings: list[RangeObs], sensor: RangeSensor) -> np.ndarray:
    """``kb (K,)``: each calibrated reading's scale per rad^2 of the target's bearing, so that
    ``z = r (1 + kb c^2)`` (:func:`range_arrays` divides by ``1 + range_scale_error``, hence
    ``kb = range_scale_per_rad2 / (1 + range_scale_error)``); 0 for RSSI readings."""
    kb = sensor.range_scale_per_rad2 / (1.0 + sensor.range_scale_error)
    return np.array([0.0 if o.rssi is not None else kb for o in readings])


def range_without_bearing(r: float, var: float, kb: float, cmax: float) -> tuple[float, float]:
    """A calibrated range ``r`` (m, variance ``var``) whose bearing-dependent scale ``kb`` cannot
    be evaluated (the target's place is not known yet: a search anchor, a landmark still being
    triangulated): the scale at a bearing uniform over ``+-cmax`` (held at pi), its mean taken
    out and its spread added to the variance."""
    if not kb:
        return r, var
    c2 = min(cmax, math.pi) ** 2
    r = r / (1.0 + kb * c2 / 3.0)  # mean of c^2: c2 / 3
    return r, var + (r * kb * c2 * math.sqrt(4.0 / 45.0)) ** 2  # sd of c^2: c2 sqrt(4/45)


def robust_params(sensor: RangeSensor) -> np.ndarray:
    """The robust range likelihood as the kernels take it: ``[kind, a, b, c_max]`` (gauss:
    gate; student-t: dof; mixture: outlier weight, span m; ``c_max`` the bearing (rad) at
    which the bearing-dependent scale is held)."""
    cmax = sensor.range_scale_max_bearing_rad
    if sensor.robust == "student-t":
        return np.array([1.0, sensor.student_dof, 0.0, cmax])
    if sensor.robust == "mixture":
        return np.array([2.0, sensor.outlier_weight, sensor.outlier_span_m, cmax])
    return np.array([0.0, sensor.gate_nis, 0.0, cmax])


def robust_scalar(
    y: float, s: float, rob: np.ndarray, log_space: bool, z: float
) -> tuple[float, float]:
    """(log-density, IRLS weight) of innovation ``y`` with variance ``s`` under the robust
    likelihood ``rob`` (the same as ``kernels_range._robust``, for the EKF)."""
    nis = y * y / s
    kind, a, b = float(rob[0]), float(rob[1]), float(rob[2])
    if kind == 1.0:
        ll = (
            math.lgamma(0.5 * (a + 1.0)) - math.lgamma(0.5 * a) - 0.5 * math.log(a * math.pi * s)
            - 0.5 * (a + 1.0) * math.log1p(nis / a)
        )  # fmt: skip
        return ll, (a + 1.0) / (a + nis)
    if kind == 2.0:
        g = math.log1p(-a) - 0.5 * (nis + math.log(s) + LOG_2PI) if a < 1.0 else -math.inf
        u = math.log(a / b) + (z if log_space else 0.0) if a > 0.0 else -math.inf
        ll = float(np.logaddexp(g, u))
        return ll, math.exp(g - ll)
    if nis > a:
        return -0.5 * (a + math.log(s) + LOG_2PI), 0.0
    return -0.5 * (nis + math.log(s) + LOG_2PI), 1.0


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
    # Per item in plain floats (a frame holds a few items: numpy's per-call cost would be
    # most of the work); the same operations as ``calibrated_range`` and ``range_sigma``.
    bias, cap = sensor.range_bias_m, sensor.range_calibration_max_bearing_rad
    s0, s1 = sensor.sigma_range_m, sensor.sigma_range_per_m
    var_b = factor * sensor.sigma_bearing_rad**2
    z, r11, r22 = [], [], []
    for o in obs:
        r = max(o.range - bias, 0.0) / sensor.range_scale(min(abs(o.bearing), cap))
        sr = s0 + s1 * abs(r)
        z.append((r, o.bearing))
        r11.append(factor * sr * sr + o.extra_range_var)  # + 0.0 leaves a variance as it is
        r22.append(var_b + o.extra_bearing_var)
    return np.array(z, dtype=float).reshape(-1, 2), np.array(r11), np.array(r22)


class Backend(ABC):
    """An estimator over all robots and landmarks, fed in time order by the stream front end."""

    name: str = "backend"
    samples_poses: bool = False  # a particle set: a pose spread dilutes it (TrackMonitor.spread)

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.robot_sensor = config.robot_sensor or config.sensor
        self.robot_range_sensor = config.robot_range_sensor or config.range_sensor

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

    def update_ranges(self, rid: int, t: float, readings: list[RangeObs]) -> UpdateStats:
        """Fuse one batch of range-only readings taken by ``rid`` at time ``t``."""
        raise NotImplementedError(f"{self.name} does not take range-only readings")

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
