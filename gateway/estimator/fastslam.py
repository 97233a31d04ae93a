"""Multi-robot FastSLAM with a PSO-guided, weight-corrected proposal (PSO-FastSLAM).

**One joint particle set for the team**, structure of arrays: particle ``i`` holds every robot's
pose (as a Gaussian, below) and *one* map of landmark EKFs that all robots' observations refine,
with one log-weight. This is the Rao-Blackwellised factorisation of the joint posterior over all
trajectories and the map, so a landmark seen by robot 1 and later by robot 4 is one estimate
(as in EKF-SLAM), and a robot-robot observation is a likelihood *inside* a particle, between that
particle's two poses: nothing is approximated by another robot's marginal, nothing is counted
twice.

Between its observations each robot's pose in a particle is a Gaussian ``N(xbar_i, Sigma_i)``
(odometry moves ``xbar`` and grows ``Sigma`` with the linearised motion noise); at an
observation the observer's pose is *sampled* from a proposal, weighted, and the map's EKFs are
updated at the sampled pose (FastSLAM 1.0 with known association). Drawing the accumulated
motion once per observation equals drawing it per odometry step under the linearised model, at
a fraction of the cost, and it is what keeps a robot's pose diverse across particles that a
resampling triggered by *another* robot's observation just duplicated.

Proposals (``PSOConfig.mode``):

* PSO off (FastSLAM 1.0): ``x_i ~ N(xbar_i, Sigma_i)``, ``w_i *= p(z | x_i)``.
* ``proposal`` (default): a swarm started from prior samples maximises
  ``log p(z|x) + log p(x|xbar_i)``; around each member's best pose Gauss-Newton steps and the
  Laplace covariance ``(Sigma_i^-1 + sum H^T S^-1 H)^-1`` give ``q_i``; ``x_i ~ q_i`` and
  ``w_i *= p(z|x_i) p(x_i|xbar_i) / q_i(x_i)``. This is ordinary importance sampling, so the filter
  stays a proper sampler however the swarm moved (NEES checks it). The swarm runs only when the
  prior misses the likelihood (``trigger_nis``); otherwise the Laplace proposal is linearised at
  the prior mean.
* ``move``: the paper's scheme, ``x_i = pbest_i``, ``w_i *= p(z|x_i)``; biased (ablation).
* ``laplace-only``: the corrected proposal linearised at ``xbar_i`` without a swarm (ablation).

Robot-robot observations (eq. 11-14): when robot a sees robot b, the target of ``z`` in
particle ``i`` is b's Gaussian ``N(xbar_b,i, Sigma_b,i)`` of *that* particle, so a's proposal and
weight use the marginal ``p(z | x_a,i) = N(z; h(x_a,i, xbar_b,i), H Sigma_b,i H^T + R)``, and then
b's Gaussian is conditioned on ``z`` given the sampled ``x_a,i`` (an exact linear-Gaussian update
of the position fix ``x_a + r (cos, sin)(theta_a + b)``). Each observation enters the joint
posterior exactly once (the paper's eq. 11-14 weight robot a by b's estimate and b by a's,
which counts the same measurement twice; the joint particle avoids that by construction).

The joint set's price is dimension: a resampling triggered by one robot duplicates every
robot's pose, so robots that never interact localize worse in one joint set than apart.
Resampling each robot by its own weights (a block particle filter) would fix that case but
decouples poses from the map they built and loses in SLAM, so it is not used (the README's
MRCLAM section and ``bench/mrclam.py``'s diagnosis rows have the figures).

Resampling: low-variance (systematic), when ``N_eff = 1 / sum w^2 < threshold * N`` (eq. 17), by
index copy of every array (all robots' poses and the map together). Weights are kept in log
space.

Reported covariances (eq. 18-19 and the map consider term, ``FilterConfig.map_consider``): the
particle mixture (spread plus each particle's Gaussian) is the pose's uncertainty *relative to
the particles' map*. Once lineages coalesce the particles share one map, whose per-particle EKFs
have averaged hundreds of sightings as if the observers' pose errors were independent (a
landmark sigma of millimetres against an error of centimetres; figures in the README), so the
map's error is missing from every reported covariance (Bailey et al. 2006).
:class:`map_consider.MapConsider` puts it back, as a Schmidt-style consider term that changes no
estimate: each landmark's world-frame variance is taken as ``(mean sigma its placements inherit
from the observers' poses)^2`` (position error plus heading error times range; pose errors at
the sightings are treated as fully correlated, so they do not average out) ``+ 1 / sum(1 /
measurement variance)`` (measurement errors do); a robot's reported position covariance adds
the mean of that over the mapped landmarks of its latest observation, and each landmark's reported
covariance adds its own. No free parameter; NEES against ground truth checks it. For
``gap_posterior_window_s`` after a radio gap or a re-localization the served covariance also
covers the robot's post-gap Gaussian (an EKF with its own mean) about the served mean
(:mod:`gap_floor`: the served covariance, and why), and the robot's sightings meanwhile enter
the consider term with their error beyond the landmark's as an independent one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.estimator import compiled as kernels
from gateway.estimator.base import Backend, Obs, RangeObs, RobotEstimate, UpdateStats, obs_arrays
from gateway.estimator.config import FilterConfig
from gateway.estimator.fastslam_range import RangeOnlyParticles
from gateway.estimator.gap_floor import GapPosterior
from gateway.estimator.likelihood import RangeTargets, Targets
from gateway.estimator.map_consider import MapConsider, observer_cov, placement_var
from gateway.estimator.models import wrap
from gateway.estimator.pso import run_swarm
from gateway.estimator.range_map import RingMap

SIGMA_FLOOR = np.diag([1e-6, 1e-6, 1e-6])  # keeps a just-updated particle's Gaussian invertible
TARGET_FLOOR = 1e-8  # m^2 added to a robot target's position covariance
LINEAGE_STEPS = 64  # resamplings a lineage keeps before every robot is brought up to date


class Lineage:
    """The resamplings of one particle set since a generation ``base``: ``steps[k]`` (N,) are
    the indices of generation ``base + k + 1``'s particles into generation ``base + k``'s.

    A resampling copies every robot's pose arrays by its indices; with hundreds of robots in
    one set most of them are not touched before the next one. So a robot's arrays follow the
    set lazily: they stay as they were at their generation, and are brought up to date (one
    index copy by the composed indices, the same values as one copy per resampling) when the
    robot is next read or written (:class:`RobotPoses`)."""

    def __init__(self, n: int, depth: int = LINEAGE_STEPS) -> None:
        """A lineage of a set of ``n`` particles keeping up to ``depth`` resamplings."""
        self.base = 0
        self.count = 0
        self.steps = np.zeros((depth, n), dtype=np.int64)

    @property
    def gen(self) -> int:
        """The set's current generation (resamplings so far)."""
        return self.base + self.count

    @property
    def full(self) -> bool:
        return self.count == self.steps.shape[0]

    def record(self, idx: np.ndarray) -> None:
        self.steps[self.count] = idx
        self.count += 1

    def follow(self, gen: int, xbar: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, ...]:
        """Arrays of generation ``gen`` (at least ``base``) brought to the current one: each
        current particle's ancestor in ``gen`` through the recorded indices, copied (one
        compiled pass, ``kernels.follow_lineage``)."""
        return kernels.follow_lineage(self.steps, gen - self.base, self.count, xbar, sigma)

    def restart(self) -> None:
        """Forget the history (every robot following it is at the current generation)."""
        self.base, self.count = self.gen, 0


@dataclass
class RobotPoses:
    """One robot's pose in every team particle (first axis: the particle): ``xbar`` (N,3;
    world frame, m, m, rad) and ``sigma`` (N,3,3), read and written as attributes; they follow
    the set's ``lineage`` (its resamplings) when read or written."""

    _xbar: np.ndarray
    _sigma: np.ndarray
    lineage: Lineage
    pending: list[tuple[float, float, float]] = field(default_factory=list)
    t: float = 0.0
    updates: int = 0
    roughen_until: float = -np.inf  # robot clock (s) until which resampling regularizes it
    gap_posterior: GapPosterior | None = None  # the served covariance's floor after a gap
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    gen: int = 0  # the lineage's generation the arrays are at

    def sync(self) -> None:
        """The arrays brought to the lineage's current generation."""
        if self.gen != self.lineage.gen:
            self._xbar, self._sigma = self.lineage.follow(self.gen, self._xbar, self._sigma)
            self.gen = self.lineage.gen

    def rebind(self, lineage: Lineage) -> None:
        """Follow another set's ``lineage`` from now on (the arrays as they are now)."""
        self.sync()
        self.lineage, self.gen = lineage, lineage.gen

    @property
    def xbar(self) -> np.ndarray:
        self.sync()
        return self._xbar

    @xbar.setter
    def xbar(self, value: np.ndarray) -> None:
        self.sync()
        self._xbar = value

    @property
    def sigma(self) -> np.ndarray:
        self.sync()
        return self._sigma

    @sigma.setter
    def sigma(self, value: np.ndarray) -> None:
        self.sync()
        self._sigma = value


@dataclass
class TeamMap:
    """The particles' shared weights and maps: ``lm_mu[i, s]`` is landmark slot ``s`` of
    particle ``i`` (world frame, m). ``logw`` (N,) is replaced, never written in place (it is
    read-only), so the normalised weights are computed once per change (``weights``)."""

    _logw: np.ndarray  # (N,)
    lm_mu: np.ndarray  # (N,L,2)
    lm_P: np.ndarray  # (N,L,2,2)
    slots: dict[int, int] = field(default_factory=dict)
    _w: np.ndarray | None = field(default=None, repr=False)  # weights() of the current logw
    _n_eff: float = field(default=0.0, repr=False)  # n_eff() of the current logw

    def __post_init__(self) -> None:
        self.logw = self._logw

    @property
    def logw(self) -> np.ndarray:
        return self._logw

    @logw.setter
    def logw(self, value: np.ndarray) -> None:
        value.flags.writeable = False
        self._logw, self._w = value, None

    @property
    def n(self) -> int:
        return self._logw.shape[0]

    def weights(self) -> np.ndarray:
        """The normalised weights (N,), read-only."""
        if self._w is None:
            w = np.exp(self._logw - self._logw.max())
            self._w = w / w.sum()
            self._w.flags.writeable = False
            self._n_eff = float(1.0 / np.sum(self._w * self._w))
        return self._w

    def n_eff(self) -> float:
        """The effective sample size ``1 / sum w^2`` of the normalised weights."""
        self.weights()
        return self._n_eff

    def slot(self, lm: int) -> int:
        s = self.slots.get(lm)
        if s is None:
            s = len(self.slots)
            if s >= self.lm_mu.shape[1]:
                grow = max(8, self.lm_mu.shape[1])
                self.lm_mu = np.concatenate([self.lm_mu, np.zeros((self.n, grow, 2))], axis=1)
                self.lm_P = np.concatenate([self.lm_P, np.zeros((self.n, grow, 2, 2))], axis=1)
            self.slots[lm] = s
        return s


class ParticleBackend(RangeOnlyParticles, Backend):
    """PSO-FastSLAM (``config.pso.enabled``) or plain FastSLAM 1.0 over all robots."""

    samples_poses = True

    def __init__(self, config: FilterConfig) -> None:
        super().__init__(config)
        self.name = "pso-fastslam" if config.pso.enabled else "fastslam"
        n = config.particles
        self.team = TeamMap(np.zeros(n), np.zeros((n, 8, 2)), np.zeros((n, 8, 2, 2)))
        self.poses: dict[int, RobotPoses] = {}
        self.last_swarm_history: list[float] = []
        self.resamples = 0
        self.roughenings = 0  # robots' pose sets regularized (jittered) at a resampling
        self.consider = MapConsider()
        self.rings = RingMap()
        self.lineage = Lineage(n)  # the set's resamplings, which the robots' arrays follow

    # --- robots and motion -------------------------------------------------------------
    def _robot_ids(self) -> list[int]:
        return list(self.poses)

    def add_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        n = self.config.particles
        # One random stream per robot: a robot's own draws do not depend on how the events of
        # other robots interleave with its own.
        self.poses[rid] = RobotPoses(
            np.tile(np.asarray(pose, float), (n, 1)),
            np.tile(np.asarray(cov, float), (n, 1, 1)),
            self.lineage,
            t=t,
            rng=np.random.default_rng([self.config.seed, rid]),
            gen=self.lineage.gen,
        )

    def reset_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        rp = self.poses[rid]
        rp.pending.clear()
        rp.xbar = np.tile(np.asarray(pose, float), (self.config.particles, 1))
        rp.sigma = np.tile(np.asarray(cov, float), (self.config.particles, 1, 1))
        rp.t = t
        rp.gap_posterior = None

    def predict(self, rid: int, dt: float, v: float, w: float) -> None:
        rp = self.poses[rid]
        rp.pending.append((dt, v, w))
        rp.t += dt
        if len(rp.pending) >= 512:
            self._flush(rp)

    def _flush(self, rp: RobotPoses) -> None:
        if not rp.pending:
            return
        segs = np.asarray(rp.pending)
        rp.pending.clear()
        mo = self.config.motion
        m = kernels.path_moments(segs, mo.alpha_v, mo.q_v, mo.alpha_w, mo.q_w)
        kernels.propagate(rp.xbar, rp.sigma, m, mo.q_xy)
        if rp.gap_posterior is not None:
            rp.gap_posterior.propagate(m, mo.q_xy)

    def diffuse(self, rid: int, cov: np.ndarray) -> None:
        """Unseen motion: half of ``cov`` scatters the particles (diversity for the swarm to
        search), half widens each particle's own Gaussian (the prior the proposal uses)."""
        rp = self.poses[rid]
        self._flush(rp)
        start_gap_posterior(self, rid, rp, cov)
        half = 0.5 * np.asarray(cov, float)
        rp.xbar += rp.rng.multivariate_normal(np.zeros(3), half, size=len(rp.xbar))
        rp.xbar[:, 2] = wrap(rp.xbar[:, 2])
        rp.sigma += half
        rp.roughen_until = rp.t + self.config.roughen_window_s

    # --- estimates ---------------------------------------------------------------------
    def robot_estimate(self, rid: int, t: float) -> RobotEstimate:
        return self.robot_estimates([rid])[rid]

    def robot_estimates(self, rids: list[int]) -> dict[int, RobotEstimate]:
        """Weighted mean pose (circular mean heading) and mixture covariance (particle spread
        plus each particle's own Gaussian, eq. 18-19) of several robots in one pass."""
        if not rids:
            return {}
        poses = [self.poses[r] for r in rids]
        for rp in poses:
            self._flush(rp)
        w = self.team.weights()
        mean, cov = np.empty((len(rids), 3)), np.empty((len(rids), 3, 3))
        for k, rp in enumerate(poses):  # one compiled pass over the particles per robot
            kernels.pose_mixture(w, rp.xbar, rp.sigma, mean[k], cov[k])
        if self.config.map_consider:
            robot_var = self.consider.robot_var
            extra = np.array([robot_var.get(r, 0.0) for r in rids])
            cov[:, 0, 0] += extra
            cov[:, 1, 1] += extra
        gap_served(poses, mean, cov, self.config)
        n_eff = self.team.n_eff()
        return {
            r: RobotEstimate(r, rp.t, mean[k], cov[k], n_eff, rp.updates)
            for k, (r, rp) in enumerate(zip(rids, poses, strict=True))
        }

    def landmarks(self, ids: list[int] | None = None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Each landmark's (or ``ids``') particle-mixture mean and covariance (world, m)."""
        tm = self.team
        if not tm.slots:
            return {}
        w = tm.weights()
        ids = list(tm.slots) if ids is None else ids
        idx = np.array([tm.slots[i] for i in ids])
        mu = tm.lm_mu[:, idx]
        m = np.einsum("n,nla->la", w, mu)
        e = mu - m
        P = np.einsum("n,nlab->lab", w, tm.lm_P[:, idx]) + np.einsum("n,nla,nlb->lab", w, e, e)
        if self.config.map_consider:
            P = P + np.array([self.consider.landmark_var(i) for i in ids])[:, None, None] * np.eye(
                2
            )
        return {lid: (m[k], P[k]) for k, lid in enumerate(ids)}

    def seed_landmarks(self, lms: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Start unmapped landmarks from known estimates (mean (2,), covariance (2,2), world
        frame, m), e.g. a restored snapshot: every particle gets the same EKF."""
        tm = self.team
        for lid, (mean, cov) in lms.items():
            if lid in tm.slots:
                continue
            s = tm.slot(lid)
            tm.lm_mu[:, s] = mean
            tm.lm_P[:, s] = cov

    # --- observation update ------------------------------------------------------------
    def update(self, rid: int, t: float, obs: list[Obs]) -> UpdateStats:
        rp, tm = self.poses[rid], self.team
        self._flush(rp)
        stats = UpdateStats()
        lm_obs = [o for o in obs if not o.is_robot]
        rb_obs: list[Obs] = []
        if self.config.cooperative:
            rb_obs, _ = _unique_subjects(
                [o for o in obs if o.is_robot and o.subject in self.poses and o.subject != rid]
            )
        for o in rb_obs:
            self._flush(self.poses[o.subject])
        # The landmark sightings' measurements once (z, r11, r22), and which rows are mapped
        # landmarks, new ones, and repeats: a landmark seen twice in one batch takes the
        # second sighting after the first.
        lm_z = obs_arrays(lm_obs, self.config.sensor) if lm_obs else None
        seen_i, later_i, new_i = _landmark_rows(lm_obs, tm.slots)
        seen = [lm_obs[i] for i in seen_i]
        seen_z = _rows(lm_z, seen_i)
        prior_xy_cov = mixture(rp, tm.weights())[1][:2, :2] if lm_obs else None
        targets = frame_targets(self, seen, seen_z, rb_obs)
        observe_gap_posterior(self, rp, seen, seen_z, rb_obs)
        x, dlogw = self._sample_pose(rp, targets, stats)
        bad = ~np.isfinite(dlogw)
        if bad.any():  # a degenerate geometry: such particles lose their weight, not the filter
            dlogw = np.where(bad, -np.inf, dlogw) if not bad.all() else np.zeros_like(dlogw)
            stats.rejected += int(bad.sum())
        tm.logw = tm.logw + dlogw
        if seen:
            self._update_landmarks(x, seen, seen_z)
        rp.xbar = x
        rp.sigma = np.zeros((x.shape[0], 3, 3))
        w = tm.weights()  # after the frame's weights, before a resampling
        if lm_z is not None:
            assert prior_xy_cov is not None
            mapped = {o.subject for o in seen}
            record_sightings(self, rid, rp, lm_obs, lm_z, prior_xy_cov, mapped, w)
        for i in new_i:
            self._init_landmark(x, lm_obs[i], _rows(lm_z, [i]))
        if later_i:
            self._update_landmarks(x, [lm_obs[i] for i in later_i], _rows(lm_z, later_i))
        for o in rb_obs:
            self._condition_observed_robot(self.poses[o.subject], x, o)
        rp.updates += 1
        stats.resampled, stats.n_eff = self._maybe_resample(rp.rng)
        return stats

    def _sample_pose(
        self, rp: RobotPoses, tg: Targets | RangeTargets | None, stats: UpdateStats
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw each particle's pose of the observer at the observation time; return it with
        the log-weight increment (N,)."""
        sigma = rp.sigma + SIGMA_FLOOR
        eps = rp.rng.standard_normal(rp.xbar.shape)
        prior_draw, prec = kernels.prior_sample(rp.xbar, sigma, eps)
        pso = self.config.pso
        if tg is None:
            return prior_draw, np.zeros(rp.xbar.shape[0])
        stats.nis = tg.mean_nis(rp.xbar)
        if not pso.enabled:
            return prior_draw, tg.loglik(prior_draw)
        # The swarm runs only where the prior misses the likelihood: when the particles' own
        # prediction already explains the observations (mean NIS per measured dimension at the
        # prior mean below ``trigger_nis / 2``), the Laplace proposal at the prior mean is as
        # good.
        missed = pso.mode != "laplace-only" and stats.nis / tg.dof > pso.trigger_nis / 2
        lin = rp.xbar
        if missed or pso.mode == "move":
            vmax = pso.v_max_sigma * np.sqrt(np.diagonal(sigma, axis1=1, axis2=2))
            fitness = lambda x: tg.log_posterior(x, rp.xbar, prec)  # noqa: E731
            res = run_swarm(prior_draw, fitness, vmax, pso, rp.rng)
            self.last_swarm_history = res.history
            stats.pso_iterations = res.iterations
            stats.pso_moved_m = float(np.mean(np.hypot(*(res.pbest - prior_draw)[:, :2].T)))
            if pso.mode == "move":
                return res.pbest, tg.loglik(res.pbest)
            # Start Gauss-Newton from the better of the prior mean and the swarm's best.
            prior_fit = tg.log_posterior(rp.xbar, rp.xbar, prec)
            lin = np.where((res.pbest_fit > prior_fit)[:, None], res.pbest, rp.xbar)
        # Laplace proposal: Gauss-Newton steps on log prior + log likelihood from ``lin``,
        # a draw from it, and the weight prior * likelihood / proposal.
        eq = rp.rng.standard_normal(rp.xbar.shape)
        return tg.laplace_sample(rp.xbar, sigma, prec, lin, pso.gauss_newton_steps, eq)

    def _update_landmarks(
        self, x: np.ndarray, seen: list[Obs], seen_z: tuple[np.ndarray, ...] | None = None
    ) -> None:
        tm = self.team
        idx = np.array([tm.slots[o.subject] for o in seen], dtype=np.int64)
        z, r11, r22 = seen_z or obs_arrays(seen, self.config.sensor)
        gate = self.config.sensor.gate_nis
        kernels.update_landmarks(x, tm.lm_mu, tm.lm_P, idx, z, r11, r22, gate)

    def _init_landmark(
        self, x: np.ndarray, o: Obs, oz: tuple[np.ndarray, ...] | None = None
    ) -> None:
        """A new landmark's EKF in every particle from the sighting ``o`` (its measurement
        ``oz``, ``obs_arrays``' form) at the drawn poses ``x`` (N,3)."""
        tm = self.team
        s = tm.slot(o.subject)
        z, r11, r22 = oz or obs_arrays([o], self.config.sensor)
        r, b = z[0]
        phi = x[:, 2] + b
        c, sn = np.cos(phi), np.sin(phi)
        tm.lm_mu[:, s, 0] = x[:, 0] + r * c
        tm.lm_mu[:, s, 1] = x[:, 1] + r * sn
        G = np.empty((tm.n, 2, 2))
        G[:, 0, 0], G[:, 0, 1] = c, -r * sn
        G[:, 1, 0], G[:, 1, 1] = sn, r * c
        R = np.diag([r11[0], r22[0]])
        tm.lm_P[:, s] = G @ R @ G.transpose(0, 2, 1)

    def _condition_observed_robot(self, rb: RobotPoses, x: np.ndarray, o: Obs) -> None:
        """Robot b's Gaussian in each particle, conditioned on "a at ``x`` saw b at (r, bearing)":
        a linear update with the position fix ``x + r (cos, sin)(theta + bearing)``."""
        z, r11, r22 = obs_arrays([o], self.robot_sensor)
        kernels.condition_on_sighting(
            rb.xbar, rb.sigma, x, z[0, 0], z[0, 1], r11[0], r22[0], TARGET_FLOOR,
            self.robot_sensor.gate_nis,
        )  # fmt: skip

    def _maybe_resample(self, rng: np.random.Generator) -> tuple[bool, float]:
        """Resample when N_eff is low; returns (resampled, N_eff)."""
        tm = self.team
        w, n_eff = tm.weights(), tm.n_eff()
        if n_eff >= self.config.resample_threshold * tm.n:
            return False, n_eff
        idx = low_variance_indices(w, rng)
        # Regularized resampling where the set degenerated on a robot's post-gap posterior.
        few = np.unique(idx).size < self.config.roughen_distinct_fraction * tm.n
        rough = [rp for rp in self.poses.values() if rp.t <= rp.roughen_until] if few else []
        before = [rp.xbar for rp in rough]  # their poses before this resampling
        # Every robot's arrays follow the indices when next used (Lineage).
        if self.lineage.full:
            for rp in self.poses.values():
                rp.sync()
            self.lineage.restart()
        self.lineage.record(idx)
        for rp, b in zip(rough, before, strict=True):
            rp.xbar = roughened(b, rp.xbar, w, self.config.roughen_bandwidth_scale, rp.rng)
            self.roughenings += 1
        tm.lm_mu, tm.lm_P = tm.lm_mu[idx], tm.lm_P[idx]
        self.rings.resample(idx)
        tm.logw = np.zeros(tm.n)
        self.resamples += 1
        return True, n_eff


def frame_targets(
    be: ParticleBackend, seen: list[Obs], seen_z: tuple[np.ndarray, ...] | None,
    rb_obs: list[Obs],
) -> Targets | None:  # fmt: skip
    """A frame's targets in every particle of ``be``: the mapped landmarks ``seen`` (measurements
    ``seen_z``), then the robots ``rb_obs``; None for none."""
    if not seen and not rb_obs:
        return None
    tm = be.team
    parts: list[tuple[np.ndarray, ...]] = []  # (mu, p11, p12, p22) of each kind
    zs, r11s, r22s = [], [], []
    if seen:
        idx = np.array([tm.slots[o.subject] for o in seen], dtype=np.int64)
        parts.append(kernels.gather_targets(tm.lm_mu, tm.lm_P, idx))
        assert seen_z is not None
        z, r11, r22 = seen_z
        zs.append(z), r11s.append(r11), r22s.append(r22)
    if rb_obs:
        # Each particle's own pose of the observed robot (its Gaussian) is the target.
        mu = np.stack([be.poses[o.subject].xbar[:, :2] for o in rb_obs], 1)
        P = np.stack([be.poses[o.subject].sigma[:, :2, :2] for o in rb_obs], 1)
        P = P + TARGET_FLOOR * np.eye(2)
        parts.append((mu, P[..., 0, 0], P[..., 0, 1], P[..., 1, 1]))
        z, r11, r22 = obs_arrays(rb_obs, be.robot_sensor)
        zs.append(z), r11s.append(r11), r22s.append(r22)
    if len(parts) == 1:
        mu, p11, p12, p22 = parts[0]
        z, r11, r22 = zs[0], r11s[0], r22s[0]
    else:
        mu, p11, p12, p22 = (np.concatenate(a, axis=1) for a in zip(*parts, strict=True))
        z, r11, r22 = np.concatenate(zs), np.concatenate(r11s), np.concatenate(r22s)
    c = np.ascontiguousarray
    gate = be.config.sensor.gate_nis
    return Targets(c(mu), c(p11), c(p12), c(p22), c(z), c(r11), c(r22), gate)


def mixture(rp: RobotPoses, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot's mixture mean (3,: m, m, circular-mean rad) and covariance (3,3: the
    particles' spread about the mean, headings wrapped, plus their own Gaussians) under the
    normalised weights ``w`` (N,), in one compiled pass."""
    mean, cov = np.empty(3), np.empty((3, 3))
    kernels.pose_mixture(w, rp.xbar, rp.sigma, mean, cov)
    return mean, cov


def position_mixture_cov(rp: RobotPoses, w: np.ndarray) -> np.ndarray:
    """The robot's x-y mixture covariance (2,2; m^2): the particles' spread about the
    weighted mean plus their own Gaussians."""
    return mixture(rp, w)[1][:2, :2]


def heading_mixture(rp: RobotPoses, w: np.ndarray) -> tuple[float, float]:
    """The robot's circular-mean heading (rad) and mixture variance about it (rad^2)."""
    mean, cov = mixture(rp, w)
    return float(mean[2]), float(cov[2, 2])


def record_sightings(
    be: ParticleBackend, rid: int, rp: RobotPoses, lm_obs: list[Obs],
    lm_z: tuple[np.ndarray, ...], prior_xy_cov: np.ndarray, mapped: set[int], w: np.ndarray,
) -> None:  # fmt: skip
    """Feed :class:`MapConsider` with a frame's landmark sightings by robot ``rid``, just
    updated (their measurements ``lm_z``, ``obs_arrays``' form; ``w`` the weights after the
    update): what each placement inherits from the observer's persistent pose error
    (:func:`map_consider.observer_cov`: the x-y mixture covariance ``prior_xy_cov`` before the
    update, the heading variance after it), the measurement variances, and which landmarks
    were ``mapped`` before the frame (the robot's pose rests on those). A robot with a live
    post-gap Gaussian is being re-found: its error beyond the landmark's is a new one,
    independent of the error its sightings carried before the gap (``MapConsider.sighted``'s
    ``independent``)."""
    z, r11, r22 = lm_z
    heading, heading_var = heading_mixture(rp, w)
    var = placement_var(observer_cov(prior_xy_cov, heading_var), heading, z[:, 0], z[:, 1])
    lids = [o.subject for o in lm_obs]
    refound = live_gap_posterior(rp, be.config.gap_posterior_window_s) is not None
    be.consider.sighted(
        rid, var, lids, z[:, 0], r11, r22, np.array([lid in mapped for lid in lids]), refound
    )


# --- the served covariance's floor after a gap (gap_floor.py) -----------------------------
def start_gap_posterior(be: ParticleBackend, rid: int, rp: RobotPoses, cov: np.ndarray) -> None:
    """Robot ``rid``'s post-gap Gaussian: its served estimate widened by the spread ``cov``."""
    if be.config.gap_posterior_window_s > 0:
        served = be.robot_estimates([rid])[rid]
        rp.gap_posterior = GapPosterior(served.mean, served.cov + cov, rp.t)


def gap_served(rps: list[RobotPoses], mean: np.ndarray, cov: np.ndarray, cfg: FilterConfig) -> None:
    """For robots ``rps`` with the particles' means ``mean`` (R,3) and covariances ``cov``
    (R,3,3), in place: with ``cfg.serve_gap_posterior`` a live post-gap Gaussian's served
    estimate (``GapPosterior.served``, faded out over the window's last
    ``gap_posterior_fade_s``), else what it adds to the covariance about the particles' mean
    (``GapPosterior.uncovered``). Robots without one are left alone."""
    window, fade = cfg.gap_posterior_window_s, cfg.gap_posterior_fade_s
    for k, rp in enumerate(rps):
        if (g := live_gap_posterior(rp, window)) is None:
            continue
        if not cfg.serve_gap_posterior:
            cov[k] += g.uncovered(cov[k], mean[k])
            continue
        left = g.t0 + window - rp.t  # s of the window still to come
        alpha = 1.0 if fade <= 0 else float(np.clip(left / fade, 0.0, 1.0))
        mean[k], cov[k] = g.served(mean[k], cov[k], alpha, cfg.gap_posterior_cover)


def live_gap_posterior(rp: RobotPoses, window_s: float) -> GapPosterior | None:
    """The robot's post-gap Gaussian, if it has one still within ``window_s`` (s, robot clock)
    of its gap; an older one is dropped."""
    g = rp.gap_posterior
    if g is not None and rp.t > g.t0 + window_s:
        rp.gap_posterior = g = None
    return g


def observe_gap_posterior(
    be: ParticleBackend, rp: RobotPoses, seen: list[Obs], seen_z: tuple[np.ndarray, ...] | None,
    rb_obs: list[Obs],
) -> None:  # fmt: skip
    """A frame's mapped landmarks ``seen`` (measurements ``seen_z``) and seen robots ``rb_obs``
    as an EKF update of the robot's post-gap Gaussian, at its own mean; each target's served
    covariance (the mixture's, with the map's consider variance) in the measurement noise."""
    g = live_gap_posterior(rp, be.config.gap_posterior_window_s)
    if g is None:
        return
    pos, cov, zs, r11s, r22s = [], [], [], [], []
    if seen:
        assert seen_z is not None
        for m, P in be.landmarks([o.subject for o in seen]).values():
            pos.append(m), cov.append(P)
        zs.append(seen_z[0]), r11s.append(seen_z[1]), r22s.append(seen_z[2])
    if rb_obs:
        others = be.robot_estimates([o.subject for o in rb_obs])
        for o in rb_obs:
            pos.append(others[o.subject].mean[:2]), cov.append(others[o.subject].cov[:2, :2])
        z, r11, r22 = obs_arrays(rb_obs, be.robot_sensor)
        zs.append(z), r11s.append(r11), r22s.append(r22)
    if pos:
        cat = np.concatenate
        g.observe(np.array(pos), np.array(cov), cat(zs), cat(r11s), cat(r22s),
                  be.config.sensor.gate_nis)  # fmt: skip


def weighted_mean_pose(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The weighted mean (3,) of poses ``x`` (N, 3: m, m, rad) with weights ``w`` (N,), the
    heading as the circular mean."""
    heading = np.arctan2(w @ np.sin(x[:, 2]), w @ np.cos(x[:, 2]))
    return np.array([w @ x[:, 0], w @ x[:, 1], heading])


def roughened(
    before: np.ndarray, after: np.ndarray, w: np.ndarray, scale: float, rng: np.random.Generator
) -> np.ndarray:
    """Regularized resampling's jitter for one robot: the resampled poses ``after`` (N, 3)
    plus N(0, h^2 C), C the weighted covariance (m^2, rad^2) of the poses ``before``
    resampling with weights ``w`` (heading about the circular mean), ``h`` ``scale`` times
    the optimal Gaussian-kernel bandwidth in 3-D for N samples (a bandwidth from the
    weights' N_eff, larger, compounds over the resamplings of a window into runaway spread
    where observations are gated away)."""
    n, d = len(after), 3
    h = scale * (4.0 / (n * (d + 2))) ** (1.0 / (d + 4))
    e = before - weighted_mean_pose(before, w)
    e[:, 2] = wrap(e[:, 2])
    cov = np.einsum("n,na,nb->ab", w, e, e)
    kernel = h * h * 0.5 * (cov + cov.T)
    out = after + rng.multivariate_normal(np.zeros(3), kernel, size=n)
    out[:, 2] = wrap(out[:, 2])
    return out


def low_variance_indices(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: indices drawn with one uniform offset (w normalised)."""
    n = w.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    cum = np.cumsum(w)
    cum[-1] = 1.0
    return np.searchsorted(cum, positions, side="right")


def _landmark_rows(lm_obs: list[Obs], slots: dict[int, int]) -> tuple[list[int], ...]:
    """Rows of ``lm_obs``: first sightings of mapped landmarks (``slots``), first sightings
    of new ones, and the repeats (a landmark's later sightings in the batch: mapped ones
    first, then new ones; each group in batch order)."""
    seen_i, new_i, later_seen, later_new = [], [], [], []
    first: set[int] = set()
    for i, o in enumerate(lm_obs):
        mapped = o.subject in slots
        if o.subject in first:
            (later_seen if mapped else later_new).append(i)
        else:
            first.add(o.subject)
            (seen_i if mapped else new_i).append(i)
    return seen_i, later_seen + later_new, new_i


def _rows(z: tuple[np.ndarray, ...] | None, rows: list[int]) -> tuple[np.ndarray, ...] | None:
    """Rows ``rows`` of measurements ``z`` (``obs_arrays``' form); None for no rows."""
    if z is None or not rows:
        return None
    if rows == list(range(z[0].shape[0])):
        return z
    return tuple(a[rows] for a in z)


def _unique_subjects(obs: list[Obs]) -> tuple[list[Obs], list[Obs]]:
    first: dict[int, Obs] = {}
    later: list[Obs] = []
    for o in obs:
        if o.subject in first:
            later.append(o)
        else:
            first[o.subject] = o
    return list(first.values()), later


def warm_up(ranges: bool = False) -> float:
    """Compile (or load from numba's cache) every kernel the particle filter uses, with the
    argument types of real use, by running a tiny two-robot filter through each code path
    (``ranges``: the range-only kernels too; they add about half again to the time).
    Returns the seconds it took (first run on a new machine: seconds; cached: ~0.5 s)."""
    import time

    t0 = time.perf_counter()
    cfg = FilterConfig(particles=4)
    for pso in (
        cfg.pso.model_copy(update={"trigger_nis": 0.0}),
        cfg.pso.model_copy(update={"enabled": False}),
        cfg.pso.model_copy(update={"mode": "move", "iterations": 1}),
    ):
        be = ParticleBackend(cfg.model_copy(update={"pso": pso}))
        be.add_robot(1, 0.0, np.zeros(3), np.eye(3) * 1e-4)
        be.add_robot(2, 0.0, np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-4)
        be.predict(1, 0.1, 0.1, 0.1)
        be.update(1, 0.1, [Obs(10, False, 2.0, 0.1), Obs(2, True, 1.0, 0.0)])
        be.predict(1, 0.1, 0.1, 0.1)
        be.update(1, 0.2, [Obs(10, False, 2.0, 0.1)])
        be.robot_estimate(2, 0.2)
        if not ranges:
            continue
        # Range-only: a mapped landmark, a robot, a new ring, then the ring again.
        be.update_ranges(1, 0.3, [RangeObs(10, False, 2.0), RangeObs(2, True, 1.0)])
        be.update_ranges(1, 0.4, [RangeObs(11, False, 3.0, rssi=-60.0)])
        be.predict(1, 0.1, 0.1, 0.1)
        be.update_ranges(1, 0.5, [RangeObs(11, False, 3.1), RangeObs(10, False, 2.1)])
    return time.perf_counter() - t0
