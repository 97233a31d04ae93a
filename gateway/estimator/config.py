"""Estimator configuration (pydantic): noise models, PSO, resampling. No constants in code.

Units: metres, radians, seconds. Process noise is continuous-time: the variance of a travelled
distance grows as ``(alpha_v * v**2 + q_v) * dt`` and of a heading change as
``(alpha_w * w**2 + q_w) * dt``, so results do not depend on the odometry rate.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, model_validator

from gateway.estimator.ranging import PathLoss


class _Section(BaseModel):
    """A config section: unknown keys fail, and a key listed in ``REMOVED`` (removed or moved)
    fails with the setting that does its job now."""

    model_config = ConfigDict(extra="forbid")
    REMOVED: ClassVar[dict[str, str]] = {}

    @model_validator(mode="before")
    @classmethod
    def _removed_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key, instead in cls.REMOVED.items():
                if key in data:
                    raise ValueError(f"{key} was removed: use {instead}")
        return data


class MotionNoise(_Section):
    REMOVED: ClassVar[dict[str, str]] = {"gap_s": "tracking.gap_s"}
    alpha_v: float = Field(0.05, ge=0, description="distance variance per (m/s)^2 per s")
    q_v: float = Field(0.0004, ge=0, description="distance variance floor, m^2/s")
    alpha_w: float = Field(0.05, ge=0, description="heading variance per (rad/s)^2 per s")
    q_w: float = Field(0.0025, ge=0, description="heading variance floor, rad^2/s")
    q_xy: float = Field(
        0.0, ge=0, description="additive position diffusion, m^2/s (eq. 7 w_x, w_y)"
    )
    command_delay_s: float = Field(0.0, ge=0, le=2, description="odometry command lead, s")
    # After a radio gap (``tracking.gap_s``) the pose's covariance grows by what a robot this
    # fast could have done meanwhile, so observations after it are believed, not gated away.
    max_speed_m_s: float = Field(1.0, gt=0, description="the robots' top speed, m/s")
    max_turn_rad_s: float = Field(1.0, gt=0, description="the robots' top turn rate, rad/s")


MIN_RANGE_SCALE = 0.5  # a calibration that halves ranges is a configuration error


class SensorNoise(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sigma_range_m: float = Field(0.1, gt=0, description="range sigma at 0 m")
    sigma_range_per_m: float = Field(0.0, ge=0, description="added range sigma per metre of range")
    sigma_bearing_rad: float = Field(0.02, gt=0)
    range_bias_m: float = Field(0.0, description="subtracted from every measured range")
    range_scale_error: float = Field(
        0.0, gt=-0.5, lt=0.5, description="k0: measured range = true * (1 + k0 + k2 * bearing^2)"
    )
    range_scale_per_rad2: float = Field(
        0.0, ge=-2.0, le=2.0, description="k2 (1/rad^2): off-axis range distortion, see k0"
    )
    range_calibration_max_bearing_rad: float = Field(
        math.pi / 2,
        gt=0,
        le=math.pi,
        description="the calibration's validity (a camera's half field of view): beyond it, "
        "the correction at this bearing applies",
    )
    max_range_m: float = Field(1e9, gt=0, description="observations beyond are ignored")
    gate_nis: float = Field(1e9, gt=0, description="reject innovations with NIS above (chi2_2)")

    def range_scale(self, b: Any) -> Any:
        """``1 + k0 + k2 * b**2`` at bearings ``b`` (rad; a float or an array), unclipped."""
        return 1.0 + self.range_scale_error + self.range_scale_per_rad2 * b * b

    @model_validator(mode="after")
    def _calibration_stays_positive(self) -> SensorNoise:
        b = self.range_calibration_max_bearing_rad
        scale = self.range_scale(b)
        if scale < MIN_RANGE_SCALE:
            raise ValueError(
                f"range calibration scale 1 + k0 + k2 b^2 = {scale:.3f} at the calibration's "
                f"max bearing {b:.3f} rad (must be >= {MIN_RANGE_SCALE}): lower "
                "range_calibration_max_bearing_rad to the sensor's half field of view"
            )
        return self


RobustModel = Literal["gauss", "student-t", "mixture"]


class RangeSensor(BaseModel):
    """A range-only sensor (UWB two-way ranging, RSSI): its calibration, noise and robust
    likelihood, and how a landmark seen by range alone is initialised.

    Calibration: ``r_measured = r_true * (1 + range_scale_error + range_scale_per_rad2 * c**2)
    + range_bias_m`` (UWB antenna delay: a few percent long), ``c`` the target's bearing in the
    observer's body frame, held at ``range_scale_max_bearing_rad``. The bearing term is the
    sensor's direction-dependent scale (an antenna's delay over its pattern; a camera that
    measures depth along its axis, ``k2`` near -1/2): the reading does not carry ``c``, so
    the estimators evaluate the term at the bearing their pose hypothesis predicts (each
    particle its own; EKF-SLAM linearised, heading Jacobian included), which also makes the
    range depend on the observer's heading. 0 (the default): no such term. Noise: the
    reading's own sigma when it carries one (``use_reported_sigma``), else
    ``sigma_range_m + sigma_range_per_m * r``.
    RSSI-derived readings are weighed in log range with ``rssi``'s ``sigma_ln``.
    """

    model_config = ConfigDict(extra="forbid")
    sigma_range_m: float = Field(0.1, gt=0, description="range sigma at 0 m")
    sigma_range_per_m: float = Field(0.0, ge=0, description="added range sigma per metre")
    use_reported_sigma: bool = Field(True, description="a reading's own sigma, when it has one")
    range_bias_m: float = Field(0.0, ge=-5, le=5, description="see the class docstring")
    range_scale_error: float = Field(0.0, gt=-0.5, lt=0.5, description="see the class docstring")
    range_scale_per_rad2: float = Field(
        0.0, ge=-1.0, le=1.0, description="the range scale's change per rad^2 of the target's "
        "bearing (see the class docstring)",
    )  # fmt: skip
    range_scale_max_bearing_rad: float = Field(
        math.pi, gt=0, le=math.pi, description="the bearing term is held at this |bearing| (rad)"
    )
    field_of_view_rad: float = Field(
        math.pi,
        gt=0,
        le=math.pi,
        description="the sensor ranges only targets within this |bearing| (rad; a camera's half "
        "field of view; pi: all round, UWB, RSSI): the join search finds a pose that puts a "
        "ranged target outside it unlikely. The mrclam profile leaves it at pi: at 0.6 its "
        "fleet joins come sooner but start worse (README, joining from ranges)",
    )
    robust: RobustModel = Field(
        "student-t",
        description="range likelihood: gauss (NIS capped at gate_nis), student-t (dof "
        "student_dof: heavy tails for NLOS and multipath) or mixture (Gaussian inliers plus "
        "outlier_weight of uniform outliers over outlier_span_m)",
    )
    student_dof: float = Field(4.0, gt=0.5, le=1000)
    outlier_weight: float = Field(0.05, ge=0, lt=1)
    outlier_span_m: float = Field(30.0, gt=0)
    gate_nis: float = Field(1e9, gt=0, description="gauss: an innovation counts at most this")
    max_range_m: float = Field(
        500.0, gt=0, description="a reading beyond this is absurd: the event is refused"
    )
    unsurveyed: Literal["error", "map"] = Field(
        "error",
        description="with a surveyed map, a range to an anchor not in it: refused (error) or "
        "mapped like a new landmark (map)",
    )
    ring_spacing_m: float = Field(
        0.5, gt=0, description="particle filters: a landmark's first range is a ring of "
        "Gaussians this far apart (at least ring_min_modes, at most ring_max_modes)",
    )  # fmt: skip
    ring_min_modes: int = Field(16, ge=2, le=256)
    ring_max_modes: int = Field(64, ge=2, le=512)
    ring_tangent_ratio: float = Field(
        2.0, gt=0, description="a ring mode's tangential sigma is its spacing over this"
    )
    mode_prune_log: float = Field(
        12.0, gt=0, description="a ring mode this far (log-weight) below the best is dropped"
    )
    collapse_sigma_m: float = Field(
        0.2, gt=0, description="a ring collapses to one Gaussian once its spread is below this"
    )
    triangulation_min_angle_rad: float = Field(
        0.5, gt=0, lt=math.pi / 2,
        description="EKF-SLAM: a landmark is initialised once two of its ranges were taken "
        "from places whose lines of sight to it differ by this much (and a third tells the "
        "mirror point apart)",
    )  # fmt: skip
    triangulation_max_pending: int = Field(
        60, ge=3, description="EKF-SLAM: ranges kept per uninitialised landmark"
    )
    rssi: PathLoss = PathLoss()


EstimatorName = Literal["pso-fastslam", "fastslam", "ekf-slam", "dead-reckoning"]
ESTIMATORS: tuple[str, ...] = get_args(EstimatorName)  # the one list; CLI and config read it
PsoMode = Literal["proposal", "move", "laplace-only"]
PSO_MODES: tuple[str, ...] = get_args(PsoMode)


class PSOConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    mode: PsoMode = Field(
        "proposal",
        description=(
            "proposal: PSO finds each particle's posterior mode, a Laplace Gaussian around it is "
            "the proposal and weights are prior*likelihood/proposal (unbiased, default); "
            "move: particles are moved to the PSO result and weighted by likelihood alone "
            "(the paper's scheme, biased; ablation); laplace-only: the same corrected proposal "
            "linearised at the prior mean without PSO (ablation, ~FastSLAM 2.0)"
        ),
    )
    iterations: int = Field(6, ge=0, le=500)
    inertia_start: float = Field(0.9, ge=0, le=1.5)
    inertia_end: float = Field(0.4, ge=0, le=1.5)
    c1: float = Field(1.49445, ge=0)
    c2: float = Field(1.49445, ge=0)
    v_max_sigma: float = Field(1.0, gt=0, description="velocity clamp in prior sigmas")
    trigger_nis: float = Field(
        4.0,
        ge=0,
        description="run the swarm when the mean NIS per observation at the prior "
        "mean exceeds this (2 = consistent); 0 = always",
    )
    gauss_newton_steps: int = Field(2, ge=1, le=10, description="refinement of the proposal mean")
    early_stop_tol: float = Field(1e-3, ge=0, description="stop when gbest log-fitness gains less")


class JoinConfig(_Section):
    """Joining without a start pose and re-finding a robot after a long silence
    (``gateway.estimator.joining``)."""

    REMOVED: ClassVar[dict[str, str]] = {
        "lost_frames": "tracking.lost_frames",
        "rejoin_gap_s": "tracking.rejoin_gap_s",
    }
    min_observations: int = Field(
        4, ge=2, description="anchors (observations of known points) the pose must explain"
    )
    min_inlier_fraction: float = Field(0.6, gt=0, le=1)
    max_sigma_m: float = Field(0.3, gt=0, description="join only when this certain (1 sigma)")
    max_sigma_rad: float = Field(0.2, gt=0)
    margin: float = Field(
        16.0, gt=0, description="every other mode's NIS sum must be this much higher"
    )
    gate_nis: float = Field(16.0, gt=0, description="an anchor's NIS counts at most this much")
    candidates: int = Field(400, ge=16, le=20000, description="swarm members")
    swarm_iterations: int = Field(25, ge=0, le=500)
    gauss_newton_steps: int = Field(6, ge=1, le=50)
    max_modes: int = Field(6, ge=2)
    mode_separation_m: float = Field(0.5, gt=0, description="poses this far apart are two modes")
    retry_s: float = Field(
        1.0,
        ge=0,
        description="data seconds between searches of one robot; with more than 4 robots held "
        "at once, times (held robots / 4), so the search costs at most ~4 per data second",
    )
    max_anchors: int = Field(100, ge=8, description="the newest this many anchors are used")
    confirm_ranges: bool = Field(
        True,
        description="a pose found with ranges among the anchors joins only when a later "
        "search, with newer anchors, finds it again (carried along the held path): a wrong "
        "mode that explains one window (a misread landmark id) seldom wins twice",
    )
    max_hold_s: float = Field(
        90.0, gt=0, description="events older than this are let go while a robot is held"
    )
    prior_inflation: float = Field(
        2.0,
        ge=1,
        description="the joined robot starts with the search's covariance times this, and its "
        "held observations are replayed on top: about 2/3 of the search's covariance in all "
        "(the replay counts those observations a second time). A tighter start depletes the "
        "joint particle set (MRCLAM7, FastSLAM: 1: a robot diverges; 2: 0.10-0.12 m; 4: "
        "PSO-FastSLAM 0.13-0.17 m)",
    )
    kept_m: float = Field(
        0.25,
        gt=0,
        description="a re-found robot found this close to its prediction (or within the "
        "search's 3 sigma) keeps its track; farther, it is re-localized",
    )
    kept_rad: float = Field(0.2, gt=0, description="the same for heading")
    frame_sigma_m: float = Field(
        0.001, gt=0, description="the robot that defines the world frame starts this certain"
    )


class TrackingConfig(_Section):
    """What happens to a tracked robot's track (``gateway.estimator.tracks``): a radio *gap* in
    its odometry spreads its pose; *watched* for ``relocalize_window_s`` after one, frames that
    disagree spread it again (*relocalize*); a long gap, or frames that disagree outside a
    watch (*lost*), hold the robot and re-find it by search (``gateway.estimator.held``)."""

    # A radio outage is a gap in odometry: what the robot did meanwhile is unknown. The hold
    # of its last command stays the mean; the pose's covariance grows by what a robot of
    # ``motion.max_speed_m_s`` could have done in the gap.
    gap_s: float = Field(0.5, gt=0, description="odometry silence after a loss that is a gap, s")
    relocalize_window_s: float = Field(
        30.0,
        ge=0,
        description="after a radio gap, this long the robot is watched for disagreeing "
        "observations (a robot moved while silent); outside it no re-localization happens",
    )
    relocalize_nis: float = Field(
        25.0,
        gt=0,
        description="observations that disagree this much (mean NIS per observation, 2 = "
        "consistent) for relocalize_frames frames in a row: the robot is lost or was moved",
    )
    relocalize_frames: int = Field(3, ge=1)
    relocalize_sigma_m: float = Field(1.0, gt=0, description="spread of the re-localization")
    relocalize_sigma_rad: float = Field(0.6, gt=0)
    range_spread_sigma_m: float = Field(
        0.2, gt=0, description="particle filters: the spread (m) of a range-only robot whose "
        "range frames disagree (lost on ranges, or a watch's disagreeing range frames): it has "
        "drifted, not been moved (gateway.estimator.tracks.TrackMonitor.lost_on_ranges); "
        "EKF-SLAM takes relocalize_sigma_*",
    )  # fmt: skip
    range_spread_sigma_rad: float = Field(0.1, gt=0, description="its heading spread (rad)")
    rejoin_gap_s: float = Field(
        10.0,
        gt=0,
        description="odometry silent this long after a radio loss: the robot is re-found (held "
        "and searched) instead of only spread",
    )
    lost_frames: int = Field(
        8,
        ge=1,
        description="observation frames in a row disagreeing (mean NIS above relocalize_nis) "
        "outside a gap's watch window: the robot is lost, held and re-found",
    )


FILTER_REMOVED = {
    "max_event_age_s": "late_tolerance_s (an observation older than it is dropped as late)",
    "reorder_window_s": "[estimator] reorder_window_s (the daemon's reorder buffer; offline "
    "streams take StreamingEstimator(reorder_window_s=...))",
    **{
        k: f"tracking.{k}"
        for k in (
            "relocalize_window_s",
            "relocalize_nis",
            "relocalize_frames",
            "relocalize_sigma_m",
            "relocalize_sigma_rad",
        )
    },
}


class FilterConfig(_Section):
    REMOVED: ClassVar[dict[str, str]] = FILTER_REMOVED
    particles: int = Field(100, ge=1, le=100_000)
    resample_threshold: float = Field(0.5, gt=0, le=1, description="resample when N_eff < this*N")
    roughen_distinct_fraction: float = Field(
        0.5,
        ge=0,
        le=1,
        description="particle filters, regularized resampling (Musso, Oudjane & Le Gland): "
        "when a resampling keeps fewer distinct particles than this fraction of N, every "
        "robot's resampled poses are jittered with a Gaussian kernel of covariance "
        "h^2 * (that robot's weighted pose covariance before resampling, m^2 and rad^2), "
        "h = (4 / (N (d + 2)))^(1 / (d + 4)), d = 3; 0 turns it off (dimensionless)",
    )
    roughen_window_s: float = Field(
        5.0,
        ge=0,
        description="particle filters: a robot's poses are regularized at resampling only "
        "this long (s, robot clock) after its pose was spread by a radio gap or a "
        "re-localization, when the joint set degenerates on its wide posterior; elsewhere "
        "the jitter would detach the poses from the map they built (0: never)",
    )
    roughen_bandwidth_scale: float = Field(
        1.25,
        ge=0,
        description="multiplies the optimal Gaussian-kernel bandwidth h of the regularized "
        "resampling (dimensionless; 1 = the optimum for a Gaussian posterior; 1.25 measured: "
        "the served sigma after outages not over-confident in tests/test_gap_consistency.py's "
        "world, seeds 0-3, README 'Served σ after radio outages')",
    )
    gap_posterior_window_s: float = Field(
        30.0,
        ge=0,
        description="particle filters: after a radio gap or a re-localization, a robot's "
        "posterior is also kept as one Gaussian (an EKF from the spread, with the odometry "
        "noise and each frame, gateway/estimator/gap_floor.py) for at most this long (s, robot "
        "clock): the served covariance covers that Gaussian about the served mean meanwhile, "
        "and the robot's sightings' error beyond their landmarks' enters the map consider term "
        "as an independent one; 30 s, "
        "the time a wrong re-find took to decay offline (0: off)",
    )
    serve_gap_posterior: bool = Field(
        False,
        description="particle filters: inside the post-gap window serve the post-gap EKF's own "
        "mean, its covariance covering the particles' Gaussian about it, faded into the "
        "particles' estimate over the window's last gap_posterior_fade_s, instead of the "
        "particles' mean with the EKF covered about it (gateway/estimator/gap_floor.py); "
        "particles, weights and draws are the same either way. Off: through the daemon "
        "(bench/faults.py, 20 unplugs) it halved the position error during the faults but "
        "served under-confident sigma (all five robots inside after the faults 0 of 4 runs on, "
        "1 of 2 off; README, issue 24 item 8)",
    )
    gap_posterior_cover: float = Field(
        1.0,
        ge=0,
        le=1,
        description="with serve_gap_posterior: how much of the particles' Gaussian's second "
        "moment about the served EKF mean (C + f d d^T, d the distance between the two "
        "means) the served covariance covers at least (1: all of it; 0: the mixture C only, "
        "over-confident offline; 0.5 and 1 both under-confident through the daemon)",
    )
    gap_posterior_fade_s: float = Field(
        10.0,
        ge=0,
        description="with serve_gap_posterior: over the post-gap window's last this many "
        "seconds (robot clock) the served estimate fades from the EKF's to the particles' "
        "(a mixture of the two), so the served pose does not jump at the window's end",
    )
    motion: MotionNoise = MotionNoise()
    sensor: SensorNoise = SensorNoise()
    robot_sensor: SensorNoise | None = Field(
        None, description="noise of robot-robot observations (default: sensor)"
    )
    range_sensor: RangeSensor = RangeSensor()
    robot_range_sensor: RangeSensor | None = Field(
        None, description="range-only sensor between robots (default: range_sensor)"
    )
    pso: PSOConfig = PSOConfig()
    cooperative: bool = Field(True, description="fuse robot-robot observations")
    independent_groups: bool = Field(
        False,
        description="robots that never interacted kept in separate back ends, merged when they "
        "meet (gateway.estimator.groups); off by default: on MRCLAM7 it costs accuracy "
        "(README, bench/scale.py) and at 254 robots it saves no CPU",
    )
    map_consider: bool = Field(
        True,
        description="particle filters: report pose and landmark covariances with the map's "
        "own uncertainty added (a consider term; the particles' shared ancestry no longer "
        "carries it); the filter itself is unchanged",
    )
    late_tolerance_s: float = Field(
        5.0,
        ge=0,
        le=60,
        description="an observation up to this late (behind its robot's stream) is applied at "
        "the robot's current time with the motion since as extra noise; older ones are dropped",
    )

    join: JoinConfig = JoinConfig()
    tracking: TrackingConfig = TrackingConfig()
    initial_sigma_xy: float = Field(0.01, ge=0)
    initial_sigma_theta: float = Field(0.01, ge=0)
    seed: int = 0


MRCLAM_HALF_FOV_RAD = 0.6  # largest |bearing| in the data set: 0.589 rad


def mrclam_config(**overrides: object) -> FilterConfig:
    """Noise and camera calibration measured on MRCLAM dataset 7.

    Noise: ``../shared/notes/estimation.md``. Range calibration: the data set's camera reports
    ``r * (1 + k0 + k2 * b**2)`` for a target at range r and bearing b; ``k2`` near -1/2 is
    the signature of a pinhole camera that measures depth along its axis (``r cos b``) rather
    than range. Fitted by least squares to Vicon residuals over the **first 300 s only**
    (landmarks k0 0.028, k2 -0.45, 5,628 sightings; robots 0.046, -0.47, 1,625), so the last
    600 s of the run are held out; the fit over all 900 s differs by <= 0.002 in k0 and 0.02
    in k2. It takes the landmark range residual from 0.174 m to 0.059 m (sd). Each robot's
    camera keeps a scale of its own (k0 0.02-0.05, i.e. +-0.07 m at 3 m); that is absorbed
    in ``sigma_range_*`` rather than fitted per robot. ``bench/calibration.py`` recomputes
    all of it.

    Range-only (``range_sensor``, the bearings dropped): the same camera, so the same range
    model, ``r (1 + k0 + k2 c**2)``, but ``c`` is now the bearing each pose hypothesis
    predicts (``RangeSensor.range_scale_per_rad2``; the reading carries no bearing). Against
    Vicon with the true bearing its residual is 0.02 m (robust sd) below 1.5 m, 0.04 m at
    3 m, 0.06 m at 4 m and 0.11 m beyond 6 m, nearly without outliers (12 of 20 271 beyond
    0.3 m); a plain line instead (``c`` ignored) leaves 0.17 m sd, skewed and correlated in
    time, which is what kept every estimator at 0.3-1 m before. The noise is taken at about
    1.4 times that spread (``0.01 + 0.02 r``; the residuals are correlated in time) with a
    Student-t likelihood. The term also makes a range depend on the observer's heading,
    information a UWB range would not carry.
    """
    camera = {
        "sigma_range_m": 0.04,
        "sigma_bearing_rad": 0.025,
        "range_calibration_max_bearing_rad": MRCLAM_HALF_FOV_RAD,
        "gate_nis": 30.0,
    }
    base = FilterConfig(
        motion=MotionNoise(
            alpha_v=0.1,
            q_v=0.0001,
            alpha_w=0.05,
            q_w=0.004,
            q_xy=0.0001,
            command_delay_s=0.2,
            max_speed_m_s=0.2,  # MRCLAM's robots drive <= 0.09 m/s and turn <= 0.57 rad/s
            max_turn_rad_s=0.6,
        ),
        # One camera model for landmarks and robots; each target kind has its own fit.
        sensor=SensorNoise(
            **camera, sigma_range_per_m=0.045, range_scale_error=0.028, range_scale_per_rad2=-0.45
        ),
        robot_sensor=SensorNoise(
            **camera, sigma_range_per_m=0.02, range_scale_error=0.046, range_scale_per_rad2=-0.47
        ),
        range_sensor=RangeSensor(
            sigma_range_m=0.01,
            sigma_range_per_m=0.02,
            range_scale_error=0.028,
            range_scale_per_rad2=-0.45,
            range_scale_max_bearing_rad=MRCLAM_HALF_FOV_RAD,
            max_range_m=20.0,
            robust="student-t",
        ),
        robot_range_sensor=RangeSensor(
            sigma_range_m=0.01,
            sigma_range_per_m=0.02,
            range_scale_error=0.046,
            range_scale_per_rad2=-0.47,
            range_scale_max_bearing_rad=MRCLAM_HALF_FOV_RAD,
            max_range_m=20.0,
            robust="student-t",
        ),
    )
    return base.model_copy(update=overrides, deep=True) if overrides else base
